"""The control loop on hostile input, without transport: no message stops it, restarts and wraps are understood."""

import json
import re

import numpy as np
import pytest

pytest.importorskip("placo")

from cds_service.config import load_config  # noqa: E402
from cds_service.service.control.loop import MAX_SENDERS, ControlLoop  # noqa: E402
from cds_service.service.protocol import MAX_REASON_CHARS, encode_joint_state, encode_json  # noqa: E402

DT = 0.01
UNIX = 1_797_177_600.0  # the loop's Unix clock in these tests


@pytest.fixture(scope="module")
def loops(small_grasp_set):
    """Make loops on the small grasp set (each with its own IK and controller)."""

    def make(clock="lockstep", **overrides):
        config = load_config(overrides={"service.rate_hz": 1.0 / DT, "service.clock": clock, **overrides}, environ={})
        loop = ControlLoop(small_grasp_set, config)
        loop.unix_clock = lambda: UNIX
        return loop

    return make


class Robot:
    """Feeds a loop joint states as a robot process would (its own epoch and seq), applies its commands."""

    def __init__(self, loop, epoch=7, seq=0, t=0.0):
        self.loop, self.epoch, self.seq, self.t = loop, epoch, seq, t
        self.q = loop.ik.nominal.copy()
        self.now = 0.0

    def state(self, seq=None, epoch=None, t=None, now=None):
        self.seq = (self.seq + 1) % 2**32 if seq is None else seq
        self.t = self.t + DT if t is None else t
        self.now = self.now + DT if now is None else now
        epoch = self.epoch if epoch is None else epoch
        return self.loop.on_joint_state(encode_joint_state(self.seq, self.t, self.q, epoch=epoch), self.now)

    def step(self, **kw):
        error = self.state(**kw)
        out = self.loop.tick(self.now)
        if out.command is not None:
            self.q = out.command
        return error, out

    def reach(self, ticks=30):
        p, _ = self.loop.ik.frame_pose(self.loop.ik.frame_name("power"))
        self.step()
        assert self.loop.on_target(encode_json({"position": (p + [-0.15, -0.08, -0.05]).tolist()}), self.now) is None
        for _ in range(ticks):
            self.step()
        assert self.loop.phase == "reaching"


def check_command(loop, previous, q):
    d = loop.desc
    assert np.all(np.isfinite(q))
    assert np.all(q >= d.lower - 1e-12) and np.all(q <= d.upper + 1e-12)
    if previous is not None:
        assert np.all(np.abs(q - previous) <= d.velocity * DT + 1e-9)


# -- messages that used to end the process -----------------------------------------------------------------
@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b'{"v": 1, "position": [-0.3, 0.1, 0.0], "object": [1e300, -1e308, 0.0]}', "within +-100"),
        (b'{"v": 1, "position": [-0.3, 0.1, 0.0], "object": ' + b"[" * 1000 + b"]" * 1000 + b"}", "nested"),
        (b'{"v": 1, "position": [' + b"9" * 300 + b", 0, 0]}", "beyond +-(2**53 - 1)"),
        (b'{"v": 1, "position": [-0.3, 0.1, 0.0], "seq": ' + b"1" + b"0" * 30 + b"}", "beyond +-(2**53 - 1)"),
        (b'{"v": 1, "position": [1e400, 0, 0]}', "beyond the range of a float"),
        (b'{"v": 1, "position": [-0.3, 0.1, 0.0], "pad": "' + b"x" * 5000 + b'"}', "over the 4096-byte limit"),
    ],
)
def test_a_hostile_target_mid_reach_is_rejected_and_the_reach_goes_on(loops, payload, reason):
    loop = loops()
    robot = Robot(loop)
    robot.reach()
    error = loop.on_target(payload, robot.now)
    assert error is not None and reason in error["reason"] and error["key"] == "cds/icub/target"
    previous = robot.q.copy()
    for _ in range(5):
        _, out = robot.step()
        check_command(loop, previous, out.command)
        previous = out.command
    assert loop.phase == "reaching" and loop.faults == 0


def test_a_far_but_bounded_object_is_followed_without_a_fault(loops):
    loop = loops()
    robot = Robot(loop)
    robot.reach()
    p = loop.state.target_world
    assert loop.on_target(encode_json({"position": p.tolist(), "object": [99.0, -99.0, 99.0]}), robot.now) is None
    previous = robot.q.copy()
    for _ in range(20):
        _, out = robot.step()
        check_command(loop, previous, out.command)
        previous = out.command
    assert loop.faults == 0 and all(np.isfinite(loop.controller.state.xi_m))


