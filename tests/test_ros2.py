"""ROS 2 over Zenoh as rmw_zenoh speaks it: golden keys, CDR round trips, and a loopback run."""

import json
import time

import numpy as np
import pytest

pytest.importorskip("rosbags")

from cds_service.errors import ConfigError, ProtocolError  # noqa: E402
from cds_service.service.bridges.ros2 import (  # noqa: E402
    JOINT_STATE,
    POSE_STAMPED,
    QOS_RELIABLE_VOLATILE_DEPTH_10,
    STRING,
    Ros2Codec,
    decode_attachment,
    encode_attachment,
    liveliness_key,
    topic_key,
)

# From ros2/rmw_zenoh docs/design.md ("Topic and Service name mapping", "Graph Cache").
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


@pytest.fixture(scope="module")
def codec():
    return Ros2Codec()


def test_key_expressions_and_type_hashes_are_rmw_zenohs(codec):
    assert codec.type_hash(STRING) == STRING_HASH
    assert topic_key(0, "/chatter", STRING, STRING_HASH) == f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert (
        topic_key(0, "/robot1/chatter", STRING, STRING_HASH)
        == f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    )
    assert (
        liveliness_key(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 0, "NN", "", "listener")
        == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    )
    sub = ("/chatter", STRING, STRING_HASH, QOS_RELIABLE_VOLATILE_DEPTH_10)
    assert liveliness_key(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 10, "MS", "", "listener", sub) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
        f"{STRING_HASH}/::,10:,:,:,,"
    )
    # A namespace is mangled like a topic name.
    assert "/MP/%/%icub/cds_service/%icub%joint_commands/sensor_msgs::msg::dds_::JointState_/RIHS01_" in liveliness_key(
        0,
        "ab",
        0,
        1,
        "MP",
        "/icub",
        "cds_service",
        ("/icub/joint_commands", JOINT_STATE, codec.type_hash(JOINT_STATE), "q"),
    )


def test_cdr_round_trips_through_rosbags_with_the_encapsulation_header(codec):
    names = [f"j{i}" for i in range(5)]
    q = np.linspace(-1.0, 1.0, 5)
    raw = codec.joint_state(12.25, names, q)
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR, little endian
    msg = codec.store.deserialize_cdr(raw, JOINT_STATE)
    assert list(msg.name) == names and np.array_equal(msg.position, q) and msg.velocity.size == 0
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 250_000_000)
    stamp = codec.header(2.9999999999).stamp  # rounds up to the next second, never to 1e9 ns
    assert (stamp.sec, stamp.nanosec) == (3, 0)
    text = json.dumps({"phase": "reaching"})
    assert codec.decode(codec.string(text), STRING).data == text
    with pytest.raises(ProtocolError, match="not a CDR-encoded geometry_msgs/msg/PoseStamped"):
        codec.decode(b"\x00\x01\x00\x00\x01", POSE_STAMPED, "0/icub/cds/target/x/y")


def test_the_attachment_is_sequence_timestamp_and_gid():
    gid = bytes(range(16))
    raw = encode_attachment(7, 1_700_000_000_123_456_789, gid)
    assert len(raw) == 33 and raw[:8] == (7).to_bytes(8, "little") and raw[16] == 16
    assert decode_attachment(raw) == (7, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ProtocolError, match="33 bytes, got 32"):
        decode_attachment(raw[:-1], "k")


def test_the_gid_is_the_xxh3_128_hash_of_the_token_as_rmw_zenoh_computes_it():
    from cds_service.service.bridges.ros2 import rmw_gid

    # A node token as rmw_zenoh declares it (ros2 topic echo's CLI node). Golden value from the
    # reference XXH3-128 (Cyan4973's C library): canonical digest 92817a37c15351cd831b1f610638dc74,
    # i.e. high64 92817a37c15351cd, low64 831b1f610638dc74; rmw_zenoh copies low64 then high64, each
    # little-endian (liveliness_utils.cpp, Entity constructor).
    token = "@ros2_lv/0/22363ddafe5dc19901b95b42cce0393b/0/0/NN/%/%/_ros2cli_1106"
    assert rmw_gid(token) == bytes.fromhex("74dc3806611f1b83cd5153c1377a8192")
    assert rmw_gid(token + "x") != rmw_gid(token)


def test_the_decoders_are_built_before_the_first_message():
    from cds_service.service.bridges.ros2 import POSE_STAMPED, STRING

    codec = Ros2Codec()
    assert POSE_STAMPED not in codec.store.cache  # rosbags builds a type's code on first use (about 50 ms)
    codec.warm()
    assert {POSE_STAMPED, STRING, JOINT_STATE} <= set(codec.store.cache)


