"""Recording one robot's traffic as MCAP with ROS 2 schemas, and replaying its targets and grasps.

:class:`Recorder` subscribes to one robot's native keys (``cds/<id>/...``) and writes
an MCAP file (the ``mcap`` package) whose channels carry ROS 2 messages (CDR, schemas
in the ``ros2msg`` encoding, from rosbags), so Foxglove and PlotJuggler open it:

=============================  ===============================  ==========================
channel                        type                             from
=============================  ===============================  ==========================
``<ns>/joint_states``          ``sensor_msgs/msg/JointState``   ``joint_state`` (positions, velocities)
``<ns>/joint_commands``        ``sensor_msgs/msg/JointState``   ``joint_command``
``<ns>/cds/target``            ``geometry_msgs/msg/PoseStamped`` ``target`` (position, quat)
``<ns>/cds/grasp``             ``std_msgs/msg/String``          ``grasp`` (the grasp's name)
``<ns>/cds/status``            ``std_msgs/msg/String``          ``status`` (JSON)
``<ns>/cds/errors``            ``std_msgs/msg/String``          ``errors`` (JSON)
``<ns>/cds/events``            ``std_msgs/msg/String``          ``target``, ``grasp``, ``reset``, ``teleop``: as sent
=============================  ===============================  ==========================

``<ns>`` is ``/<robot_id>``. Given the ``[ros2]`` section (``cds record`` does so when
``[ros2] enabled = true``), the recorder also takes the targets and grasps that ROS 2
nodes publish on the service's ROS topics (``<ns>/cds/target``, ``<ns>/cds/grasp``,
``<ns>/cds/reset``): the PoseStamped or String as sent on its channel, and on
``<ns>/cds/events`` the native
message the service made of it (``"via"`` names the topic), so :func:`replay` sends a
ROS-driven session again as native messages. Messages are stamped with their arrival (log and
publish time, ns since the epoch); the joint streams' headers carry the robot's
clock (simulation time in lockstep). ``<ns>/cds/events`` holds each target, grasp
and reset exactly as it was sent, ``{"key": "target", "message": {...}}``: what
:func:`replay` sends again. A message the service would refuse is recorded all the
same (a recording shows what was on the wire); one that cannot be decoded at all
is counted in :attr:`Recorder.undecodable`.

Zenoh's callbacks only queue the raw samples; a writer thread converts and writes them.
"""

from __future__ import annotations

import json
import queue
import secrets
import threading
import time
from pathlib import Path

from ...config import Ros2Section
from ...errors import CDSError, ProtocolError
from ..protocol import Keys, decode_joint_command, decode_joint_state, decode_reply, encode_json
from ..session import wait_for_subscriber
from .ros2 import (
    INCOMING,
    JOINT_STATE,
    POSE_STAMPED,
    STRING,
    Ros2Codec,
    Ros2Topics,
    from_sample,
    topic_key,
)

__all__ = ["Recorder", "check_extras", "replay", "replayable", "read_events"]

_CHANNELS = {  # native key suffix -> (channel suffix under the namespace, ROS type)
    "joint_state": ("joint_states", JOINT_STATE),
    "joint_command": ("joint_commands", JOINT_STATE),
    "target": ("cds/target", POSE_STAMPED),
    "grasp": ("cds/grasp", STRING),
    "status": ("cds/status", STRING),
    "errors": ("cds/errors", STRING),
}
_EVENTS = ("target", "grasp", "reset", "teleop")
EVENTS_CHANNEL = "cds/events"
#: The MCAP chunk size: a recorder's memory grows by one chunk index per chunk written.
CHUNK_BYTES = 8 * 1024 * 1024


def _writer_cls():
    try:
        from mcap.writer import Writer
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise ImportError("recording needs mcap: pip install 'cds_service[ros2]'") from exc
    return Writer


def check_extras() -> None:
    """Raise ImportError (naming the package) unless the recorder's extras are installed."""
    _writer_cls()
    Ros2Codec()