def test_a_bool_is_not_a_version(loops):
    loop = loops()
    error = loop.on_grasp(b'{"v": true, "grasp": "pinch"}', 0.0)
    assert error is not None and "field 'v' must be 1, got True" in error["reason"]


def test_errors_echo_an_excerpt_not_the_payload(loops):
    loop = loops()
    error = loop.on_grasp(encode_json({"grasp": "g" * 4000}), 0.0)
    assert error is not None and "at most 64 characters" in error["reason"]
    assert len(error["reason"]) <= MAX_REASON_CHARS + 40
    error = loop.on_target(encode_json({"position": [0, 0, 0], **{f"field{i}": i for i in range(200)}}), 0.0)
    assert "unknown field(s)" in error["reason"] and len(encode_json(error)) < 600


# -- stamps: Unix time in real time --------------------------------------------------------------------------
@pytest.mark.parametrize(("age", "accepted"), [(0.2, True), (2.5, False), (1e9, False), (-2.5, False)])
def test_real_time_stamps_are_judged_against_unix_time(loops, age, accepted):
    loop = loops(clock="realtime")
    Robot(loop).step()
    error = loop.on_grasp(encode_json({"grasp": "pinch", "stamp": UNIX - age}), 1000.0)
    assert (error is None) == accepted
    if not accepted:
        assert ("stale" if age > 0 else "ahead of Unix time") in error["reason"]


def test_lockstep_stamps_are_judged_against_simulation_time(loops):
    loop = loops()
    robot = Robot(loop)
    for _ in range(300):
        robot.step()
    assert loop.on_grasp(encode_json({"grasp": "pinch", "stamp": robot.t - 0.01}), robot.now) is None
    error = loop.on_grasp(encode_json({"grasp": "pinch", "stamp": robot.t - 2.5}), robot.now)
    assert "stale" in error["reason"] and "the simulation time" in error["reason"]


# -- joint-state sequences: restarts, wraps and hijacks ----------------------------------------------------------
def test_a_restarted_robot_is_answered_on_its_first_state(loops):
    loop = loops()
    robot = Robot(loop, epoch=11)
    robot.reach(ticks=300)
    restarted = Robot(loop, epoch=12)  # a new process: seq from 1, time from 0, another posture
    restarted.q = np.clip(robot.q + 0.05, loop.desc.lower, loop.desc.upper)
    error, out = restarted.step()
    assert error is None and out.command is not None and out.state_seq == 1
    np.testing.assert_allclose(out.command, loop.desc.clip(restarted.q - 0.0))  # its own posture, held
    assert loop.restarts == 1 and loop.phase == "idle"  # the reach is dropped: a new target starts one
    assert out.status["restarts"] == 1 and out.status["state_epoch"] == 12


def test_a_sender_without_an_epoch_is_taken_as_restarted_after_a_silence(loops):
    loop = loops(**{"service.watchdog_timeout_s": 0.1})
    robot = Robot(loop, epoch=0)
    for _ in range(300):
        robot.step()
    error = robot.state(seq=1, t=0.0, now=robot.now + DT)  # seq 1 while the stream goes on: out of order
    assert error is not None and "out of order: seq 1 after 300" in error["reason"] and error["seq"] == 1
    error, out = robot.step(seq=1, t=0.0, now=robot.now + 0.1)  # after a watchdog period of silence: a restart
    assert error is None and out.state_seq == 1 and loop.restarts == 1


def test_seq_wraps_at_2_to_the_32(loops):
    loop = loops()
    robot = Robot(loop, seq=2**32 - 3)
    seqs = []
    for _ in range(6):
        error, out = robot.step()
        assert error is None
        seqs.append(out.state_seq)
    assert seqs == [2**32 - 2, 2**32 - 1, 0, 1, 2, 3] and loop.restarts == 0


