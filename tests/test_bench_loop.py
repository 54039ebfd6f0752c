"""`cds bench loop`'s plumbing, briefly: the figures it reports come from real answers (no timing asserted)."""

import math

import numpy as np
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


def test_one_rate_drives_the_robot_it_is_given_with_targets_in_its_own_scene():
    from cds_service.bench.loop import bench_grasp_set

    gs = bench_grasp_set(None, "so101")  # learned for the SO-101's one-motor gripper
    assert gs["power_palm_down"].final_fingers.shape == (1,)
    r = one_rate(gs, 200.0, seconds=1.5, robot="so101")
    assert r["robot"] == "so101" and r["ticks"] >= 200
    # every target (in the SO-101's objects region, 30 cm from its base) was taken and answered: none refused
    assert r["targets"] >= 10 and r["targets_unanswered"] == 0


def test_runs_of_one_configuration_are_pooled_target_by_target_and_tick_by_tick():
    from cds_service.bench.loop import _figures

    def raw(latencies, starts):
        # timing records: (start, compute, kind, slot), kind 0 an on-time tick
        timing = np.array([[t, 0.001, 0, t] for t in starts])
        return {
            "rate_hz": 200.0,
            "pinned": None,
            "answering": True,
            "avoid": True,
            "robot": "icub",
            "timing": timing,
            "latencies": latencies,
            "kinds": ["next"] * len(latencies),
            "missed": 1,
            "overruns": 2,
        }

    a = raw([0.001, 0.002], [0.0, 0.005, 0.010])
    b = raw([0.003, 0.009], [100.0, 100.005])  # a later run: the gap between the two is no jitter of either
    r = _figures([a, b])
    assert r["rounds"] == 2 and r["targets"] == 4 and r["targets_unanswered"] == 2 and r["overruns"] == 4
    assert r["ticks"] == 5 and r["jitter_p99_ms"] == pytest.approx(0.0, abs=1e-9)
    assert r["sustained_hz"] == pytest.approx(3 / 0.015)  # 3 tick intervals over 15 ms of running
    assert r["latency_p50_ms"] == pytest.approx(2.5)  # the median of all four targets
    assert r["by_answer"]["next"]["targets"] == 4


def test_the_loop_bench_needs_one_round_at_least():
    from cds_service.bench.loop import run
    from cds_service.errors import ParameterError

    with pytest.raises(ParameterError, match="rounds: at least 1, not 0"):
        run(seconds=0.1, rounds=0)
