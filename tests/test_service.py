"""The service and a scripted kinematic robot in one process over loopback Zenoh."""

import dataclasses
import json
import os
import queue
import time

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("placo")

from conftest import free_port  # noqa: E402
from hostile import hostile_targets  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from rigs import Rig, check_command  # noqa: E402

from cds_service.config import load_config  # noqa: E402
from cds_service.kinematics.body import clear_of  # noqa: E402
from cds_service.service.control.loop import ControlLoop  # noqa: E402
from cds_service.service.protocol import (
    decode_joint_command,
    decode_json,
    decode_reply,
    encode_joint_state,
    encode_json,
)  # noqa: E402
from cds_service.service.session import open_session, peer_of  # noqa: E402
from cds_service.service.transport.node import ServiceNode  # noqa: E402


@pytest.fixture
def rig(small_grasp_set):
    r = Rig(small_grasp_set)
    yield r
    r.close()


def test_a_reach_runs_over_zenoh_and_answers_every_state(rig):
    target = rig.target_near_hand()
    rig.robot.send_target(target.tolist())
    previous = None
    for _ in range(150):
        seq = rig.robot.seq + 1
        cmd = rig.robot.step()
        assert cmd.state_seq == seq
        check_command(rig, previous, cmd)
        previous = cmd.positions
    last = rig.status()
    assert last["phase"] in ("reaching", "converged")
    assert np.linalg.norm(last["xi_m"]) < 0.02  # 1.5 s of a 17 cm reach
    assert last["grasp"] == "power_palm_down"
    assert rig.errors(timeout=0.05, n=0) == []


def test_grasp_switch_mid_reach_is_a_perturbation(rig):
    rig.robot.send_target(rig.target_near_hand().tolist())
    for _ in range(30):
        rig.robot.step()
    rig.robot.send_grasp("pinch")
    rig.robot.step()
    last = rig.status()
    assert last["grasp"] == "pinch" and last["perturbations"] == 1
    assert last["alpha"] > 0 and last["beta"] > 0


def test_target_jump_applies_on_the_next_tick(rig):
    first = rig.target_near_hand()
    rig.robot.send_target(first.tolist())
    for _ in range(40):
        rig.robot.step()
    jumped = first + np.array([0.0, 0.08, 0.0])
    rig.robot.send_target(jumped.tolist())
    rig.robot.step()
    last = rig.status()
    np.testing.assert_allclose(last["target"], jumped)
    assert last["perturbations"] == 1


@pytest.mark.parametrize(
    ("key", "payload", "reason"),
    [
        ("joint_state", b"garbage", "shorter than"),
        ("joint_state", encode_joint_state(99, 0.0, np.zeros(5)), "has 5 joints"),
        ("joint_state", encode_joint_state(99, 0.0, np.full(60, np.nan)), "NaN"),
        ("target", b"{not json", "not valid JSON"),
        ("target", encode_json({"position": "here"}), "list of 3 numbers"),
        ("target", b'{"v": 1, "position": [NaN, 0, 0]}', "not valid JSON"),
        ("target", encode_json({"position": [5.0, 0.0, 0.0]}), "outside the workspace"),
        ("target", encode_json({"position": [-0.02, 0.0, -0.05]}), "is inside the robot's body (waist)"),
        ("target", encode_json({"position": [-0.42, 0.18, -0.15]}), "is below the table top"),
        ("target", encode_json({"position": [-0.3, 0.1, 0.0], "stamp": -100.0}), "stale"),
        ("target", b'{"v": 2, "position": [0, 0, 0]}', "field 'v' must be 1"),
        ("grasp", encode_json({"grasp": "tripod"}), "unknown grasp 'tripod'"),
        ("grasp", encode_json({"grasp": 3}), "non-empty string"),
    ],
)
def test_each_bad_input_is_rejected_with_its_reason_and_key_and_the_loop_goes_on(rig, key, payload, reason):
    rig.robot.step()
    publisher = {"joint_state": rig.robot.pub_state, "target": rig.robot.pub_target, "grasp": rig.robot.pub_grasp}[key]
    publisher.put(payload)
    errors = rig.errors()
    assert len(errors) == 1
    assert errors[0]["key"] == f"cds/icub/{key}" and reason in errors[0]["reason"]
    previous = rig.robot.q.copy()
    cmd = rig.robot.step()  # the loop goes on
    check_command(rig, previous, cmd)


