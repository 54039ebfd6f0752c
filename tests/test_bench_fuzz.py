"""`cds bench fuzz`: its plumbing on a short run (the figures belong to the benchmark)."""

import pytest

pytest.importorskip("zenoh")
pytest.importorskip("placo")

from cds_service.bench.fuzz import _ok, run  # noqa: E402


def test_a_short_fuzz_run_counts_every_message_and_answer(small_grasp_set_path):
    lines = []
    result = run(
        messages=300,
        realtime_share=0.3,
        seed=5,
        model=str(small_grasp_set_path),
        print_fn=lambda *a, **k: lines.append(a),
    )
    lockstep, realtime = result["rows"]
    assert (lockstep["messages"], realtime["messages"]) == (210, 90)
    assert set(lockstep["per_key"]) == {"joint_state", "target", "grasp", "reset"}
    for row in (lockstep, realtime):
        assert row["must_reject"] > 0 and row["must_accept"] > 0 and row["commands"] > 0
        assert row["rejections_answered"] == row["must_reject"] == row["service_rejected"]
    assert result["ok"], result


def test_the_verdict_fails_on_an_exit_a_bad_command_or_a_missed_answer():
    good = {
        "service_exits": 0, "non_finite": 0, "outside_limits": 0, "over_velocity": 0, "must_reject": 5,
        "rejections_answered": 5, "service_rejected": 5, "must_accept": 2, "acknowledged": 2, "faults": 0,
    }  # fmt: skip
    assert _ok(good)
    for field, value in [
        ("service_exits", 1),
        ("over_velocity", 1),
        ("rejections_answered", 4),
        ("acknowledged", 3),
        ("faults", 1),
    ]:
        assert not _ok(good | {field: value}), field
