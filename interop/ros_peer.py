"""A ROS 2 node's side of rmw_zenoh's wire, on whatever eclipse-zenoh this interpreter has.

Run by ``make interop`` in a virtualenv of its own (an older eclipse-zenoh than the
service's, such as the one rmw_zenoh ships in a ROS distribution), against a running
service with ``[ros2] enabled``. It imports nothing of cds_service: the keys, the
attachment and the GIDs are written here from rmw_zenoh's sources
(``liveliness_utils.cpp``, ``attachment_helpers.cpp``), CDR comes from rosbags.

It reads the service's liveliness tokens, publishes a grasp and a target as an
rmw_zenoh publisher does (CDR and the 33-byte attachment), and takes the
JointStates the service publishes. It prints one JSON line of what it found and
exits 0 when everything held, 1 otherwise.

    python interop/ros_peer.py --connect tcp/127.0.0.1:7447 --target -0.3 0.1 0.0
"""

from __future__ import annotations

import argparse
import json
import queue
import secrets
import struct
import sys
import time
from importlib import metadata

import xxhash
import zenoh
from rosbags.typesys import Stores, get_typestore

DOMAIN = 0
NS = "icub"
POSE, STRING, JOINT_STATE = "geometry_msgs/msg/PoseStamped", "std_msgs/msg/String", "sensor_msgs/msg/JointState"


def dds(type_name: str) -> str:
    """``std_msgs/msg/String`` -> ``std_msgs::msg::dds_::String_``."""
    package, kind, name = type_name.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def open_peer(endpoint: str):
    """A peer session connected to ``endpoint`` only (no scouting), as a test network wants it."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(conf)


class RosNode:
    """The wire side of an rmw_zenoh node: typed keys, CDR, the 33-byte attachment."""

    def __init__(self, session):
        self.session = session
        self.store = get_typestore(Stores.LATEST)
        self.gid = secrets.token_bytes(16)
        self.seq = 0

    def key(self, topic: str, type_name: str) -> str:
        """``<domain>/<ns>/<topic>/<DDS type>/<RIHS01 hash>``."""
        return f"{DOMAIN}/{NS}/{topic}/{dds(type_name)}/{self.store.hash_rihs01(type_name)}"

    def put(self, publisher, cdr: bytes) -> None:
        """Publish as rmw_zenoh does: seq from 1, source time [ns], GID length 16, GID."""
        self.seq += 1
        publisher.put(cdr, attachment=struct.pack("<qqB", self.seq, time.time_ns(), 16) + self.gid)

    def pose(self, position) -> bytes:
        """CDR of a PoseStamped in the world frame."""
        t = self.store.types
        header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="world")
        x, y, z = (float(v) for v in position)
        pose = t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )
        return bytes(self.store.serialize_cdr(t[POSE](header=header, pose=pose), POSE))

    def string(self, text: str) -> bytes:
        """CDR of a String."""
        return bytes(self.store.serialize_cdr(self.store.types[STRING](data=text), STRING))


def drive(node: RosNode, target, grasp: str, n_commands: int) -> list[tuple[bytes, bytes | None]]:
    """Send the grasp and the target once commands flow; the next ``n_commands`` JointStates and attachments."""
    got: queue.SimpleQueue = queue.SimpleQueue()
    s = node.session
    sub = s.declare_subscriber(
        node.key("joint_commands", JOINT_STATE),
        lambda x: got.put((x.payload.to_bytes(), x.attachment.to_bytes() if x.attachment is not None else None)),
    )
    grasp_pub = s.declare_publisher(node.key("cds/grasp", STRING))
    target_pub = s.declare_publisher(node.key("cds/target", POSE))
    got.get(timeout=10.0)  # commands flow: the service's session and ours see each other
    node.put(grasp_pub, node.string(grasp))
    node.put(target_pub, node.pose(target))
    while not got.empty():
        got.get_nowait()
    commands = [got.get(timeout=10.0) for _ in range(n_commands)]
    sub.undeclare()
    return commands


def summary(node: RosNode, tokens: list[str], commands) -> dict:
    """What the commands and their attachments show, against what rmw_zenoh would send."""
    decoded = [node.store.deserialize_cdr(payload, JOINT_STATE) for payload, _ in commands]
    att = [struct.unpack_from("<qqB", a) + (a[17:],) if a is not None and len(a) == 33 else None for _, a in commands]
    publisher = next((t for t in tokens if "/MP/" in t and "%joint_commands/" in t), None)
    gid = xxhash.xxh3_128_intdigest(publisher.encode()).to_bytes(16, "little") if publisher else None
    pairs = zip(att, att[1:], strict=False)
    return {
        "commands": len(decoded),
        "joints": len(decoded[-1].name),
        "moved_rad": max(abs(a - b) for a, b in zip(decoded[-1].position, decoded[0].position, strict=True)),
        "attachments_ok": all(a is not None and a[2] == 16 for a in att),
        "seq_increasing": all(a and b and b[0] == a[0] + 1 for a, b in pairs),
        "gid_is_rmw_zenohs": gid is not None and all(a is not None and a[3] == gid for a in att),
    }


def main() -> int:
    """Run the checks against the service at ``--connect``; print the findings as JSON."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--target", type=float, nargs=3, required=True)
    ap.add_argument("--grasp", default="pinch")
    ap.add_argument("--commands", type=int, default=20, help="JointStates to take after the target")
    args = ap.parse_args()
    found: dict = {"zenoh": metadata.version("eclipse-zenoh")}
    session = open_peer(args.connect)
    try:
        node = RosNode(session)
        tokens = [str(r.ok.key_expr) for r in session.liveliness().get(f"@ros2_lv/{DOMAIN}/**", timeout=5.0) if r.ok]
        found["tokens"] = sorted(t.split("/")[5] for t in tokens)
        found |= summary(node, tokens, drive(node, args.target, args.grasp, args.commands))
    finally:
        session.close()
    found["ok"] = bool(
        found["tokens"] == ["MP", "MP", "MP", "MP", "MS", "MS", "MS", "NN"]
        and found["attachments_ok"]
        and found["seq_increasing"]
        and found["gid_is_rmw_zenohs"]
        and found["moved_rad"] > 0.0
    )
    print(json.dumps(found))
    return 0 if found["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