def test_out_of_order_messages_are_rejected(rig):
    rig.robot.send_target(rig.target_near_hand().tolist(), seq=5)
    rig.robot.step()
    rig.robot.send_target(rig.target_near_hand().tolist(), seq=4, wait=False)
    errors = rig.errors()
    assert f"out of order: seq 4 after 5 from sender '{rig.robot.sender}'" in errors[0]["reason"]
    assert errors[0]["seq"] == 4  # the error names the message it rejects
    # The same session's seq 1 again, while its stream goes on: out of order.
    rig.robot.pub_state.put(encode_joint_state(1, 0.0, rig.robot.q, epoch=rig.robot.epoch))
    errors = rig.errors()
    assert errors[0]["key"] == "cds/icub/joint_state" and "out of order" in errors[0]["reason"]
    assert errors[0]["seq"] == 1


def test_queries_answer_health_config_and_models(rig):
    rig.robot.step()
    session = rig.robot.session
    health = [decode_json(r.ok.payload.to_bytes()) for r in session.get("cds/icub/query/health", timeout=5.0)]
    assert health and health[0]["alive"] and health[0]["clock"] == "lockstep"
    config = [decode_json(r.ok.payload.to_bytes()) for r in session.get("cds/icub/query/config", timeout=5.0)]
    assert config[0]["service"]["rate_hz"] == 100.0
    models = [decode_reply(r.ok.payload.to_bytes()) for r in session.get("cds/icub/query/models", timeout=5.0)]
    assert set(models[0]["grasps"]) == {"power_palm_down", "pinch", "power_palm_up"} and len(models[0]["joints"]) == 60
    keep_out = models[0]["keep_out"]
    fingers = [f"l_{f}" for f in ("thumb", "index", "middle", "little")]
    assert [p["name"] for p in keep_out["body"]["parts"]] == [
        "torso",
        "waist",
        "head",
        "l_upper_arm",
        "l_forearm",
        "l_hand",
        *fingers,
    ]
    assert keep_out["table"]["top_z"] == -0.1 and keep_out["body"]["margin_m"] == 0.02
    assert [f["frame"] for f in keep_out["reach"]["frames"]] == ["r_power_grasp", "r_pinch"]
    assert not clear_of(keep_out, [-0.65, 0.55, 0.35]) and clear_of(keep_out, [-0.37, 0.1, -0.03])


def test_liveliness_token_and_clean_shutdown(small_grasp_set):
    r = Rig(small_grasp_set)
    try:
        tokens = [str(rep.ok.key_expr) for rep in r.robot.session.liveliness().get("cds/icub/alive/**", timeout=2.0)]
        assert tokens == ["cds/icub/alive/service"]
    finally:
        assert r.close() is False  # the loop thread ended
    observer = open_session(dataclasses.replace(peer_of(r.config.zenoh), mode="peer"))  # a peer opens alone
    try:
        assert list(observer.liveliness().get("cds/icub/alive/**", timeout=0.5)) == []
    finally:
        observer.close()


