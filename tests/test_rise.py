"""The master's lift (Rise): the hand comes round over the object, the learned field's stability kept."""

import numpy as np
import pytest

from cds_service.cds.grasp_set import CDSController
from cds_service.cds.model import CouplingParams, Rise
from cds_service.errors import ParameterError


def test_the_lift_leaves_the_lyapunov_decrease_as_the_field_has_it(small_grasp_set):
    master = small_grasp_set["power_palm_down"].cds.master
    rise = Rise(gain=3.0)
    rng = np.random.default_rng(7)
    lifted = 0
    for x in rng.uniform(-0.15, 0.15, (500, 3)):
        v = master.velocity_one(x)
        u = rise.apply(x, v)
        assert float(x @ u) == pytest.approx(float(x @ v), rel=1e-9, abs=1e-15)  # d|x|^2/dt unchanged
        lifted += not np.allclose(u, v)
        if rise.weight(x) == 0.0:  # high, or within beyond_m sideways: the learned field itself
            np.testing.assert_array_equal(u, v)
        else:
            assert u[2] > v[2] or np.hypot(x[0], x[1]) < 1e-9
    assert lifted > 100  # the lift acted where the test looked
    np.testing.assert_array_equal(Rise(gain=0.0).apply(np.array([0.07, 0.0, 0.0]), v), v)


@pytest.mark.parametrize("grasp", ["power_palm_down", "pinch"])
def test_the_lifted_master_still_ends_at_the_grasp_from_a_thousand_random_starts(small_grasp_set, grasp):
    master = small_grasp_set[grasp].cds.master
    rise = Rise(gain=3.0)
    rng = np.random.default_rng(43)
    x = np.vstack([rng.uniform(-0.3, 0.3, (900, 3)), rng.uniform(-0.12, 0.12, (100, 3)) * [1, 1, 0.1]])
    slowest_away = np.inf
    for _ in range(3000):
        v = master.velocity(x)
        v = np.array([rise.apply(xi, vi) for xi, vi in zip(x, v, strict=True)])
        away = np.linalg.norm(x, axis=1) > 0.01
        if away.any():
            slowest_away = min(slowest_away, float(np.linalg.norm(v[away], axis=1).min()))
        x = x + 0.01 * v
    assert np.linalg.norm(x - master.attractor, axis=1).max() < 1e-3
    assert slowest_away > 1e-3


def test_a_hand_low_beside_the_object_goes_over_it(small_grasp_set):
    """From the object's height 7 cm beside it, the lifted hand is above it when it comes within 3 cm sideways."""

    def height_on_arrival(rise):
        ctrl = CDSController(small_grasp_set, "power_palm_down", rise=rise)
        target = np.array([0.5, 0.0, 0.1])
        ctrl.reset(target + [0.0, 0.07, 0.0], np.eye(3), small_grasp_set["power_palm_down"].final_fingers, target)
        for _ in range(500):
            x = ctrl.tick().hand_pos - target
            if np.hypot(x[0], x[1]) < 0.03:
                return x[2]
        raise AssertionError("the hand never came within 3 cm of the object sideways")

    straight, over = height_on_arrival(Rise()), height_on_arrival(Rise(gain=6.0))
    assert over > straight + 0.02, (straight, over)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"gain": -1.0}, "rise gain must be"), ({"width_m": 0.0}, "rise width_m must be"), ({"below_m": "x"}, "below_m")],
)
def test_bad_lifts_are_refused_by_name(kwargs, message):
    with pytest.raises(ParameterError, match=message):
        Rise(**kwargs)
    with pytest.raises(ParameterError, match="rise must be a Rise"):
        CouplingParams(rise=0.5)
