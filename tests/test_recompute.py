"""Recomputing a tick when a target or grasp arrives between ticks (real time): what it answers, and its limits."""

import numpy as np
import pytest

pytest.importorskip("placo")

from cds_service.config import load_config  # noqa: E402
from cds_service.service.control.loop import ControlLoop  # noqa: E402
from cds_service.service.protocol import encode_joint_state, encode_json  # noqa: E402

DT = 0.01
JUMP = np.array([0.0, 0.07, 0.0])


def _loop(grasp_set):
    return ControlLoop(grasp_set, load_config(overrides={"service.rate_hz": 1.0 / DT}, environ={}))


def _target(loop):
    p, _ = loop.ik.frame_pose(loop.ik.frame_name("power"))
    return p + np.array([-0.15, -0.08, -0.05])


def _message(loop, kind, now, target):
    """A target jump from ``target``, or a switch to the pinch grasp."""
    if kind == "target":
        return loop.on_target(encode_json({"position": (target + JUMP).tolist()}), now)
    return loop.on_grasp(encode_json({"grasp": "pinch"}), now)


def _reach(grasp_set, kind=None, at=25, late=None, ticks=30):
    """A reach fed to a ControlLoop; at tick ``at`` a ``kind`` message arrives before the tick, or
    ``late`` periods after it, followed by a recomputation (``late`` None: before)."""
    loop = _loop(grasp_set)
    q = loop.ik.nominal.copy()
    target = _target(loop)
    commands, statuses = [], []
    for k in range(ticks):
        now = k * DT
        loop.on_joint_state(encode_joint_state(k + 1, now, q), now)
        if k == 2:
            assert loop.on_target(encode_json({"position": target.tolist()}), now) is None
        if k == at and kind is not None and late is None:
            assert _message(loop, kind, now, target) is None
        out = loop.tick(now)
        if k == at and kind is not None and late is not None:
            assert not loop.can_recompute
            assert _message(loop, kind, now + 0.5 * late * DT, target) is None
            assert loop.can_recompute
            commands.append(out.command)
            out = loop.recompute(now + late * DT)
            assert out is not None and out.recomputed
        statuses.append(out.status)  # a status describes the loop as its tick left it: read it now
        commands.append(out.command)
        q = out.command
    return loop, commands, statuses


@pytest.mark.parametrize("late", [0.9, 0.05])
@pytest.mark.parametrize("kind", ["target", "grasp"])
def test_a_recomputed_tick_is_the_tick_the_message_would_have_had_before_it(small_grasp_set, kind, late):
    ref_loop, ref, ref_out = _reach(small_grasp_set, kind, late=None)
    loop, got, out = _reach(small_grasp_set, kind, late=late)
    before, replaced, recomputed, following = got[24], got[25], got[26], got[27]
    # The CDS took the message as if it had come before the tick ...
    s, s_ref = out[25], ref_out[25]
    assert s["recomputed"] and not s_ref["recomputed"]
    assert s["tick"] == s_ref["tick"] == 26  # the same tick, again
    for field in ("grasp", "perturbations", "alpha", "beta", "phase", "xi_m", "xi_s", "target"):
        np.testing.assert_equal(s[field], s_ref[field], err_msg=field)
    # ... and its command is that tick's, moved from the replaced one only as far as the
    # velocity limits allow in the time since it (the message's command differs by more here).
    v = loop.desc.velocity
    step = v * late * DT
    np.testing.assert_allclose(recomputed, np.clip(ref[25], replaced - step, replaced + step), rtol=0, atol=1e-12)
    changed = np.abs(ref[25] - replaced).max()
    assert changed > 1e-6  # the message changes the tick's command
    if late < 0.5:  # so little time since the replaced command that the velocity allowance binds
        assert changed > step.max()
    assert np.all(np.abs(recomputed - before) <= v * DT + 1e-12)
    assert np.all(np.abs(following - recomputed) <= v * (1.0 - late) * DT + 1e-12)  # the next tick, on time
    assert loop.tick_count == ref_loop.tick_count


