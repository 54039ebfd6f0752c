"""ROS 2 over Zenoh, spoken as rmw_zenoh speaks it, with no ROS install.

With ``[ros2] enabled = true`` the service also talks to ROS 2 nodes that run
``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` on the same Zenoh network (ros2/rmw_zenoh,
``docs/design.md``). Under the namespace ``/<robot_id>`` (``[ros2] namespace``), node
``cds_service``:

================================  ===============================  =====
topic                             type                             way
================================  ===============================  =====
``<ns>/joint_commands``           ``sensor_msgs/msg/JointState``   out, one per command tick
``<ns>/cds/status``               ``std_msgs/msg/String``          out, the status record as JSON
``<ns>/cds/target``               ``geometry_msgs/msg/PoseStamped`` in, the object's pose (world frame)
``<ns>/cds/grasp``                ``std_msgs/msg/String``          in, a grasp name
``<ns>/cds/reset``                ``std_msgs/msg/Empty``           in, start a new episode
``/clock``                        ``rosgraph_msgs/msg/Clock``      out, the robot's clock (``[ros2] clock``)
``/rosout``                       ``rcl_interfaces/msg/Log``       out, the service's warnings and rejections
================================  ===============================  =====

Stamps are the robot's clock (the joint states' time): in lockstep that is the
simulation's, published on ``/clock`` so that ROS nodes run with ``use_sim_time``.

What goes on the wire is what rmw_zenoh puts there:

- key expressions ``<domain_id>/<fully qualified name>/<DDS type name>/<RIHS01 type hash>``;
- CDR payloads (little endian, with the 4-byte encapsulation header ``00 01 00 00``);
- an attachment on every sample: the int64 sequence number (from 1), the int64 source
  timestamp [ns since the epoch], the GID length (16) and the 16-byte publisher GID,
  which is rmw_zenoh's: the XXH3-128 hash of the publisher's liveliness token
  (:func:`rmw_gid`); a sample that comes without a valid attachment is refused, as
  rmw_zenoh's subscriptions drop it;
- liveliness tokens ``@ros2_lv/<domain>/<session id>/<node id>/<entity id>/<kind>/...``
  for the node (``NN``), its publishers (``MP``) and its subscriptions (``MS``), so
  ``ros2 node list`` and ``ros2 topic list`` see them.

CDR and the type hashes come from rosbags, the hash from xxhash
(``pip install 'cds_service[ros2]'``). The CDR decoders of the incoming types are built
when the bridge starts, so the first ROS message is answered as fast as a later one.

An incoming ROS message is translated into the service's own message (a target with
``position``, ``quat``, and as ``seq`` and ``sender`` the attachment's sequence number
and the publisher's GID) and queued like one: it meets the same validation, ordering
and safety as the native keys. What cannot be translated (bad CDR, a pose in another
frame than ``world``, a missing or bad attachment) is rejected on ``cds/<id>/errors``
with the ROS topic named. The translation runs in zenoh's callback (it publishes nothing); the
main thread does the rest.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ...config import Ros2Section
from ...errors import ProtocolError
from ..protocol import encode_json

__all__ = [
    "CLOCK",
    "EMPTY",
    "INCOMING",
    "JOINT_STATE",
    "LOG",
    "POSE_STAMPED",
    "STRING",
    "QOS_RELIABLE_VOLATILE_DEPTH_10",
    "Ros2Codec",
    "Ros2Topics",
    "Ros2Bridge",
    "topic_key",
    "liveliness_key",
    "dds_type_name",
    "encode_attachment",
    "decode_attachment",
    "rmw_gid",
    "translate",
    "from_sample",
]

JOINT_STATE = "sensor_msgs/msg/JointState"
CLOCK = "rosgraph_msgs/msg/Clock"
LOG = "rcl_interfaces/msg/Log"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
STRING = "std_msgs/msg/String"
EMPTY = "std_msgs/msg/Empty"
#: The ROS type of each incoming kind.
INCOMING = {"target": "geometry_msgs/msg/PoseStamped", "grasp": STRING, "reset": EMPTY}
#: rmw_zenoh's compact QoS for reliable, volatile, keep-last 10 (``qos_to_keyexpr``: defaults left empty).
QOS_RELIABLE_VOLATILE_DEPTH_10 = "::,10:,:,:,,"
#: Frames a target pose may be given in: the service's world frame.
WORLD_FRAMES = ("", "world")
_ATTACHMENT = struct.Struct("<qqB")
_GID_BYTES = 16


def dds_type_name(type_name: str) -> str:
    """``sensor_msgs/msg/JointState`` -> ``sensor_msgs::msg::dds_::JointState_`` (the name DDS and rmw_zenoh use)."""
    package, kind, name = type_name.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def _mangle(name: str) -> str:
    """A name as one key chunk: every ``/`` written ``%``; an empty name is ``%``."""
    return name.replace("/", "%") or "%"


def topic_key(domain_id: int, topic: str, type_name: str, type_hash: str) -> str:
    """The key expression of a topic: ``<domain>/<topic without its leading />/<DDS type>/<hash>``."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(type_name)}/{type_hash}"


