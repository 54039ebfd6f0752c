"""`cds bench loop`'s plumbing, briefly: the figures it reports come from real answers (no timing asserted)."""

import math

import pytest

pytest.importorskip("zenoh")
pytest.importorskip("placo")

from cds_service.bench.loop import one_rate, pinning  # noqa: E402


@pytest.mark.parametrize("pinned", [False, True])
def test_one_rate_times_real_ticks_and_matches_every_target_to_its_command(small_grasp_set, pinned):
    if pinned and pinning() is None:
        pytest.skip("the pinned run needs two CPUs and thread affinity")
    r = one_rate(small_grasp_set, 200.0, seconds=1.5, pinned=pinned)
    assert (r["pinned"] is not None) == pinned
    assert r["ticks"] >= 200  # the node ticked on its own clock for the whole run
    assert r["targets"] >= 10 and r["targets_unanswered"] == 0  # each target's applying command was found by seq
    # the reported figures come from the ticks and answers above (no value of them is asserted: that is the benchmark's job)
    assert not any(math.isnan(r[k]) for k in ("compute_p99_ms", "latency_p50_ms", "latency_p99_ms", "sustained_hz"))
    assert 0 < r["sustained_hz"] < 2 * r["rate_hz"]  # ticks counted over the time they took
    assert 0.0 <= r["within_bound"] <= 1.0 and not math.isnan(r["within_bound"])
    assert r["latency_bound_ms"] == pytest.approx(5.5)
    assert sum(b["targets"] for b in r["by_answer"].values()) == r["targets"]  # every answer has its kind
