"""MCAP recording and replay: what the robot received is what the file holds, read by the independent reader."""

import json
import time

import numpy as np
import pytest

pytest.importorskip("mcap_ros2")
pytest.importorskip("placo")

from rigs import Rig  # noqa: E402

from cds_service.service.bridges.recording import Recorder, read_events, replay  # noqa: E402
from cds_service.service.session import open_session, peer_of  # noqa: E402


@pytest.fixture
def rig(small_grasp_set):
    r = Rig(small_grasp_set)
    yield r
    r.close()


def _read(path):
    """Every message by topic, decoded by mcap-ros2-support from the file's own schemas."""
    from types import SimpleNamespace

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    by_topic: dict = {}
    with open(path, "rb") as f:
        for schema, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            by_topic.setdefault(channel.topic, []).append(SimpleNamespace(schema=schema, ros_msg=msg))
    return by_topic


def test_a_recorded_lockstep_run_reads_back_as_the_commands_the_robot_received(rig, tmp_path):
    path = tmp_path / "run.mcap"
    # On the robot's own session: it publishes the joint states, targets and grasps and receives
    # the service's output (peers do not forward for each other; a deployment records through its router).
    session = rig.robot.session
    received = []
    with Recorder(session, "icub", path) as rec:
        rig.robot.send_grasp("pinch")
        rig.robot.send_target(rig.target_near_hand().tolist())
        for _ in range(30):
            received.append(rig.robot.step().positions.copy())
        jumped = rig.target_near_hand() + 0.02
        rig.robot.send_target(jumped.tolist())  # a perturbation
        for _ in range(20):
            received.append(rig.robot.step().positions.copy())
    assert rec.undecodable == 0
    topics = _read(path)
    assert set(topics) >= {"/icub/joint_states", "/icub/joint_commands", "/icub/cds/target", "/icub/cds/grasp"}
    commands = [m.ros_msg for m in topics["/icub/joint_commands"]]
    assert len(commands) == len(received)
    for msg, q in zip(commands, received, strict=True):
        np.testing.assert_array_equal(np.asarray(msg.position), q)
    assert list(commands[0].name) == list(rig.loop.desc.joint_names)  # asked of the service
    assert len(topics["/icub/joint_states"]) == len(received)
    assert [m.ros_msg.data for m in topics["/icub/cds/grasp"]] == ["pinch"]
    poses = [m.ros_msg.pose.position for m in topics["/icub/cds/target"]]
    assert len(poses) == 2 and poses[1].x == jumped[0]
    assert all(m.schema.encoding == "ros2msg" for ms in topics.values() for m in ms)
    status = [json.loads(m.ros_msg.data) for m in topics["/icub/cds/status"]]
    assert status and {"phase", "grasp"} <= set(status[-1])
    keys = [k for _, k, _ in read_events(path)]
    assert keys == ["grasp", "target", "target"]


def test_replay_sends_the_recorded_targets_and_grasps_as_a_new_sender(rig, tmp_path):
    path = tmp_path / "run.mcap"
    session = open_session(peer_of(rig.config.zenoh))
    try:
        with Recorder(rig.robot.session, "icub", path):
            rig.robot.send_grasp("pinch")
            rig.robot.send_target(rig.target_near_hand().tolist())
            rig.robot.step()
        rig.robot.send_reset()
        rig.robot.drain(rig.robot.accepted)
        lines: list = []
        assert replay(session, "icub", path, speed=50.0, out=lines.append) == 2
    finally:
        session.close()

    acks: list = []
    deadline = time.monotonic() + 3.0
    while len(acks) < 2 and time.monotonic() < deadline:
        acks += rig.robot.drain(rig.robot.accepted)
        time.sleep(0.01)
    # Zenoh orders one key, not two: at 50x the grasp and the target are 1 ms apart and may swap.
    assert sorted((a["key"], a["seq"]) for a in acks) == [("cds/icub/grasp", 1), ("cds/icub/target", 2)]
    assert all('"sender": "replay-' in line for line in lines)
    rig.robot.step()
    assert rig.loop.controller.grasp == "pinch" and rig.loop.phase == "reaching"