def liveliness_key(
    domain_id: int,
    session_id: str,
    node_id: int,
    entity_id: int,
    kind: str,
    namespace: str,
    node: str,
    topic: tuple[str, str, str, str] | None = None,
    enclave: str = "",
) -> str:
    """A liveliness token's key; ``topic`` is (name, type, hash, qos) for a publisher or subscription."""
    if kind not in ("NN", "MP", "MS", "SS", "SC"):
        raise ValueError(f"unknown entity kind {kind!r}")
    key = (
        f"@ros2_lv/{domain_id}/{session_id}/{node_id}/{entity_id}/{kind}/{_mangle(enclave)}/{_mangle(namespace)}/{node}"
    )
    if topic is not None:
        name, type_name, type_hash, qos = topic
        key += f"/{_mangle(name)}/{dds_type_name(type_name)}/{type_hash}/{qos}"
    return key


def encode_attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """The attachment rmw_zenoh puts on every sample (33 bytes)."""
    if len(gid) != _GID_BYTES:
        raise ValueError(f"a GID has {_GID_BYTES} bytes, got {len(gid)}")
    return _ATTACHMENT.pack(seq, stamp_ns, _GID_BYTES) + gid


def decode_attachment(data: bytes, key: str = "") -> tuple[int, int, bytes]:
    """(sequence number, source timestamp [ns], GID) of an attachment; ProtocolError when malformed."""
    if len(data) != _ATTACHMENT.size + _GID_BYTES:
        raise ProtocolError(f"a ROS 2 attachment has {_ATTACHMENT.size + _GID_BYTES} bytes, got {len(data)}", key)
    seq, stamp_ns, n = _ATTACHMENT.unpack_from(data)
    if n != _GID_BYTES:
        raise ProtocolError(f"a ROS 2 attachment's GID length is {_GID_BYTES}, got {n}", key)
    return seq, stamp_ns, bytes(data[_ATTACHMENT.size :])


def rmw_gid(token_key: str) -> bytes:
    """rmw_zenoh's GID of an entity: the XXH3-128 hash of its liveliness token's key.

    rmw_zenoh copies the hash's low 64 bits, then its high 64 bits, each in the
    machine's (little-endian) byte order (``liveliness_utils.cpp``, ``Entity``).
    """
    try:
        import xxhash
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise ImportError("[ros2] needs xxhash: pip install 'cds_service[ros2]'") from exc
    return xxhash.xxh3_128_intdigest(token_key.encode()).to_bytes(_GID_BYTES, "little")