def test_one_state_with_a_huge_seq_does_not_hold_the_robot(loops):
    loop = loops(**{"service.watchdog_timeout_s": 0.1})
    robot = Robot(loop)
    for _ in range(5590):
        robot.state()
    robot.step()
    # seq 4294967295 is 5592 steps *before* 5591 in serial arithmetic: refused, the stream goes on.
    error = loop.on_joint_state(encode_joint_state(2**32 - 1, robot.t, robot.q, epoch=robot.epoch), robot.now)
    assert error is not None and "out of order: seq 4294967295 after 5591" in error["reason"]
    error, out = robot.step()
    assert error is None and loop.phase != "holding"
    # A state 2**30 ahead is taken; the robot's own stream is refused only until that sequence falls silent.
    assert (
        loop.on_joint_state(encode_joint_state(robot.seq + 2**30, robot.t, robot.q, epoch=robot.epoch), robot.now)
        is None
    )
    assert robot.state(now=robot.now + 0.05) is not None
    assert robot.state(now=robot.now + 0.06) is None and loop.restarts == 1


# -- target and grasp sequences: per sender, bounded ------------------------------------------------------------
def test_target_seqs_are_ordered_per_sender_and_cannot_lock_out_the_next_sender(loops):
    loop = loops()
    Robot(loop).step()
    grasp = {"grasp": "pinch"}
    assert loop.on_grasp(encode_json(grasp | {"seq": 2**53 - 1, "sender": "a"}), 0.0) is None
    assert loop.on_grasp(encode_json(grasp | {"seq": 1, "sender": "b"}), 0.0) is None  # another sender: its own order
    assert loop.on_grasp(encode_json(grasp | {"seq": 1}), 0.0) is None  # no sender: seq only tags the message
    error = loop.on_grasp(encode_json(grasp | {"seq": 5, "sender": "a"}), 0.0)
    assert "out of order: seq 5 after 9007199254740991 from sender 'a'" in error["reason"]
    assert loop.on_reset(encode_json({"seq": 1}), 0.0) is None  # a new episode forgets every sender's order
    assert loop.on_grasp(encode_json(grasp | {"seq": 5, "sender": "a"}), 0.0) is None


def test_the_senders_remembered_are_bounded(loops):
    loop = loops()
    for i in range(3 * MAX_SENDERS):
        assert loop.on_grasp(encode_json({"grasp": "pinch", "seq": 10, "sender": f"s{i}"}), 0.0) is None
    assert len(loop.state.seqs) == MAX_SENDERS  # the order table is part of the state
    error = loop.on_grasp(encode_json({"grasp": "pinch", "seq": 9, "sender": f"s{3 * MAX_SENDERS - 1}"}), 0.0)
    assert error is not None  # the most recent senders are the ones remembered
    assert loop.on_grasp(encode_json({"grasp": "pinch", "seq": 9, "sender": "s0"}), 0.0) is None  # the oldest forgotten


# -- a failing tick is a fault: held posture, an error, the loop goes on -------------------------------------------
def test_a_tick_that_fails_holds_the_posture_and_the_loop_goes_on(loops, monkeypatch):
    loop = loops()
    robot = Robot(loop)
    robot.reach()
    previous = robot.q.copy()

    def broken(*args, **kwargs):
        raise FloatingPointError("overflow in a place no check foresaw")

    monkeypatch.setattr(loop.controller, "tick", broken)
    error, out = robot.step()
    assert error is None and out.error is not None and out.error["fault"]
    assert "FloatingPointError" in out.error["reason"] and out.error["key"] == "cds/icub/joint_command"
    np.testing.assert_array_equal(out.command, previous)  # the posture, held
    assert loop.phase == "idle" and loop.faults == 1 and loop.rejected == 0
    robot.reach()  # a new target starts a new reach (the broken controller was replaced)
    assert loop.faults == 1


def test_a_reset_forgets_the_last_ik_status(loops):
    loop = loops()
    robot = Robot(loop)
    robot.reach()
    assert "ik" in loop.tick(robot.now).status
    assert loop.on_reset(encode_json({}), robot.now) is None
    _, out = robot.step()
    assert "ik" not in out.status and out.status["phase"] == "idle"


def test_the_status_names_the_applied_target_and_grasp(loops):
    loop = loops()
    robot = Robot(loop)
    robot.step()
    p, _ = loop.ik.frame_pose(loop.ik.frame_name("power"))
    assert loop.on_target(encode_json({"position": (p + [-0.15, -0.08, -0.05]).tolist(), "seq": 41}), 0.0) is None
    _, out = robot.step()
    assert out.status["target_seq"] == 41 and out.status["grasp_seq"] is None
    assert loop.on_grasp(json.dumps({"v": 1, "grasp": "pinch", "seq": 42}).encode(), robot.now) is None
    _, out = robot.step()
    assert (out.status["target_seq"], out.status["grasp_seq"]) == (41, 42)
    # The record is what a subscriber decodes: plain lists where the JSON has lists.
    assert json.loads(json.dumps(out.status)) == out.status
    assert type(out.status["xi_m"]) is list and type(out.status["xi_s"]["fingers"]) is list
    assert out.status["target"] == pytest.approx((p + [-0.15, -0.08, -0.05]).tolist())


