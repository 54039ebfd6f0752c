"""`cds bench turn`: the palm's half turn at the joint velocity limits, measured on the IK's path."""

import numpy as np
import pytest

pytest.importorskip("placo")

from cds_service.bench.turn import format_report, run  # noqa: E402
from cds_service.kinematics.ik import IKSettings, WholeBodyIK  # noqa: E402


def test_the_turn_cannot_beat_the_velocity_limits_and_ends_palm_up():
    result = run(placements=2, random_state=1)
    v_max = WholeBodyIK(IKSettings()).description.velocity
    for row in result["placements"]:
        assert row["orientation_error_rad"] < 0.02 and row["position_error_m"] < 0.01
        # No timing of the path is faster than its slowest joint at its limit; the IK's own is one of them.
        assert row["optimal_s"] <= row["ik_s"] + 1e-9
        assert row["palm_up_30deg_s"] is not None and row["palm_up_30deg_s"] < row["ik_s"]
        # Not instantaneous: at least a quarter turn at the fastest joint's limit.
        assert row["optimal_s"] > np.pi / 2 / v_max.max()
    assert "palm down -> palm up" in format_report(result)