class Ros2Codec:
    """CDR for the three message types, and their RIHS01 hashes (rosbags' type store)."""

    def __init__(self):
        try:
            from rosbags.typesys import Stores, get_typestore
        except ImportError as exc:  # pragma: no cover - depends on the installed extras
            raise ImportError("[ros2] needs rosbags: pip install 'cds_service[ros2]'") from exc
        self.store = get_typestore(Stores.LATEST)
        t = self.store.types
        self._joint_state, self._header, self._time = (
            t[JOINT_STATE],
            t["std_msgs/msg/Header"],
            t["builtin_interfaces/msg/Time"],
        )
        self._string = t[STRING]
        self._empty = np.zeros(0)

    def warm(self) -> None:
        """Build the CDR code of every type this bridge sends or takes, now rather than on first use.

        rosbags generates a type's (de)serialiser the first time it meets the type (about
        50 ms here); a bridge that starts warm answers its first ROS message as fast as
        any other.
        """
        self.decode(self.pose_stamped(0.0, "world", (0.0, 0.0, 0.0)), POSE_STAMPED)
        self.decode(self.string(""), STRING)
        self.decode(self.empty(), EMPTY)
        self.decode(self.joint_state(0.0, ["j"], [0.0]), JOINT_STATE)
        self.decode(self.clock(0.0), CLOCK)
        self.decode(self.log(0.0, 30, "n", "m"), LOG)

    def type_hash(self, type_name: str) -> str:
        """RIHS01 hash of a message type (REP-2016)."""
        return self.store.hash_rihs01(type_name)

    def header(self, stamp_s: float, frame_id: str = ""):
        """A std_msgs/Header at ``stamp_s`` [s]."""
        sec, nanosec = divmod(round(stamp_s * 1e9), 1_000_000_000)  # nanosec in [0, 1e9), whatever the rounding
        return self._header(stamp=self._time(sec=sec, nanosec=nanosec), frame_id=frame_id)

    def joint_state(self, stamp_s: float, names, positions, velocities=None) -> bytes:
        """CDR of a JointState: positions, and velocities when given (no effort, as allowed)."""
        msg = self._joint_state(
            header=self.header(stamp_s),
            name=list(names),
            position=np.asarray(positions, dtype=np.float64),
            velocity=self._empty if velocities is None else np.asarray(velocities, dtype=np.float64),
            effort=self._empty,
        )
        return bytes(self.store.serialize_cdr(msg, JOINT_STATE))

    def pose_stamped(self, stamp_s: float, frame_id: str, position, quat=(0.0, 0.0, 0.0, 1.0)) -> bytes:
        """CDR of a PoseStamped (quaternion x, y, z, w)."""
        t = self.store.types
        x, y, z = (float(v) for v in position)
        qx, qy, qz, qw = (float(v) for v in quat)
        msg = t[POSE_STAMPED](
            header=self.header(stamp_s, frame_id),
            pose=t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=x, y=y, z=z),
                orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
            ),
        )
        return bytes(self.store.serialize_cdr(msg, POSE_STAMPED))

    def clock(self, stamp_s: float) -> bytes:
        """CDR of a rosgraph_msgs/Clock at ``stamp_s`` [s]."""
        t = self.store.types
        return bytes(self.store.serialize_cdr(t[CLOCK](clock=self.header(stamp_s).stamp), CLOCK))

    def log(self, stamp_s: float, level: int, name: str, text: str, function: str = "") -> bytes:
        """CDR of an rcl_interfaces/Log (``level``: 10 debug, 20 info, 30 warn, 40 error, 50 fatal)."""
        t = self.store.types
        msg = t[LOG](
            stamp=self.header(stamp_s).stamp, level=level, name=name, msg=text, file="", function=function, line=0
        )
        return bytes(self.store.serialize_cdr(msg, LOG))

    def empty(self) -> bytes:
        """CDR of a std_msgs/Empty."""
        return bytes(self.store.serialize_cdr(self.store.types[EMPTY](), EMPTY))

    def string(self, text: str) -> bytes:
        """CDR of a std_msgs/String."""
        return bytes(self.store.serialize_cdr(self._string(data=text), STRING))

    def decode(self, payload: bytes, type_name: str, key: str = ""):
        """A message from CDR; ProtocolError naming ``key`` when the bytes are not one."""
        try:
            return self.store.deserialize_cdr(bytes(payload), type_name)
        except Exception as exc:  # rosbags raises several types for truncated or garbled bytes
            raise ProtocolError(f"not a CDR-encoded {type_name} ({type(exc).__name__}: {exc})", key) from None


def translate(codec: Ros2Codec, kind: str, payload: bytes, key: str, seq: int | None, sender: str | None) -> bytes:
    """A ROS ``target`` (PoseStamped), ``grasp`` (String) or ``reset`` (Empty) as the service's own JSON message.

    ``seq`` and ``sender`` come from the sample's attachment (its sequence number and its
    publisher's GID). Raises ProtocolError naming ``key`` when the bytes are not one.
    """
    if kind == "target":
        msg = codec.decode(payload, POSE_STAMPED, key)
        frame = msg.header.frame_id
        if frame not in WORLD_FRAMES:
            raise ProtocolError(f"frame_id {frame!r}: targets are poses in the world frame ('world' or '')", key)
        p, q = msg.pose.position, msg.pose.orientation
        body: dict = {"position": [p.x, p.y, p.z], "quat": [q.x, q.y, q.z, q.w]}
        if not np.all(np.isfinite(body["position"] + body["quat"])):
            raise ProtocolError(f"pose must be finite, got position {body['position']} quat {body['quat']}", key)
    elif kind == "grasp":
        body = {"grasp": codec.decode(payload, STRING, key).data}
    else:
        codec.decode(payload, EMPTY, key)
        body = {}
    if seq is not None and seq >= 0:
        body["seq"] = seq
    if sender is not None:
        body["sender"] = sender
    return encode_json(body)  # NaN or inf become null: the native check refuses them by name