def test_watchdog_holds_the_posture_and_resumes(small_grasp_set):
    # The watchdog is about silence on the runner's clock: a manual clock makes 0.25 s of it without waiting.
    r = Rig(small_grasp_set, clock="realtime", manual_clock=True, **{"service.watchdog_timeout_s": 0.05})
    try:
        r.robot.send_target(r.target_near_hand().tolist())
        r.stream(10)
        streamed = r.loop.tick_count
        r.advance(0.25)  # 25 periods with no joint state
        statuses = r.statuses_through(r.loop.tick_count)
        held = [s for s in statuses if s["watchdog"]]
        assert held and held[-1]["phase"] == "holding"
        assert all(s["tick"] > streamed + 4 for s in held)  # not before 0.05 s of silence (5 periods)
        # The silence's commands were sent; wait for them on the queue (Zenoh delivers on its own thread).
        raw = r.robot.drain(r.robot.commands, decode=False)
        deadline = time.monotonic() + 3.0
        while len(raw) < 20 and time.monotonic() < deadline:
            try:
                raw.append(r.robot.commands.get(timeout=max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                break
        raw += r.robot.drain(r.robot.commands, decode=False)
        silent = [decode_joint_command(p).positions for _, p in raw]
        assert len(silent) >= 20
        np.testing.assert_array_equal(silent[-2], silent[-1])  # holding: the same posture
        r.stream(5)
        statuses = r.statuses_through(r.loop.tick_count)
        resumed = [s for s in statuses if not s["watchdog"]]
        assert resumed and resumed[-1]["phase"] in ("reaching", "converged")
    finally:
        r.close()


def _run_scripted(grasp_set):
    r = Rig(grasp_set)
    try:
        target = r.target_near_hand()
        stream = []
        for tick in range(120):
            if tick == 5:
                r.robot.send_target(target.tolist())
            if tick == 50:
                r.robot.send_target((target + np.array([0.0, 0.06, 0.0])).tolist())
            if tick == 80:
                r.robot.send_grasp("pinch")
            stream.append(r.robot.step().positions.tobytes())
        return stream
    finally:
        r.close()


def test_lockstep_runs_are_deterministic(small_grasp_set):
    assert _run_scripted(small_grasp_set) == _run_scripted(small_grasp_set)


_json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=False) | st.integers() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
_payloads = st.one_of(
    st.binary(max_size=1200),
    st.builds(
        lambda d: json.dumps(d).encode(),
        st.dictionaries(
            st.sampled_from(["v", "position", "quat", "hold", "grasp", "seq", "stamp", "x"]), _json_values, max_size=5
        ),
    ),
    st.builds(
        lambda d: json.dumps({"v": 1, **d}).encode(),
        st.dictionaries(
            st.sampled_from(["position", "quat", "hold", "grasp", "seq", "stamp"]), _json_values, max_size=4
        ),
    ),
    hostile_targets(time.time()),  # sizes, depths, magnitudes, bools for numbers, far-off stamps
)


@pytest.mark.parametrize("key", ["joint_state", "target", "grasp", "reset"])
def test_fuzz_every_input_key(rig, key):
    robot = rig.robot
    publisher = {
        "joint_state": robot.pub_state,
        "target": robot.pub_target,
        "grasp": robot.pub_grasp,
        "reset": robot.pub_reset,
    }[key]
    sent = {"n": 0}
    previous = {"q": None}

    @settings(max_examples=1000, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(payload=_payloads)
    def one(payload):
        publisher.put(payload)
        sent["n"] += 1
        cmd = rig.robot.step()
        check_command(rig, previous["q"], cmd)
        previous["q"] = cmd.positions

    one()
    assert sent["n"] >= 1000
    errors = rig.errors(timeout=3.0, n=rig.loop.rejected)
    assert len(errors) == rig.loop.rejected  # every rejection reported, one message each
    assert all(e["key"] == f"cds/icub/{key}" for e in errors)
    assert rig.loop.rejected >= 0.9 * sent["n"]  # random payloads are almost never valid
    assert rig.thread.is_alive()


def test_the_tick_that_applies_a_target_publishes_its_status_naming_its_command(small_grasp_set):
    r = Rig(small_grasp_set, **{"service.status_rate_hz": 10.0})  # status every 10 ticks otherwise
    try:
        first = r.target_near_hand()
        r.robot.send_target(first.tolist())
        for _ in range(23):
            r.robot.step()
        r.robot.drain(r.robot.statuses)
        jumped = first + np.array([0.0, 0.08, 0.0])
        r.robot.send_target(jumped.tolist())
        cmd = r.robot.step()
        status = r.status()  # published on this tick although 24 is not a multiple of 10
        np.testing.assert_allclose(status["target"], jumped)
        assert status["perturbations"] == 1
        assert status["command_seq"] == cmd.seq
    finally:
        r.close()


class _Publisher:
    """A stand-in zenoh publisher: records what is put, and from which thread; can be held."""

    def __init__(self):
        import threading

        self.puts, self.threads = [], []
        self.entered, self.release = threading.Event(), threading.Event()
        self.release.set()

    def put(self, payload):
        import threading

        self.entered.set()
        self.release.wait(5.0)
        self.puts.append(decode_json(payload))
        self.threads.append(threading.current_thread().name)


def test_telemetry_publishes_in_order_off_the_calling_thread_and_drops_when_behind():
    from cds_service.service.transport.node import Telemetry

    pub = _Publisher()
    t = Telemetry(pub)
    for k in range(10):
        t.put({"tick": k, "xi_m": [0.1 * k, 0.0, 0.0]})
    t.close()
    assert [p["tick"] for p in pub.puts] == list(range(10)) and t.dropped == 0
    assert set(pub.threads) == {"cds-telemetry"}

    pub = _Publisher()
    pub.release.clear()  # the publisher is stuck: records pile up
    t = Telemetry(pub, max_backlog=4)
    t.put({"tick": 0})
    assert pub.entered.wait(5.0)  # record 0 is being published; 1-4 wait, 5-7 are dropped
    for k in range(1, 8):
        t.put({"tick": k})
    assert t.dropped == 3
    pub.release.set()
    t.close()
    assert [p["tick"] for p in pub.puts] == [0, 1, 2, 3, 4]


def test_real_time_statuses_arrive_in_tick_order_after_their_commands(small_grasp_set):
    r = Rig(small_grasp_set, clock="realtime", manual_clock=True)
    try:
        r.robot.send_target(r.target_near_hand().tolist())
        commands = r.stream(30)
        statuses = r.statuses_through(r.loop.tick_count)
        assert r.node.telemetry is not None and r.node.telemetry.dropped == 0
        ticks = [(s["tick"], s["recomputed"]) for s in statuses]  # a recomputed tick follows its first computation
        assert len(ticks) >= 20 and ticks == sorted(set(ticks))  # every status once, in order
        seen = {c.seq for c in commands}
        named = [s["command_seq"] for s in statuses if s["command_seq"] is not None]
        assert named and set(named) <= seen  # each status names a command that was published
        assert any(s["phase"] == "reaching" for s in statuses)
    finally:
        r.close()


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="thread affinity is Linux only")
def test_the_control_thread_runs_on_its_configured_cpu_and_nothing_else_moves(small_grasp_set):
    from cds_service.errors import ConfigError

    before = os.sched_getaffinity(0)
    cpu = max(before)
    r = Rig(small_grasp_set, clock="realtime", manual_clock=True, **{"service.cpu_affinity": [cpu]})
    try:
        r.clock.settle()  # the runner waits: its telemetry thread started, its own thread pinned
        control = os.sched_getaffinity(r.thread.native_id)
        telemetry = os.sched_getaffinity(r.node.telemetry.native_id)
    finally:
        r.close()
    assert control == {cpu}
    assert telemetry == before and os.sched_getaffinity(0) == before
    # A CPU this process may not use is refused before the service opens anything.
    config = load_config(overrides={"service.cpu_affinity": [max(before) + 1000]}, environ={})
    with pytest.raises(ConfigError, match=r"cpu_affinity = \[\d+\]: CPU\(s\) \[\d+\] are not available"):
        ServiceNode(r.loop, config)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="thread affinity is Linux only")