class Recorder:
    """Write one robot's traffic to ``path`` (MCAP) until :meth:`close` (a context manager).

    Args:
        session: A zenoh session on the robot's network.
        robot_id: The robot whose keys are recorded.
        path: The MCAP file to write.
        joint_names: The joints' names in the streams' order (default: asked of the
            service's ``models`` query, else ``joint_0``, ``joint_1``, ...).
        ros2: The service's ``[ros2]`` section, to record what ROS 2 nodes send it too
            (None: the native keys only).
    """

    def __init__(self, session, robot_id: str, path: str | Path, joint_names=None, ros2: Ros2Section | None = None):
        self.keys = Keys(robot_id)
        self.topics = Ros2Topics(robot_id, ros2.namespace if ros2 is not None else "")
        self.path = Path(path)
        self.codec = Ros2Codec()  # both extras first: a missing one leaves no empty file behind
        writer_cls = _writer_cls()
        self.counts: dict[str, int] = {}
        self.undecodable = 0
        self._joint_names = list(joint_names) if joint_names is not None else self._ask_joint_names(session)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        # Chunks of 8 MiB: the writer keeps one index per chunk for the file's summary, so a
        # long recording grows by the chunks' count (1 MiB chunks: about 60 KB a minute here).
        self._writer = writer_cls(self._file, chunk_size=CHUNK_BYTES)
        self._writer.start(profile="ros2", library="cds_service")
        self._channels = self._register()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, daemon=True, name="cds-recorder")
        self._thread.start()
        self._subs = [
            session.declare_subscriber(
                getattr(self.keys, name),
                lambda s, name=name: self._queue.put((name, time.time_ns(), s.payload.to_bytes())),
            )
            for name in _CHANNELS
        ] + [
            session.declare_subscriber(
                getattr(self.keys, name),
                lambda s, name=name: self._queue.put((name, time.time_ns(), s.payload.to_bytes())),
            )
            for name in ("reset", "teleop")
        ]
        if ros2 is not None:
            self._subs += [self._ros_subscriber(session, ros2, kind) for kind in INCOMING]

    def _ros_subscriber(self, session, ros2: Ros2Section, kind: str):
        type_name = INCOMING[kind]
        key = topic_key(ros2.domain_id, getattr(self.topics, kind), type_name, self.codec.type_hash(type_name))

        def queue_it(sample):
            attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
            self._queue.put((f"ros2_{kind}", time.time_ns(), (sample.payload.to_bytes(), attachment)))

        return session.declare_subscriber(key, queue_it)

    def _ask_joint_names(self, session) -> list[str]:
        try:
            replies = list(session.get(self.keys.query("models"), timeout=2.0))
            for r in replies:
                if r.ok is not None:
                    return list(decode_reply(r.ok.payload.to_bytes())["joints"])
        except Exception:  # noqa: BLE001 - no service yet: the streams get numbered names
            pass
        return []

    def _register(self) -> dict[str, int]:
        schemas: dict[str, int] = {}
        channels = {}
        for name, (suffix, type_name) in [*_CHANNELS.items(), ("events", (EVENTS_CHANNEL, STRING))]:
            if type_name not in schemas:
                text = self.codec.store.generate_msgdef(type_name, ros_version=2)[0]
                schemas[type_name] = self._writer.register_schema(type_name, "ros2msg", text.encode())
            topic = f"{self.topics.ns}/{suffix}"
            channels[name] = self._writer.register_channel(topic, "cdr", schemas[type_name])
        return channels

    # -- the writer thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            name, t_ns, payload = item
            try:
                for channel, data in self._convert(name, payload):
                    self._writer.add_message(self._channels[channel], t_ns, data, t_ns)
                    self.counts[channel] = self.counts.get(channel, 0) + 1
            except (ProtocolError, ValueError, KeyError, TypeError, AttributeError):
                self.undecodable += 1

    def _names(self, n: int) -> list[str]:
        if len(self._joint_names) != n:
            self._joint_names = [f"joint_{i}" for i in range(n)]
        return self._joint_names

    def _convert(self, name: str, payload: bytes):
        """(channel, CDR) pairs for one native message."""
        c = self.codec
        if name in ("joint_state", "joint_command"):
            msg = decode_joint_state(payload) if name == "joint_state" else decode_joint_command(payload)
            names = self._names(msg.positions.size)
            return [(name, c.joint_state(msg.time, names, msg.positions, getattr(msg, "velocities", None)))]
        if name in ("status", "errors"):
            return [(name, c.string(payload.decode()))]
        if name.startswith("ros2_"):
            return self._convert_ros(name.removeprefix("ros2_"), *payload)
        out = []
        if name in _EVENTS:
            body = json.loads(payload)
            out.append(("events", c.string(json.dumps({"key": name, "message": body}))))
            if name == "target":
                pose = c.pose_stamped(
                    float(body.get("stamp") or 0.0), "world", body["position"], body.get("quat") or (0, 0, 0, 1)
                )
                out.append(("target", pose))
            elif name == "grasp":
                out.append(("grasp", c.string(str(body.get("grasp", "")))))
        return out

    def _convert_ros(self, kind: str, cdr: bytes, attachment: bytes | None):
        """A ROS target, grasp or reset: as sent on its channel, and as the service's message on the events one.

        One the service refuses before translation (no attachment, bad CDR) is not an event
        it applied: ProtocolError, counted as undecodable.
        """
        topic = getattr(self.topics, kind)
        body = json.loads(from_sample(self.codec, kind, cdr, attachment, topic))
        event = self.codec.string(json.dumps({"key": kind, "message": body, "via": topic}))
        return [("events", event)] + ([(kind, cdr)] if kind in self._channels else [])

    def close(self, grace_s: float = 0.1) -> dict[str, int]:
        """Stop subscribing (after ``grace_s`` for samples still in flight), finish the file; the counts."""
        time.sleep(grace_s)
        for s in self._subs:
            s.undeclare()
        self._queue.put(None)
        self._thread.join()
        self._writer.finish()
        self._file.close()
        return dict(self.counts)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_events(path: str | Path) -> list[tuple[int, str, dict]]:
    """The targets, grasps, resets and teleop messages of a recording, in order: (log time [ns], key, message)."""
    try:
        from mcap.reader import make_reader
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise ImportError("reading a recording needs mcap: pip install 'cds_service[ros2]'") from exc

    events = []
    with Path(path).open("rb") as f:
        reader = make_reader(f)
        codec = Ros2Codec()
        for _, channel, message in reader.iter_messages(log_time_order=True):
            if channel.topic.endswith("/" + EVENTS_CHANNEL):
                event = json.loads(codec.decode(message.data, STRING).data)
                events.append((message.log_time, event["key"], event["message"]))
    return events


