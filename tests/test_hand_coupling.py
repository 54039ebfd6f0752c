import numpy as np
import pytest

from cds_service.errors import DataError, ShapeError
from cds_service.kinematics import FINGER_JOINTS, JOINT_RANGES_RAD, MOTOR_RANGES_RAD, joints_to_motors, motors_to_joints


def test_the_documented_couplings():
    m = np.deg2rad([30, 40, 50, 60, 70, 80, 20, 100, 90])
    q = dict(zip(FINGER_JOINTS, np.rad2deg(motors_to_joints(m)), strict=True))
    assert q["index_0"] == pytest.approx(-(20 - 30 / 3))
    assert q["ring_0"] == pytest.approx(20 - 30 / 3) and q["little_0"] == pytest.approx(20 - 30 / 3)
    assert q["middle_0"] == 0.0
    assert q["thumb_0"] == pytest.approx(40) and q["thumb_1"] == pytest.approx(50)
    assert q["thumb_2"] == q["thumb_3"] == pytest.approx(30)
    assert q["index_1"] == pytest.approx(70) and q["index_2"] == q["index_3"] == pytest.approx(40)
    assert q["middle_1"] == pytest.approx(20) and q["middle_2"] == q["middle_3"] == pytest.approx(50)
    for f in ("ring", "little"):
        for i in (1, 2, 3):
            assert q[f"{f}_{i}"] == pytest.approx(30)


def test_round_trip_both_ways(rng):
    m = rng.uniform(MOTOR_RANGES_RAD[:, 0], MOTOR_RANGES_RAD[:, 1], size=(50, 9))
    q = motors_to_joints(m)
    np.testing.assert_allclose(joints_to_motors(q), m, atol=1e-12)
    assert np.all(q >= JOINT_RANGES_RAD[:, 0] - 1e-12) and np.all(q <= JOINT_RANGES_RAD[:, 1] + 1e-12)


def test_bad_input():
    with pytest.raises(ShapeError, match="motors must have 9 entries"):
        motors_to_joints(np.zeros(8))
    with pytest.raises(DataError, match="joints holds NaN"):
        joints_to_motors(np.full(20, np.nan))