def test_a_service_run_on_the_callers_thread_gives_its_cpus_back(small_grasp_set):
    before = os.sched_getaffinity(0)
    config = load_config(
        overrides={
            "service.clock": "lockstep",
            "service.cpu_affinity": [min(before)],
            "zenoh.listen": [f"tcp/127.0.0.1:{free_port()}"],
        },
        environ={},
    )
    seen = []
    with ServiceNode(ControlLoop(small_grasp_set, config), config) as node:
        next_message = node.ports.next_message  # the runner waits for messages on its (the control) thread
        node.ports.next_message = lambda timeout: seen.append(os.sched_getaffinity(0)) or next_message(timeout)
        node.run(duration_s=0.05)
    assert seen and all(cpus == {min(before)} for cpus in seen) and os.sched_getaffinity(0) == before


def test_a_message_whose_handling_fails_is_rejected_and_the_service_goes_on(rig, monkeypatch):
    rig.robot.send_target(rig.target_near_hand().tolist())
    for _ in range(5):
        rig.robot.step()

    take = rig.loop.take

    def broken(kind, payload, now):
        if kind == "joint_state":
            return take(kind, payload, now)
        raise MemoryError("no room")

    monkeypatch.setattr(rig.loop, "take", broken)
    rig.robot.send_grasp("pinch", wait=False)
    errors = rig.errors()
    assert errors and errors[0]["key"] == "cds/icub/grasp" and "MemoryError: no room" in errors[0]["reason"]
    previous = rig.robot.q.copy()
    check_command(rig, previous, rig.robot.step())
    assert rig.thread.is_alive() and rig.loop.rejected == 1