def from_sample(codec: Ros2Codec, kind: str, payload: bytes, attachment: bytes | None, topic: str) -> bytes:
    """A ROS sample (its CDR and its attachment) as the service's own JSON message.

    Raises ProtocolError naming ``topic`` (and the attachment's ``seq`` once it was read)
    when there is no attachment (rmw_zenoh drops such a sample, "Unable to obtain
    attachment"), a malformed one, or a payload :func:`translate` refuses.
    """
    if attachment is None:
        raise ProtocolError("a ROS 2 sample without an attachment (rmw_zenoh sends one with every sample)", topic)
    seq, _, gid = decode_attachment(attachment, topic)
    try:
        return translate(codec, kind, payload, topic, seq, f"ros2-{gid.hex()}")
    except ProtocolError as exc:
        exc.seq = seq
        raise


@dataclass(frozen=True)
class Ros2Topics:
    """The ROS 2 names of one robot's topics (``namespace`` empty: ``/<robot_id>``)."""

    robot_id: str
    namespace: str = ""

    @property
    def ns(self) -> str:
        """The namespace, with its leading ``/`` and none trailing."""
        ns = self.namespace or f"/{self.robot_id}"
        return "/" + ns.strip("/")

    @property
    def joint_commands(self) -> str:
        """Out: the joint position commands."""
        return f"{self.ns}/joint_commands"

    @property
    def status(self) -> str:
        """Out: the status records (JSON)."""
        return f"{self.ns}/cds/status"

    @property
    def target(self) -> str:
        """In: the object's pose."""
        return f"{self.ns}/cds/target"

    @property
    def grasp(self) -> str:
        """In: the grasp."""
        return f"{self.ns}/cds/grasp"

    @property
    def reset(self) -> str:
        """In: start a new episode."""
        return f"{self.ns}/cds/reset"


