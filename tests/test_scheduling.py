"""The real-time answer policy on its own: no clock, no Zenoh, no loop."""

import math

import pytest

from cds_service.service.control.scheduling import Answer, AnswerPolicy


def test_a_recomputation_is_chosen_only_when_it_ends_before_the_next_tick():
    p = AnswerPolicy(rate_hz=200.0)  # 5 ms period
    # With no recomputation seen yet, the cost is two ticks' compute (a tick and the perturbation).
    assert p.should_recompute(now=0.0, next_tick=0.0050, tick_compute_s=0.0005)  # 1 ms < 5 ms
    assert not p.should_recompute(now=0.0, next_tick=0.0009, tick_compute_s=0.0005)
    p.recomputed(0.004)  # a slow one: the estimate is at least that
    assert not p.should_recompute(now=0.0, next_tick=0.0035, tick_compute_s=0.0005)
    assert p.should_recompute(now=0.0, next_tick=0.0045, tick_compute_s=0.0005)
    p.recomputed(0.001)  # a faster one does not lower a maximum
    assert p.recompute_s == 0.004


def test_the_estimate_halves_in_about_a_third_of_a_second_of_ticks():
    p = AnswerPolicy(rate_hz=200.0)
    p.recomputed(0.004)
    ticks = 0
    while p.recompute_s > 0.002:
        p.tick()
        ticks += 1
    assert ticks / 200.0 == pytest.approx(0.5 * math.log(2.0), abs=0.01)  # 0.35 s


def test_a_tick_is_advanced_unless_its_slot_is_due_within_a_tenth_of_a_period():
    p = AnswerPolicy(rate_hz=1000.0)  # 1 ms period: the margin is 0.1 ms
    assert p.may_advance(now=0.0, next_tick=0.0002)
    assert not p.may_advance(now=0.0, next_tick=0.00005)
    assert [a.value for a in Answer] == [0, 1, 2]  # the kinds `cds bench loop` reads from the timing records


def test_a_rate_that_is_not_one_is_refused():
    for bad in (0.0, -5.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="rate_hz must be a positive number"):
            AnswerPolicy(bad)


def test_a_rate_that_cannot_be_held_is_called_degraded_with_the_rate_it_holds():
    from cds_service.service.control.scheduling import DEGRADED_SHARE, RateWatch

    w = RateWatch(1000.0, window_s=1.0)
    changes = [w.tick(k * 0.00125, overran=True) for k in range(801)]  # 800 Hz, every tick late
    assert changes.count(True) == 1 and changes[-1] and w.degraded and w.degraded_windows == 1
    assert w.held_hz == pytest.approx(0.0) and w.late_share == pytest.approx(1.0)  # 800 ticks a second, none on time
    held = RateWatch(200.0)
    share = int(DEGRADED_SHARE * 400)  # 400 ticks in the 2 s window: at the share exactly, still held
    assert not any(held.tick(k * 0.005, overran=k < share) for k in range(401)) and not held.degraded
    assert held.held_hz == pytest.approx(200.0 * (1 - share / 401))  # the ticks on time
    # Degraded, then held again: the verdict changes back at the next window's end.
    assert not any(w.tick(1.0 + 0.001 * (k + 1), overran=False) for k in range(998))
    assert w.tick(2.0, overran=False) and not w.degraded and w.held_hz == pytest.approx(999.0)
    with pytest.raises(ValueError, match="window_s must be a positive number"):
        RateWatch(100.0, window_s=0.0)