def test_two_messages_in_one_period_recompute_as_if_both_came_first(small_grasp_set):
    ref_loop = _loop(small_grasp_set)
    loop = _loop(small_grasp_set)
    q = loop.ik.nominal.copy()
    target = _target(loop)
    for lp in (ref_loop, loop):
        for k in range(10):
            lp.on_joint_state(encode_joint_state(k + 1, k * DT, q), k * DT)
            if k == 0:
                assert lp.on_target(encode_json({"position": target.tolist()}), 0.0) is None
            lp.tick(k * DT)
        lp.on_joint_state(encode_joint_state(11, 10 * DT, q), 10 * DT)
    _message(ref_loop, "target", 10 * DT, target)
    _message(ref_loop, "grasp", 10 * DT, target)
    ref = ref_loop.tick(10 * DT)
    ref_status = ref.status
    loop.tick(10 * DT)
    _message(loop, "target", 10.2 * DT, target)
    assert loop.recompute(10.3 * DT) is not None
    _message(loop, "grasp", 10.5 * DT, target)
    out = loop.recompute(10.9 * DT)
    status = out.status
    for field in ("tick", "grasp", "perturbations", "alpha", "beta", "xi_m", "xi_s", "target"):
        np.testing.assert_equal(status[field], ref_status[field], err_msg=field)
    assert status["grasp"] == "pinch" and status["perturbations"] == 2


def test_nothing_is_recomputed_without_a_message_a_fresh_state_or_a_tick_to_redo(small_grasp_set):
    loop = _loop(small_grasp_set)
    q = loop.ik.nominal.copy()
    assert loop.recompute(0.0) is None  # no tick yet
    target = _target(loop)
    loop.tick(0.0)  # waiting: no joint state
    _message(loop, "grasp", 0.001, target)
    assert not loop.can_recompute and loop.recompute(0.002) is None
    loop.on_joint_state(encode_joint_state(1, DT, q), DT)
    loop.tick(DT)
    assert not loop.can_recompute and loop.recompute(1.5 * DT) is None  # nothing arrived since
    _message(loop, "target", 1.5 * DT, target)
    before = (loop.tick_count, loop.phase, loop.last_command)
    timeout = loop.config.service.watchdog_timeout_s
    assert loop.recompute(DT + 2 * timeout) is None  # the joint state went stale: the next tick holds
    assert (loop.tick_count, loop.phase) == before[:2]
    np.testing.assert_array_equal(loop.last_command, before[2])
    assert loop.recompute(1.6 * DT) is not None
    assert loop.on_reset(encode_json({}), 1.7 * DT) is None
    _message(loop, "target", 1.8 * DT, target)
    assert loop.recompute(1.9 * DT) is None  # a reset forgets the tick

    lockstep = ControlLoop(small_grasp_set, load_config(overrides={"service.clock": "lockstep"}, environ={}))
    lockstep.on_joint_state(encode_joint_state(1, 0.0, q), 0.0)
    lockstep.tick(0.0)
    _message(lockstep, "target", 0.001, target)
    assert not lockstep.recomputable and lockstep.recompute(0.002) is None  # lockstep: the next tick applies it


def test_a_message_applied_by_a_tick_is_not_applied_again(small_grasp_set):
    loop = _loop(small_grasp_set)
    q = loop.ik.nominal.copy()
    loop.on_joint_state(encode_joint_state(1, 0.0, q), 0.0)
    assert loop.on_target(encode_json({"position": _target(loop).tolist()}), 0.0) is None
    assert loop.tick(0.0).applied and loop.phase == "reaching"
    loop.on_joint_state(encode_joint_state(2, DT, q), DT)
    out = loop.tick(DT)
    assert not out.applied and out.status["perturbations"] == 0


def _four_targets_mid_reach(r):
    """On the rig's manual clock (20 Hz), over its Zenoh session: 4 targets 66 ms apart, joint states every 11 ms.

    Each target is acknowledged after it was answered (recomputed, advanced or left to
    the next tick). Returns the targets, every status, the seqs of every command, and
    the health reply.
    """
    from cds_service.service.protocol import decode_joint_command, decode_json

    try:
        first = r.target_near_hand()
        targets = [first + k * np.array([0.0, 0.02, 0.0]) for k in range(4)]
        for target in targets:
            for _ in range(6):
                r.send_state()
                r.advance(0.011)
            assert r.robot.send_target(target.tolist())
        for _ in range(6):
            r.send_state()
            r.advance(0.011)
        r.advance(0.1)  # two more ticks on time after the last answer
        statuses = r.statuses_through(r.loop.tick_count)
        seqs = {decode_joint_command(p).seq for _, p in r.robot.drain(r.robot.commands, decode=False)}
        replies = r.robot.session.get(f"cds/{r.config.service.robot_id}/query/health", timeout=5.0)
        health = [decode_json(reply.ok.payload.to_bytes()) for reply in replies][0]
    finally:
        r.close()
    return targets, statuses, seqs, health