def test_a_ros_namespace_ros_would_refuse_is_refused_by_name():
    from cds_service.config import load_config

    assert load_config(overrides={"ros2.namespace": "/lab/icub_1"}, environ={}).ros2.namespace == "/lab/icub_1"
    with pytest.raises(ConfigError, match=r"\[ros2\] namespace = '/lab/1icub'"):
        load_config(overrides={"ros2.namespace": "/lab/1icub"}, environ={})
    with pytest.raises(ConfigError, match=r"\[ros2\] domain_id = 300: must be in \[0, 232\]"):
        load_config(overrides={"ros2.domain_id": 300}, environ={})


@pytest.fixture
def ros_rig(small_grasp_set):
    pytest.importorskip("placo")
    from rigs import Rig, RosPeer

    from cds_service.service.session import open_session, peer_of

    rig = Rig(small_grasp_set, **{"ros2.enabled": True})
    session = open_session(peer_of(rig.config.zenoh))
    peer = RosPeer(session, Ros2Codec())
    yield rig, peer, session
    session.close()
    rig.close()


def _wait(pred, timeout=3.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.002)
    return False


def test_a_ros_node_sees_the_topics_drives_the_robot_and_gets_every_command(ros_rig):
    rig, peer, session = ros_rig
    # The graph a ROS 2 node builds from the liveliness tokens: the node, two publishers, two subscriptions.
    tokens = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok]
    kinds = sorted(t.split("/")[5] for t in tokens)
    assert kinds == ["MP", "MP", "MP", "MP", "MS", "MS", "MS", "NN"], tokens  # + /rosout, /clock; target, grasp, reset
    assert any("/MS/%/%icub/cds_service/%icub%cds%target/geometry_msgs::msg::dds_::PoseStamped_/" in t for t in tokens)
    assert _wait(lambda: peer.pub_target.matching_status.matching)
    # The bridge was built warm: the first ROS message meets ready decoders.
    from cds_service.service.bridges.ros2 import POSE_STAMPED, STRING

    assert {POSE_STAMPED, STRING} <= set(rig.node.ports.ros2.codec.store.cache)

    for _ in range(3):
        rig.robot.step()
    peer.grasp("pinch")
    peer.pose(rig.target_near_hand(), frame_id="world")
    acks: list = []
    assert _wait(lambda: acks.extend(rig.robot.drain(rig.robot.accepted)) or len(acks) >= 2)
    assert {a["key"] for a in acks} == {"cds/icub/grasp", "cds/icub/target"}  # the native path took them
    before = rig.robot.q.copy()
    rig.robot.step()  # within one tick, the reach starts
    status = rig.status()
    assert status["phase"] == "reaching" and status["grasp"] == "pinch"
    assert np.abs(rig.robot.q - before).max() > 0.0
    n_ticks = 40
    for _ in range(n_ticks - 1):
        rig.robot.step()
    assert np.abs(rig.robot.q - before).max() > 0.01  # the pose moved the robot

    # One JointState on the ROS key for every command tick, decodable by rosbags, equal to the native command.
    assert _wait(lambda: peer.commands.qsize() >= n_ticks + 3)
    cmds = [peer.codec.decode(peer.commands.get_nowait(), JOINT_STATE) for _ in range(peer.commands.qsize())]
    assert len(cmds) == n_ticks + 3
    assert list(cmds[-1].name) == list(rig.loop.desc.joint_names)
    np.testing.assert_array_equal(cmds[-1].position, rig.robot.q)
    stamps = [c.header.stamp.sec + 1e-9 * c.header.stamp.nanosec for c in cmds]
    assert np.all(np.diff(stamps) > 0)
    # Each command's attachment: seq from 1, and the GID rmw_zenoh derives from the publisher's token.
    import xxhash

    publisher = next(t for t in tokens if "/MP/" in t and "%joint_commands/" in t)
    gid = xxhash.xxh3_128_intdigest(publisher.encode()).to_bytes(16, "little")
    attachments = [decode_attachment(peer.attachments.get_nowait()) for _ in range(peer.attachments.qsize())]
    assert [a[0] for a in attachments] == list(range(1, len(cmds) + 1))
    assert {a[2] for a in attachments} == {gid}