def test_a_failing_tick_is_published_as_a_fault_with_the_held_posture(rig, monkeypatch):
    rig.robot.send_target(rig.target_near_hand().tolist())
    for _ in range(5):
        rig.robot.step()
    monkeypatch.setattr(rig.loop.ik, "tick", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("QP blew up")))
    previous = rig.robot.q.copy()
    cmd = rig.robot.step()
    np.testing.assert_array_equal(cmd.positions, previous)
    errors = rig.errors()
    assert errors[0]["fault"] and "RuntimeError: QP blew up" in errors[0]["reason"]
    monkeypatch.undo()
    assert rig.robot.send_target(rig.target_near_hand().tolist())  # a new target: a new reach
    for _ in range(3):
        check_command(rig, rig.robot.q.copy(), rig.robot.step())
    assert rig.status()["phase"] == "reaching" and rig.thread.is_alive()


def test_a_restarted_robot_process_gets_its_first_command_at_once(rig):
    rig.robot.send_target(rig.target_near_hand().tolist())
    for _ in range(300):
        rig.robot.step()
    rig.robot.restart()  # a new process: a new epoch, seq and time from the start
    cmd = rig.robot.step(timeout_s=1.0)
    assert cmd.state_seq == 1
    assert rig.status()["restarts"] == 1
    assert rig.errors(timeout=0.05, n=0) == []


def test_a_rate_the_runner_cannot_hold_is_reported_as_degraded_in_the_health_reply(small_grasp_set, caplog):
    import logging

    r = Rig(small_grasp_set, clock="realtime", manual_clock=True)  # 100 Hz on a clock the test moves

    def health():
        replies = r.robot.session.get("cds/icub/query/health", timeout=5.0)
        return [decode_json(reply.ok.payload.to_bytes()) for reply in replies][0]

    try:
        r.stream(250)  # 2.5 s, a tick each period: held
        ok = health()
        assert ok["degraded"] is False and ok["held_rate_hz"] == pytest.approx(100.0, rel=0.02)
        with caplog.at_level(logging.WARNING, logger="cds_service.service"):
            for _ in range(30):  # 3 s in steps of 10 periods: each tick ends far behind its slot
                r.clock.advance(0.1)
        late = health()
    finally:
        r.close()
    assert late["degraded"] is True and late["overruns"] > 0
    warnings = [m for m in caplog.messages if "is not held" in m]
    assert len(warnings) == 1 and "rate_hz = 100 is not held" in warnings[0]