@pytest.mark.parametrize("enabled", [True, False])
def test_the_real_time_service_answers_a_target_between_ticks_with_a_recomputed_tick(small_grasp_set, enabled):
    from rigs import Rig

    # 20 Hz: the 50 ms between ticks leave room for a recomputation whenever a target comes.
    r = Rig(
        small_grasp_set,
        clock="realtime",
        manual_clock=True,
        **{"service.rate_hz": 20.0, "service.status_rate_hz": 20.0, "service.recompute_on_message": enabled},
    )
    targets, statuses, seqs, health = _four_targets_mid_reach(r)
    recomputed = [s for s in statuses if s["recomputed"]]
    assert health["recomputes"] == len(recomputed)
    if not enabled:
        assert recomputed == []
        return
    assert len(recomputed) >= 2  # of 4 targets (16, 18, 2 and 14 ms before a tick), each recomputed where it fits
    for s in recomputed:
        assert any(np.allclose(s["target"], t) for t in targets)
        assert s["command_seq"] in seqs  # its command was published
        replaced = [o for o in statuses if o["tick"] == s["tick"] and not o["recomputed"]]
        assert replaced and replaced[0]["command_seq"] < s["command_seq"]  # it replaces its tick's command


def test_real_time_commands_stay_safe_under_a_storm_of_targets_and_grasps(small_grasp_set):
    from rigs import Rig

    from cds_service.service.protocol import decode_joint_command

    # 100 Hz on a manual clock. Most messages are acknowledged before the clock moves on
    # (answered between ticks); every fourth is not waited for and reaches the runner
    # wherever it is (waiting, ticking or answering another), as a storm from outside would.
    r = Rig(small_grasp_set, clock="realtime", manual_clock=True)
    rng = np.random.default_rng(7)
    lo, hi = np.array(r.config.service.workspace_min), np.array(r.config.service.workspace_max)
    try:
        commands = r.stream(1, follow=True)
        r.robot.send_target(r.target_near_hand().tolist(), wait=False)
        for k in range(60):
            commands += r.stream(int(rng.integers(0, 5)), follow=True)  # a kinematic robot follows the commands
            r.advance(rng.uniform(0.0, r.loop.dt))  # the next message lands anywhere in a period
            wait = k % 4 != 3
            if k % 3 == 2:
                r.robot.send_grasp(str(rng.choice(small_grasp_set.names)), wait=wait)
            else:
                r.robot.send_target(rng.uniform(lo, hi).tolist(), wait=wait)
        commands += r.stream(3, follow=True)
        commands += [decode_joint_command(p) for _, p in r.robot.drain(r.robot.commands, decode=False)]
    finally:
        recomputes = r.node.recomputes
        r.close()
    assert recomputes >= 10  # the storm went through the recomputation path
    d = r.loop.desc
    seqs = [c.seq for c in commands]
    assert len(commands) >= 100 and seqs == sorted(seqs)
    previous = None
    for c in commands:
        q = c.positions
        assert np.all(np.isfinite(q)) and np.all(q >= d.lower - 1e-12) and np.all(q <= d.upper + 1e-12)
        if previous is not None:  # one command to the next, recomputed or not: within one tick's travel
            assert np.all(np.abs(q - previous) <= d.velocity * r.loop.dt + 1e-9), c.seq
        previous = q