def test_ros_messages_meet_the_native_validation_and_bad_ones_are_rejected_by_name(ros_rig):
    from cds_service.service.bridges.ros2 import CLOCK, LOG

    rig, peer, session = ros_rig
    logs, clocks = [], []
    codec = peer.codec
    subs = [
        session.declare_subscriber(topic_key(0, "/rosout", LOG, codec.type_hash(LOG)), lambda s: logs.append(s)),
        session.declare_subscriber(topic_key(0, "/clock", CLOCK, codec.type_hash(CLOCK)), lambda s: clocks.append(s)),
    ]
    assert _wait(lambda: peer.pub_target.matching_status.matching)
    rig.robot.step()
    peer.pose(rig.target_near_hand(), frame_id="base_link")
    peer.pose([5.0, 0.0, 0.0])  # outside the workspace: the native check
    peer.grasp("no_such_grasp")
    peer.pose([float("nan"), 0.0, 0.0])
    peer._put(peer.pub_target, b"\x00\x01\x00\x00garbage")  # a ROS key, but not a PoseStamped
    errors = []
    assert _wait(lambda: errors.extend(rig.robot.drain(rig.robot.errors)) or len(errors) >= 5)
    reasons = {e["reason"]: e for e in errors}
    text = " | ".join(reasons)
    assert "frame_id 'base_link'" in text and "unknown grasp 'no_such_grasp'" in text
    assert "not a CDR-encoded geometry_msgs/msg/PoseStamped" in text and "workspace" in text
    assert "pose must be finite, got position [nan, 0.0, 0.0]" in text
    # Every error names the ROS topic the message came on (the translated ones also the native key).
    assert {e["key"] for e in errors} == {"/icub/cds/target", "/icub/cds/grasp"}, errors
    frame = next(e for r, e in reasons.items() if "frame_id" in r)
    assert frame["key"] == "/icub/cds/target" and frame["seq"] == 1
    workspace = next(e for r, e in reasons.items() if "workspace" in r)
    assert workspace["native_key"] == "cds/icub/target" and workspace["seq"] == 2
    cmd = rig.robot.step()  # the service goes on, holding the posture
    assert np.all(np.isfinite(cmd.positions)) and rig.loop.phase != "reaching"
    # Each rejection is a warning on /rosout from the node; the lockstep robot's clock is on /clock.
    assert _wait(lambda: len(logs) >= 5)
    lines = [codec.decode(s.payload.to_bytes(), LOG) for s in logs]
    assert {m.level for m in lines} == {30} and {m.name for m in lines} == {"cds_service"}
    assert any("rejected /icub/cds/grasp: unknown grasp 'no_such_grasp'" in m.msg for m in lines)
    assert _wait(lambda: len(clocks) >= 2)
    ticks = [codec.decode(s.payload.to_bytes(), CLOCK).clock for s in clocks]
    assert ticks[-1].sec + 1e-9 * ticks[-1].nanosec == pytest.approx(rig.robot.t - rig.loop.dt, abs=1e-9)
    assert all(s.attachment is not None for s in logs + clocks)
    for sub in subs:
        sub.undeclare()


def test_a_ros_sample_without_an_attachment_is_refused_and_never_applied(ros_rig):
    rig, peer, _ = ros_rig
    rig.robot.step()
    peer.pub_grasp.put(peer.codec.string("pinch"))  # well-formed CDR, but no attachment: rmw_zenoh drops it
    peer.pub_target.put(peer.codec.pose_stamped(0.0, "world", rig.target_near_hand()))
    errors = rig.errors(timeout=3.0, n=2)
    assert sorted(e["key"] for e in errors) == ["/icub/cds/grasp", "/icub/cds/target"]
    assert all("without an attachment" in e["reason"] and e["seq"] is None for e in errors)
    for _ in range(3):
        rig.robot.step()
    assert rig.robot.drain(rig.robot.accepted) == []  # nothing acknowledged
    assert rig.loop.phase != "reaching" and rig.loop.controller.grasp != "pinch"


def test_without_the_ros2_extra_the_service_and_the_recorder_say_what_to_install(
    small_grasp_set, monkeypatch, tmp_path
):
    pytest.importorskip("placo")
    import sys

    from cds_service.config import load_config
    from cds_service.errors import CDSError
    from cds_service.service.control.loop import ControlLoop
    from cds_service.service.session import free_loopback_port
    from cds_service.service.tools import record, replay
    from cds_service.service.transport.node import ServiceNode

    monkeypatch.setitem(sys.modules, "rosbags.typesys", None)  # as if rosbags were not installed
    config = load_config(
        overrides={"ros2.enabled": True, "zenoh.listen": [f"tcp/127.0.0.1:{free_loopback_port()}"]}, environ={}
    )
    with pytest.raises(ConfigError, match=r"\[ros2\] enabled = true, but \[ros2\] needs rosbags: pip install"):
        ServiceNode(ControlLoop(small_grasp_set, config), config)
    with pytest.raises(CDSError, match="cds record needs the ros2 extra"):
        record(config, tmp_path / "x.mcap", duration_s=0.1)
    monkeypatch.setitem(sys.modules, "mcap.reader", None)
    with pytest.raises(CDSError, match="cds replay needs the ros2 extra"):
        replay(config, tmp_path / "x.mcap")


def test_cds_bench_ros2_counts_the_ticks_to_a_fresh_services_first_target(small_grasp_set_path):
    pytest.importorskip("placo")
    from cds_service.bench.ros2 import markdown, run

    rows = run(starts=1, model=str(small_grasp_set_path), out=lambda *_: None)
    assert set(rows) == {"native", "ros2", "ros2 (cold decoders)"}
    assert all(r["missed"] == 0 and r["ticks"][0] >= 1 for r in rows.values())  # each first target moved the robot
    assert markdown(rows).count("\n| ") == 4  # the header row and one per way in