def test_cds_record_through_a_service_in_router_mode_gets_both_sides(small_grasp_set, tmp_path):
    import threading

    from cds_service.service.tools import record

    rig = Rig(small_grasp_set, **{"zenoh.mode": "router"})  # the robot and the recorder connect as clients
    try:
        lines: list = []
        path = tmp_path / "cli.mcap"
        t = threading.Thread(target=record, args=(rig.config, path), kwargs={"duration_s": 1.5, "out": lines.append})
        t.start()
        time.sleep(0.5)  # the recorder's subscriptions are declared
        rig.robot.send_target(rig.target_near_hand().tolist())
        for _ in range(20):
            rig.robot.step()
        t.join()
    finally:
        rig.close()
    counts = dict(item.split(" ") for item in lines[-1].split(": ", 1)[1].split(", "))
    assert int(counts["joint_state"]) == 20 and int(counts["joint_command"]) == 20 and counts["target"] == "1"


def _acks(robot, n, timeout=3.0):
    """At least ``n`` acknowledgements, waited for on the robot's queue."""
    import queue

    from cds_service.service.protocol import decode_reply

    out, deadline = robot.drain(robot.accepted), time.monotonic() + timeout
    while len(out) < n and (left := deadline - time.monotonic()) > 0:
        try:
            out.append(decode_reply(robot.accepted.get(timeout=left)))
        except queue.Empty:
            break
    return out


def test_a_session_driven_over_ros_is_recorded_and_replays_to_the_same_commands(small_grasp_set, tmp_path):
    from rigs import RosPeer

    from cds_service.service.bridges.ros2 import Ros2Codec

    path = tmp_path / "ros.mcap"
    driven = Rig(small_grasp_set, **{"ros2.enabled": True})
    session = open_session(peer_of(driven.config.zenoh))
    try:
        peer = RosPeer(session, Ros2Codec())
        with Recorder(session, "icub", path, ros2=driven.config.ros2):
            for _ in range(3):
                driven.robot.step()
            peer.reset()
            assert len(_acks(driven.robot, 1)) == 1  # a new episode: the reset first
            peer.grasp("pinch")
            peer.pose(driven.target_near_hand())
            assert len(_acks(driven.robot, 2)) == 2
            recorded = [driven.robot.step().positions for _ in range(30)]
    finally:
        session.close()
        driven.close()
    events = read_events(path)
    assert [key for _, key, _ in events] == ["reset", "grasp", "target"]
    assert all(message["sender"].startswith("ros2-") for _, _, message in events)
    assert len(_read(path)["/icub/cds/target"]) == 1  # the PoseStamped as sent, on its channel

    again = Rig(small_grasp_set)  # a fresh service, no ROS: the replay speaks the native keys
    session = open_session(peer_of(again.config.zenoh))
    try:
        for _ in range(3):
            again.robot.step()
        assert replay(session, "icub", path, speed=1.0, out=lambda *_: None) == 3  # spaced as recorded
        assert len(_acks(again.robot, 3)) == 3
        replayed = [again.robot.step().positions for _ in range(30)]
    finally:
        session.close()
        again.close()
    assert np.abs(recorded[-1] - recorded[0]).max() > 0.01  # the reach moved the robot
    np.testing.assert_array_equal(np.array(replayed), np.array(recorded))


def test_teleoperation_is_recorded_as_an_event(tmp_path):
    from conftest import free_port

    from cds_service.config import ZenohSection
    from cds_service.service.protocol import Keys, encode_json
    from cds_service.service.session import wait_for_subscriber

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = open_session(ZenohSection(mode="peer", listen=[endpoint], connect=[]))
    teacher = open_session(ZenohSection(mode="client", listen=[], connect=[endpoint]))
    keys = Keys("icub")
    try:
        with Recorder(hub, "icub", tmp_path / "teach.mcap", joint_names=["a"]):
            pub = teacher.declare_publisher(keys.teleop)
            assert wait_for_subscriber(pub, 5.0)
            for k in range(3):
                pub.put(encode_json({"position": [-0.3, 0.1, 0.02 * k], "closure": 0.3 * k, "seq": k + 1}))
                time.sleep(0.05)
            time.sleep(0.2)
    finally:
        teacher.close()
        hub.close()
    events = read_events(tmp_path / "teach.mcap")
    assert [key for _, key, _ in events] == ["teleop"] * 3
    assert [m["closure"] for _, _, m in events] == pytest.approx([0.0, 0.3, 0.6])