# -- fuzzing the loop with the hostile classes ------------------------------------------------------------------
from hostile import hostile_targets  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(
    payloads=st.lists(hostile_targets(UNIX), min_size=1, max_size=4), key=st.sampled_from(["target", "grasp", "reset"])
)
def test_fuzz_hostile_classes_are_rejected_and_never_break_a_tick(fuzz_loop, payloads, key):
    loop, robot = fuzz_loop
    handler = {"target": loop.on_target, "grasp": loop.on_grasp, "reset": loop.on_reset}[key]
    before = loop.rejected
    for payload in payloads:
        error = handler(payload, robot.now)
        assert error is not None, payload[:80]  # every one of these classes is invalid on every key
        assert len(error["reason"]) < 400
        previous = robot.q.copy()
        error, out = robot.step()
        assert error is None and out.error is None
        check_command(loop, previous, out.command)
    assert loop.rejected == before + len(payloads) and loop.faults == 0


_seq_ops = st.lists(
    st.one_of(
        st.just(("next", 0)),
        st.integers(1, 2**32 - 1).map(lambda s: ("jump", s)),  # the same session, any seq
        st.integers(0, 2**32 - 1).map(lambda e: ("epoch", e)),  # a new session (restart)
        st.integers(1, 100).map(lambda k: ("wrap", k)),  # run the counter across 2**32 in two steps
    ),
    min_size=1,
    max_size=8,
)


@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(ops=_seq_ops)
def test_fuzz_seq_resets_jumps_and_wraps_never_lock_the_robot_out(fuzz_loop, ops):
    loop, robot = fuzz_loop
    for op, value in ops:
        if op == "jump":
            error = robot.state(seq=value)
            if error is not None:
                assert "out of order" in error["reason"]
                robot.seq = loop.state.robot.seq  # the robot goes on from the sequence in use
        elif op == "epoch":
            robot.epoch = value if value != robot.epoch else value ^ 1
            robot.seq, robot.t = 0, 0.0
        elif op == "wrap":  # two steps just short of half the counter: across the wrap, each in sequence
            for _ in range(2):
                assert robot.state(seq=(robot.seq + 2**31 - value) % 2**32) is None
        # Whatever came before, the robot's next state in sequence is answered at once.
        previous = robot.q.copy()
        error, out = robot.step()
        assert error is None and out.state_seq == robot.seq and out.command is not None
        assert np.all(np.isfinite(out.command)) and np.all(
            np.abs(out.command - previous) <= loop.desc.velocity * DT + 1e-9
        )


@pytest.fixture(scope="module")
def fuzz_loop(loops):
    loop = loops(clock="realtime", **{"service.watchdog_timeout_s": 10.0})
    robot = Robot(loop)
    robot.reach()
    return loop, robot


def test_the_ik_is_chosen_by_the_configuration_and_an_ik_made_by_a_function_is_made_anew_at_a_reset(
    loops, small_grasp_set
):
    from cds_service.kinematics.dls import DLSIK
    from cds_service.kinematics.ik import WholeBodyIK

    assert isinstance(loops().ik, WholeBodyIK)
    loop = loops(**{"ik.solver": "dls"})
    assert isinstance(loop.ik, DLSIK)
    robot = Robot(loop)
    start, _ = loop.ik.pose(robot.q, loop.ik.frame_name("power"))
    target = start + [-0.15, -0.08, -0.05]  # where Robot.reach sends it
    robot.reach(ticks=150)  # the DLS IK drives a coupled reach like the QP
    p, _ = loop.ik.pose(robot.q, loop.ik.frame_name("power"))
    assert np.linalg.norm(p - target) < 0.3 * np.linalg.norm(start - target)
    made = []

    def make():
        made.append(DLSIK(loop.ik.settings))
        return made[-1]

    config = load_config(overrides={"service.rate_hz": 1.0 / DT, "service.clock": "lockstep"}, environ={})
    factory_loop = ControlLoop(small_grasp_set, config, ik=make)
    assert factory_loop.ik is made[0]
    assert factory_loop.on_reset(encode_json({}), 0.0) is None
    assert len(made) == 2 and factory_loop.ik is made[1]  # a fresh IK for the new episode
    given = DLSIK(loop.ik.settings)
    kept_loop = ControlLoop(small_grasp_set, config, ik=given)
    assert kept_loop.on_reset(encode_json({}), 0.0) is None and kept_loop.ik is given