class Ros2Bridge:
    """The service's ROS 2 node on its Zenoh session (see the module docstring).

    Args:
        session: The service's zenoh session.
        section: ``[ros2]`` settings.
        robot_id: The robot's id (the default namespace).
        joint_names: The joint command's names, in order.
        enqueue: Called from zenoh's threads with ``(kind, payload, arrival)``: kind
            ``ros2_target``, ``ros2_grasp`` or ``ros2_reset`` with the translated native JSON, or
            ``ros2_rejected`` with ``(ROS topic, reason, seq)``.
        now: The clock that stamps arrivals (the runner's).
        publish_clock: Publish the robot's clock on ``/clock`` (with every command).
    """

    node_name = "cds_service"

    def __init__(
        self,
        session,
        section: Ros2Section,
        robot_id: str,
        joint_names,
        enqueue: Callable,
        now: Callable[[], float] = time.monotonic,
        publish_clock: bool = False,
    ):
        self.codec = Ros2Codec()
        self._now = now
        self.publishes_clock = publish_clock
        self.section = section
        self.topics = Ros2Topics(robot_id, section.namespace)
        self.joint_names = tuple(joint_names)
        self._enqueue = enqueue
        self._session = session
        self._zid = str(session.zid())
        self._seq = {"joint_commands": 0, "status": 0, "clock": 0, "rosout": 0}
        self.codec.warm()
        self.keys = {
            "joint_commands": self._key(self.topics.joint_commands, JOINT_STATE),
            "status": self._key(self.topics.status, STRING),
            "clock": self._key("/clock", CLOCK),
            "rosout": self._key("/rosout", LOG),
            "target": self._key(self.topics.target, POSE_STAMPED),
            "grasp": self._key(self.topics.grasp, STRING),
            "reset": self._key(self.topics.reset, EMPTY),
        }
        self._entities: list = []
        self._declare()

    def _key(self, topic: str, type_name: str) -> str:
        return topic_key(self.section.domain_id, topic, type_name, self.codec.type_hash(type_name))

    def token_key(self, entity_id: int, kind: str, topic: str | None = None, type_name: str | None = None) -> str:
        """The liveliness token's key of this node's entity ``entity_id`` (0: the node itself)."""
        spec = None
        if topic is not None and type_name is not None:
            spec = (topic, type_name, self.codec.type_hash(type_name), QOS_RELIABLE_VOLATILE_DEPTH_10)
        return liveliness_key(
            self.section.domain_id, self._zid, 0, entity_id, kind, self.topics.ns, self.node_name, spec
        )

    def _declare(self) -> None:
        s, t = self._session, self.topics
        tokens = {
            "node": self.token_key(0, "NN"),
            "joint_commands": self.token_key(1, "MP", t.joint_commands, JOINT_STATE),
            "status": self.token_key(2, "MP", t.status, STRING),
            "target": self.token_key(3, "MS", t.target, POSE_STAMPED),
            "grasp": self.token_key(4, "MS", t.grasp, STRING),
            "reset": self.token_key(7, "MS", t.reset, EMPTY),
            "rosout": self.token_key(5, "MP", "/rosout", LOG),
        }
        if self.publishes_clock:
            tokens["clock"] = self.token_key(6, "MP", "/clock", CLOCK)
        #: Each publisher's GID, as rmw_zenoh derives it from the publisher's token.
        self.gids = {name: rmw_gid(key) for name, key in tokens.items() if name in self._seq}
        self._pub_commands = s.declare_publisher(self.keys["joint_commands"])
        self._pub_status = s.declare_publisher(self.keys["status"])
        self._pub_rosout = s.declare_publisher(self.keys["rosout"])
        self._pub_clock = s.declare_publisher(self.keys["clock"]) if self.publishes_clock else None
        subs = [
            s.declare_subscriber(self.keys["target"], lambda sample: self._on_sample("target", sample)),
            s.declare_subscriber(self.keys["grasp"], lambda sample: self._on_sample("grasp", sample)),
            s.declare_subscriber(self.keys["reset"], lambda sample: self._on_sample("reset", sample)),
        ]
        declared = [s.liveliness().declare_token(key) for key in tokens.values()]
        pubs = [self._pub_commands, self._pub_status, self._pub_rosout, self._pub_clock]
        self._entities = [*(p for p in pubs if p is not None), *subs, *declared]

    # -- out -----------------------------------------------------------------------------------------
    def _put(self, name: str, publisher, payload: bytes) -> None:
        self._seq[name] += 1
        publisher.put(payload, attachment=encode_attachment(self._seq[name], time.time_ns(), self.gids[name]))

    def publish_command(self, positions, stamp_s: float) -> None:
        """One JointState (sim or robot time ``stamp_s``) on ``<ns>/joint_commands``."""
        self._put("joint_commands", self._pub_commands, self.codec.joint_state(stamp_s, self.joint_names, positions))

    def publish_clock(self, stamp_s: float) -> None:
        """The robot's clock on ``/clock`` (when this bridge publishes it)."""
        if self._pub_clock is not None:
            self._put("clock", self._pub_clock, self.codec.clock(stamp_s))

    def publish_log(self, level: int, text: str, function: str = "") -> None:
        """A line on ``/rosout`` from logger ``<node>`` (level 30: a warning, 40: an error), stamped with Unix time."""
        self._put("rosout", self._pub_rosout, self.codec.log(time.time(), level, self.node_name, text, function))

    def publish_status(self, record_json: str) -> None:
        """A status record (JSON text) as a std_msgs/String on ``<ns>/cds/status``."""
        self._put("status", self._pub_status, self.codec.string(record_json))

    # -- in (zenoh's threads: translate and queue, publish nothing) ----------------------------------
    def topic_of(self, kind: str) -> str:
        """The ROS topic of an incoming ``kind`` ("target", "grasp" or "reset")."""
        return getattr(self.topics, kind)

    def _on_sample(self, kind: str, sample) -> None:
        arrival = self._now()
        topic = self.topic_of(kind)
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        try:
            native = from_sample(self.codec, kind, sample.payload.to_bytes(), attachment, topic)
        except ProtocolError as exc:
            self._enqueue("ros2_rejected", (topic, str(exc), exc.seq), arrival)
            return
        self._enqueue(f"ros2_{kind}", native, arrival)

    def close(self) -> None:
        """Undeclare the publishers, subscriptions and liveliness tokens."""
        for entity in self._entities:
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - already undeclared or session gone
                pass
        self._entities = []