def test_an_advanced_tick_applies_the_message_and_moves_only_as_far_as_the_time_since_the_last_command(
    small_grasp_set,
):
    ref_loop, ref, ref_out = _reach(small_grasp_set, "target", late=None)  # the message before tick 25, on time
    loop = _loop(small_grasp_set)
    q = loop.ik.nominal.copy()
    target = _target(loop)
    commands = []
    for k in range(25):
        loop.on_joint_state(encode_joint_state(k + 1, k * DT, q), k * DT)
        if k == 2:
            assert loop.on_target(encode_json({"position": target.tolist()}), k * DT) is None
        q = loop.tick(k * DT).command
        commands.append(q)
    # Tick 25 (the 26th) runs 0.3 periods after tick 24, with the message that has just come.
    now = 24.3 * DT
    loop.on_joint_state(encode_joint_state(26, now, q), now)
    assert _message(loop, "target", now, target) is None
    out = loop.tick(now, advanced=True)
    s, s_ref = out.status, ref_out[25]
    assert out.advanced and s["advanced"] and not s["recomputed"] and not s_ref["advanced"]
    assert s["tick"] == s_ref["tick"] == 26
    for field in ("perturbations", "alpha", "beta", "phase", "xi_m", "xi_s", "target"):
        np.testing.assert_equal(s[field], s_ref[field], err_msg=field)
    v = loop.desc.velocity
    step = v * 0.3 * DT  # not v dt: the last command went out 0.3 periods ago
    np.testing.assert_allclose(out.command, np.clip(ref[25], q - step, q + step), rtol=0, atol=1e-12)
    assert np.abs(ref[25] - q).max() > step.max()  # the clamp was needed
    # The next tick comes at its own slot (two periods after tick 24) with the usual v dt.
    loop.on_joint_state(encode_joint_state(27, 26 * DT, out.command), 26 * DT)
    after = loop.tick(26 * DT)
    assert not after.advanced and not after.status["advanced"]
    assert np.all(np.abs(after.command - out.command) <= v * DT + 1e-12)


def test_recomputing_an_advanced_tick_keeps_both_commands_before_it_within_the_time_since(small_grasp_set):
    loop = _loop(small_grasp_set)
    q = loop.ik.nominal.copy()
    target = _target(loop)
    for k in range(20):
        loop.on_joint_state(encode_joint_state(k + 1, k * DT, q), k * DT)
        if k == 2:
            assert loop.on_target(encode_json({"position": target.tolist()}), k * DT) is None
        q = loop.tick(k * DT).command
    first = q  # tick 19's command, at 19 DT
    loop.on_joint_state(encode_joint_state(21, 19.2 * DT, q), 19.2 * DT)
    assert _message(loop, "target", 19.2 * DT, target) is None
    advanced = loop.tick(19.2 * DT, advanced=True).command
    assert _message(loop, "grasp", 19.4 * DT, target) is None
    out = loop.recompute(19.5 * DT)
    assert out is not None and out.recomputed and out.status["grasp"] == "pinch"
    v = loop.desc.velocity
    assert np.all(np.abs(out.command - first) <= v * 0.5 * DT + 1e-12)  # 0.5 periods after tick 19's command
    assert np.all(np.abs(out.command - advanced) <= v * 0.3 * DT + 1e-12)  # 0.3 after the one it replaces


def test_the_real_time_service_runs_the_next_tick_early_when_a_recomputation_would_not_fit(small_grasp_set):
    from rigs import Rig

    r = Rig(
        small_grasp_set,
        clock="realtime",
        manual_clock=True,
        **{"service.rate_hz": 20.0, "service.status_rate_hz": 20.0},
    )
    r.node.runner.policy.should_recompute = lambda *_: False  # a recomputation never fits: advance instead
    r.node.timing = []
    targets, statuses, seqs, health = _four_targets_mid_reach(r)
    advanced = [s for s in statuses if s["advanced"]]
    assert health["recomputes"] == 0 and health["advances"] == len(advanced)
    assert len(advanced) >= 2  # of 4 targets, each advanced unless it came within 5 ms of a tick
    for s in advanced:
        assert any(np.allclose(s["target"], t) for t in targets)
        assert s["command_seq"] in seqs  # its command was published
    ticks = [s["tick"] for s in statuses]
    assert ticks == sorted(set(ticks))  # one tick per number
    # An advanced tick takes its slot's place on the grid: the next tick on time is at the slot after.
    timing = r.node.timing
    slots = [entry[3] for entry in timing]
    for i, (_, _, kind, slot) in enumerate(timing):
        if kind == 2:
            following = [entry for entry in timing[i + 1 :] if entry[2] == 0]
            assert following and following[0][3] == pytest.approx(slot + 1.0 / 20.0)
            assert slots.count(slot) == 1