def test_the_watchdogs_hold_is_logged_once_with_its_reason_and_its_end_once(loops, caplog):
    loop = loops(**{"service.watchdog_timeout_s": 0.1})
    robot = Robot(loop)
    for _ in range(3):
        robot.step()
    with caplog.at_level("INFO", logger="cds_service.service"):
        for k in range(1, 30):  # the robot falls silent for 0.29 s: 29 ticks, 19 of them past the timeout
            loop.tick(robot.now + k * DT)
        robot.now += 29 * DT
        held = [r for r in caplog.records if "watchdog" in r.getMessage()]
        assert loop.phase == "holding" and len(held) == 1 and held[0].levelname == "WARNING"
        assert "no joint state for 0.1" in held[0].getMessage() and "timeout 0.1 s" in held[0].getMessage()
        robot.step()
        robot.step()
    back = [r.getMessage() for r in caplog.records if "watchdog" in r.getMessage()][1:]
    assert loop.phase != "holding" and back == ["watchdog: joint states again; idle"]


def test_the_target_it_converged_on_sent_again_leaves_it_converged_and_a_new_one_starts_a_reach(loops):
    loop = loops()
    robot = Robot(loop)
    p, _ = loop.ik.frame_pose(loop.ik.frame_name("power"))
    target = (p + [-0.05, -0.03, -0.02]).tolist()
    robot.step()
    assert loop.on_target(encode_json({"position": target}), robot.now) is None
    for _ in range(1500):
        robot.step()
        if loop.phase == "converged":
            break
    assert loop.phase == "converged"
    for _ in range(3):  # a replay or a client sending its target again
        assert loop.on_target(encode_json({"position": target}), robot.now) is None
        robot.step()
        assert loop.phase == "converged"
    # The hand pushed 1 cm off (an object, the fingers closing on it): the master speeds up again, the phase stays.
    robot.q = robot.q.copy()
    robot.q[loop.desc.index([loop.arm.joints[-4]])[0]] += 0.05  # the elbow
    robot.step()
    assert loop.phase == "converged" and not loop.controller.state.converged
    moved = (np.array(target) + [0.02, 0.0, 0.0]).tolist()
    assert loop.on_target(encode_json({"position": moved}), robot.now) is None
    robot.step()
    assert loop.phase == "reaching"


def test_a_robot_that_does_not_follow_is_said_to_have_stalled_with_its_distance_and_one_that_does_is_not(loops):
    loop = loops(**{"service.stalled_after_s": 0.2})
    robot = Robot(loop)
    robot.reach(ticks=20)  # a robot that follows its commands: not stalled over two windows
    following = [robot.step()[1].status for _ in range(40)]
    assert [s["stalled"] for s in following] == [None] * 40 and following[-1]["phase"] == "reaching"
    stuck = robot.q.copy()
    statuses = []
    for _ in range(45):  # the robot stops following: its joints stay where they are
        robot.state()
        robot.q = stuck
        statuses.append(loop.tick(robot.now).status)
    said = [s["stalled"] for s in statuses if s["stalled"]]
    assert said and all(s["phase"] == "reaching" for s in statuses)  # said, and the reach goes on
    hand, _ = loop.ik.pose(stuck, loop.setup.hand_frames["power"])
    distance_mm = 1e3 * np.linalg.norm(hand - np.asarray(statuses[-1]["target"]))
    assert said[-1].startswith(f"stalled {distance_mm:.1f} mm short of the target: the hand came 0.0 mm nearer")
    # Not before one window (0.2 s = 20 ticks) of not following.
    assert statuses.index(next(s for s in statuses if s["stalled"])) >= 19
    # A new target starts a new watch: nothing is said until a window of it has passed.
    p = np.asarray(statuses[-1]["target"]) + [0.0, 0.02, 0.0]
    assert loop.on_target(encode_json({"position": p.tolist()}), robot.now) is None
    _, out = robot.step()
    assert out.status["stalled"] is None