def _topics(path: str | Path) -> list[str]:
    """The channels of a recording that carry at least one message, in order."""
    from mcap.reader import make_reader

    with Path(path).open("rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None:
        return []
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    return sorted(c.topic for i, c in summary.channels.items() if counts.get(i, 0))


def replayable(path: str | Path) -> list[tuple[int, str, dict]]:
    """A recording's events (:func:`read_events`), refused by name when there is none to send.

    Raises:
        CDSError: the file holds no target, grasp or reset.
    """
    events = read_events(path)
    if not events:
        raise CDSError(
            f"{path}: no target, grasp or reset recorded (the channels with messages:"
            f" {', '.join(_topics(path)) or 'none'}; none ends in /{EVENTS_CHANNEL}), so there is nothing to replay"
        )
    return events


def replay(session, robot_id: str, path: str | Path, speed: float = 1.0, out=print) -> int:
    """Send a recording's targets, grasps, resets and teleop messages to a service, spaced as recorded (÷ ``speed``).

    They go out as one new sender (``replay-<random>``) numbered from 1, so a service
    that saw the original sender orders them afresh. As with any sender, Zenoh keeps
    the order on one key, not across keys: events closer together than the network's
    jitter may arrive in another order (``speed`` shrinks the gaps). Returns how many
    were sent.

    Raises:
        CDSError: no event in the file, or no service subscribed to the robot's keys.
    """
    if not speed > 0:
        raise CDSError(f"speed must be > 0, got {speed}")
    events = replayable(path)
    keys = Keys(robot_id)
    pubs = {name: session.declare_publisher(getattr(keys, name)) for name in _EVENTS}
    for name, pub in pubs.items():
        if not wait_for_subscriber(pub, 5.0):
            raise CDSError(f"no service subscribed to {getattr(keys, name)} within 5 s")
    sender = f"replay-{secrets.token_hex(4)}"
    t0_rec, t0 = events[0][0], time.monotonic()
    for n, (t_ns, key, message) in enumerate(events, start=1):
        delay = t0 + (t_ns - t0_rec) * 1e-9 / speed - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        body = {k: v for k, v in message.items() if k not in ("v", "seq", "sender")} | {"seq": n, "sender": sender}
        pubs[key].put(encode_json(body))
        out(f"  {key}: {json.dumps(body)}")
    for p in pubs.values():
        p.undeclare()
    return len(events)