def test_teleoperation_follows_the_pose_and_the_closure_and_holds_when_the_stream_stops(loops):
    from cds_service.service.protocol import TeleopMsg

    loop = loops(**{"service.teleop_timeout_s": 0.1})
    robot = Robot(loop)
    robot.step()
    p, R = loop.ik.frame_pose(loop.ik.frame_name("power"))
    goal = p + [0.0, 0.03, 0.02]
    closed = loop.setup.postures["power_palm_down"].closed
    previous = None
    for _ in range(60):  # the operator streams the same pose, closed fingers, every tick
        assert loop.take("teleop", TeleopMsg(goal, closure=1.0, grasp="power_palm_down"), robot.now).error is None
        _, out = robot.step()
        check_command(loop, previous, out.command)  # within the velocity and position limits
        previous = out.command
    assert out.status["phase"] == "teleop" and out.status["teleop"]["stale"] is False
    hand, R_now = loop.ik.pose(out.command, loop.setup.hand_frames["power"])
    assert np.linalg.norm(hand - goal) < 0.003  # the hand is where the operator put it
    assert np.allclose(R_now, R, atol=0.05)  # no orientation asked: the one it had
    motors = loop.setup.hand.to_motors(out.command[loop.setup.fingers_idx])
    np.testing.assert_allclose(motors, loop.setup.hand.clip(closed), atol=1e-9)  # closure 1: the grasp's closed posture
    # The stream stops: after teleop_timeout_s (10 ticks) the hand holds; a new message resumes.
    outs = [robot.step()[1] for _ in range(20)]
    stale = [o.status["teleop"]["stale"] for o in outs]
    assert not any(stale[:9]) and all(stale[11:])
    np.testing.assert_array_equal(outs[-1].command, outs[-2].command)
    assert loop.take("teleop", TeleopMsg(goal + [0.0, 0.0, 0.02], closure=0.0), robot.now).error is None
    _, out = robot.step()
    assert out.status["teleop"]["stale"] is False and out.status["teleop"]["closure"] == 0.0
    # Leaving teleoperation: idle, the posture held.
    assert loop.take("teleop", TeleopMsg(active=False), robot.now).error is None
    _, out = robot.step()
    assert out.status["phase"] == "idle" and out.status["teleop"] is None
    # A target after teleoperation is a CDS reach from where the hand is.
    assert loop.take("teleop", TeleopMsg(goal, closure=0.5), robot.now).error is None
    robot.step()
    assert loop.on_target(encode_json({"position": (p + [-0.15, -0.08, -0.05]).tolist()}), robot.now) is None
    _, out = robot.step()
    assert out.status["phase"] == "reaching" and out.status["teleop"] is None


def test_a_bad_teleoperation_message_is_refused_by_name_and_the_hand_goes_on(loops):
    loop = loops()
    robot = Robot(loop)
    robot.step()
    p, _ = loop.ik.frame_pose(loop.ik.frame_name("power"))
    for payload, reason in [
        ({"position": p.tolist(), "closure": 1.5, "seq": 3}, "field 'closure' must be a number in \\[0, 1\\]"),
        ({"closure": 0.5}, "field 'position' is needed while active"),
        ({"position": [5.0, 0.0, 0.0]}, "teleop pose \\[5.0, 0.0, 0.0\\] is outside the workspace"),
        ({"position": p.tolist(), "grasp": "tripod"}, "no grasp 'tripod' in the robot profile"),
    ]:
        error = loop.take("teleop", encode_json(payload), robot.now).error
        assert error is not None and error["key"] == "cds/icub/teleop", payload
        assert re.search(reason, error["reason"]), error
    assert loop.rejected == 4 and robot.step()[1].status["phase"] == "idle"


def test_what_waits_for_a_joint_state_is_the_last_of_each_kind_not_every_message(loops):
    """A service with no robot (or one the watchdog holds) keeps one target and one grasp waiting, not thousands."""
    loop = loops()
    p = [-0.37, 0.10, 0.0]
    for k in range(300):
        assert loop.on_target(encode_json({"position": [p[0], p[1], 0.001 * k]}), 0.0) is None
        assert loop.on_grasp(encode_json({"grasp": "pinch" if k % 2 else "power_palm_down"}), 0.0) is None
        loop.tick(0.01 * k)
    assert loop.phase == "waiting" and len(loop.state.pending) == 2
    robot = Robot(loop)
    _, out = robot.step()  # the first joint state: the last target and the last grasp are applied
    assert out.status["target"] == pytest.approx([p[0], p[1], 0.299]) and out.status["grasp"] == "pinch"
