"""The wire protocol of the CDS service (pure: no zenoh here). Documented in ``docs/protocol.md``.

Keys live under ``cds/<robot_id>/``. Encodings are chosen per stream:

- joint state (in) and joint commands (out) are the high-rate streams (one per
  tick, up to 1 kHz, 60 joints): a fixed little-endian binary layout, a 24-byte
  header then float64 arrays; no parsing cost, exact round trip, size known from
  the header, so a truncated or padded payload is detected at once.
- target, grasp, status, errors and the query replies are low-rate and read by
  people and scripts: JSON objects with a ``"v"`` version field.

Every decoder raises :class:`~cds_service.errors.ProtocolError` with the reason and
the key, and nothing else, whatever the bytes: JSON messages are capped in size
(:data:`MAX_JSON_BYTES`) and nesting (:data:`MAX_JSON_DEPTH`) before they are
parsed, integers and floats are bounded as they are parsed, and anything else a
decoder meets becomes a rejection too. A decoder never returns NaN or inf.
"""

from __future__ import annotations

import json
import math
import re
import struct
from dataclasses import dataclass

import numpy as np

from .._numeric import all_finite
from ..errors import ProtocolError

__all__ = [
    "PROTOCOL_VERSION",
    "Keys",
    "JointState",
    "JointCommand",
    "TargetMsg",
    "GraspMsg",
    "encode_joint_state",
    "decode_joint_state",
    "encode_joint_command",
    "decode_joint_command",
    "decode_target",
    "decode_grasp",
    "ResetMsg",
    "decode_reset",
    "TeleopMsg",
    "decode_teleop",
    "encode_json",
    "decode_json",
    "decode_reply",
    "plain",
    "excerpt",
    "seq_after",
    "MAX_JSON_BYTES",
    "MAX_JSON_DEPTH",
    "MAX_JSON_INT",
    "MAX_REPLY_BYTES",
    "MAX_POSITION_M",
    "MAX_REASON_CHARS",
    "SEQ_MODULUS",
]

PROTOCOL_VERSION = 1

_STATE_MAGIC = b"CJST"
_COMMAND_MAGIC = b"CJCM"
# magic, version, n joints, seq, epoch (the sender's session; 0: none), time [s]
_STATE_HEADER = struct.Struct("<4sHHIId")
# magic, version, n joints, seq, seq of the joint state it answers, time [s]
_COMMAND_HEADER = struct.Struct("<4sHHIId")
_MAX_JOINTS = 1024

#: JSON messages larger than this [bytes] are refused before they are parsed (a target is about 150).
MAX_JSON_BYTES = 4096
#: JSON nesting deeper than this is refused before it is parsed (the messages need 2 levels).
MAX_JSON_DEPTH = 8
#: Integers in JSON messages must lie within +-(2**53 - 1): the integers every JSON reader holds exactly.
MAX_JSON_INT = 2**53 - 1
#: Positions [m] (target, object) with a coordinate beyond this are refused: no place in a robot's reach.
MAX_POSITION_M = 100.0
#: Error reasons longer than this are cut (with the count of what was left off): a sender cannot make
#: the service echo large payloads.
MAX_REASON_CHARS = 300
#: Joint-state and joint-command ``seq`` are u32 counters that wrap: compared by serial-number
#: arithmetic (RFC 1982), ``a`` follows ``b`` when ``0 < (a - b) mod 2**32 < 2**31``.
SEQ_MODULUS = 2**32


def seq_after(a: int, b: int) -> bool:
    """True when u32 counter ``a`` follows ``b`` (serial-number arithmetic: the wrap at 2**32 is a step)."""
    return 0 < (a - b) % SEQ_MODULUS < SEQ_MODULUS // 2


def excerpt(text: str, limit: int = MAX_REASON_CHARS) -> str:
    """``text`` cut to ``limit`` characters, saying how many were left off."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text) - limit} more characters)"


@dataclass(frozen=True)
class Keys:
    """Key expressions of one robot (``robot_id`` is one key chunk: no ``/``, ``*``, ``$``, ``#``, ``?``)."""

    robot_id: str

    def __post_init__(self):
        bad = set("/*$#?@ ") & set(self.robot_id)
        if not self.robot_id or bad:
            raise ProtocolError(
                f"robot_id must be one non-empty key chunk without {sorted(bad) or '/*$#?@'}: {self.robot_id!r}"
            )

    def _k(self, suffix: str) -> str:
        return f"cds/{self.robot_id}/{suffix}"

    @property
    def target(self) -> str:
        """In, JSON: the object (target) pose in the world frame."""
        return self._k("target")

    @property
    def grasp(self) -> str:
        """In, JSON: grasp selection."""
        return self._k("grasp")

    @property
    def joint_state(self) -> str:
        """In, binary: measured joint positions and velocities."""
        return self._k("joint_state")

    @property
    def joint_command(self) -> str:
        """Out, binary: joint position commands."""
        return self._k("joint_command")

    @property
    def status(self) -> str:
        """Out, JSON: telemetry, one per tick (or per watchdog period while waiting)."""
        return self._k("status")

    @property
    def errors(self) -> str:
        """Out, JSON: one message per rejected input."""
        return self._k("errors")

    @property
    def reset(self) -> str:
        """In, JSON: start a new episode (``{"v": 1, "seq": n}``)."""
        return self._k("reset")

    @property
    def teleop(self) -> str:
        """In, JSON: teleoperation (the hand's pose and the fingers' closure, straight through the IK)."""
        return self._k("teleop")

    @property
    def accepted(self) -> str:
        """Out, JSON: one acknowledgement per accepted target or grasp message (with its seq)."""
        return self._k("accepted")

    @property
    def sim_errors(self) -> str:
        """Out (simulation client), JSON: commands the simulator rejected."""
        return self._k("sim/errors")

    @property
    def objects(self) -> str:
        """Out (simulation client), JSON: the placed objects' positions, 10 times a second in real time."""
        return self._k("sim/objects")

    @property
    def sim_events(self) -> str:
        """Out (simulation client), JSON: what happened to an object (placed, contact, lifted, dropped, fell)."""
        return self._k("sim/events")

    def query(self, name: str) -> str:
        """Queryable keys: ``health``, ``config``, ``models``."""
        return self._k(f"query/{name}")

    @property
    def alive(self) -> str:
        """Liveliness token of the service."""
        return self._k("alive/service")

    @property
    def sim_alive(self) -> str:
        """Liveliness token of the simulation client."""
        return self._k("alive/sim")


@dataclass(frozen=True)
class JointState:
    """Measured joints.

    Attributes:
        seq: u32 message counter, one step per message (wraps; see :func:`seq_after`).
        time: [s] the sender's clock (simulation time in lockstep), non-decreasing within a session.
        positions: [rad], shape (n,).
        velocities: [rad/s], shape (n,).
        epoch: The sender's session, a number it picks at start (0: it names none). A new
            epoch is a restarted sender: its sequence starts over.
    """

    seq: int
    time: float
    positions: np.ndarray
    velocities: np.ndarray
    epoch: int = 0


@dataclass(frozen=True)
class JointCommand:
    """Joint position command [rad] answering joint state ``state_seq``."""

    seq: int
    state_seq: int
    time: float
    positions: np.ndarray


def _finite_array(buf: memoryview | bytes, offset: int, n: int, what: str, key: str, seq: int) -> np.ndarray:
    arr = np.frombuffer(buf, dtype="<f8", count=n, offset=offset).astype(float)
    if not all_finite(arr):
        bad = np.flatnonzero(~np.isfinite(arr))[:5].tolist()
        raise ProtocolError(f"{what} hold NaN or inf (indices {bad})", key, seq)
    return arr


def _header(payload, header: struct.Struct, magic: bytes, n_expected: int | None, arrays: int, key: str):
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload must be bytes, got {type(payload).__name__}", key)
    if len(payload) > header.size + 8 * _MAX_JOINTS * arrays:
        raise ProtocolError(f"payload of {len(payload)} bytes is larger than any joint message", key)
    buf = bytes(payload)
    if len(buf) < header.size:
        raise ProtocolError(f"payload of {len(buf)} bytes is shorter than the {header.size}-byte header", key)
    fields = header.unpack_from(buf)
    if fields[0] != magic:
        raise ProtocolError(f"bad magic {fields[0]!r}, expected {magic!r}", key)
    if fields[1] != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {fields[1]} is not supported (this is version {PROTOCOL_VERSION})", key)
    n = fields[2]
    seq = fields[3]
    if n_expected is not None and n != n_expected:
        raise ProtocolError(f"message has {n} joints, the robot has {n_expected}", key, seq)
    size = header.size + 8 * n * arrays
    if len(buf) != size:
        raise ProtocolError(f"payload is {len(buf)} bytes, {n} joints need exactly {size}", key, seq)
    if not math.isfinite(fields[-1]):
        raise ProtocolError("time is NaN or inf", key, seq)
    return buf, fields


def encode_joint_state(seq: int, time: float, positions, velocities=None, epoch: int = 0) -> bytes:
    """Binary joint state: header then positions and velocities (float64, little-endian).

    ``seq`` is taken modulo 2**32 (it wraps); ``epoch`` names the sender's session (see :class:`JointState`).
    """
    q = np.ascontiguousarray(positions, dtype="<f8").reshape(-1)
    v = np.zeros_like(q) if velocities is None else np.ascontiguousarray(velocities, dtype="<f8").reshape(-1)
    if v.shape != q.shape or q.size > _MAX_JOINTS:
        raise ProtocolError(f"positions and velocities must have one equal length <= {_MAX_JOINTS}")
    if not 0 <= epoch < SEQ_MODULUS:
        raise ProtocolError(f"epoch must be a u32, got {epoch}")
    header = _STATE_HEADER.pack(_STATE_MAGIC, PROTOCOL_VERSION, q.size, seq % SEQ_MODULUS, epoch, float(time))
    return header + q.tobytes() + v.tobytes()


def decode_joint_state(payload, n_joints: int | None = None, key: str = "") -> JointState:
    """Parse and validate a joint state (length, magic, version, joint count, finite values)."""
    buf, (_, _, n, seq, epoch, t) = _header(payload, _STATE_HEADER, _STATE_MAGIC, n_joints, 2, key)
    off = _STATE_HEADER.size
    q = _finite_array(buf, off, n, "positions", key, seq)
    v = _finite_array(buf, off + 8 * n, n, "velocities", key, seq)
    return JointState(seq, t, q, v, epoch)


def encode_joint_command(seq: int, state_seq: int, time: float, positions) -> bytes:
    """Binary joint command: header then positions (float64, little-endian)."""
    q = np.ascontiguousarray(positions, dtype="<f8").reshape(-1)
    header = _COMMAND_HEADER.pack(
        _COMMAND_MAGIC, PROTOCOL_VERSION, q.size, seq % SEQ_MODULUS, state_seq % SEQ_MODULUS, float(time)
    )
    return header + q.tobytes()


def decode_joint_command(payload, n_joints: int | None = None, key: str = "") -> JointCommand:
    """Parse and validate a joint command."""
    buf, (_, _, n, seq, state_seq, t) = _header(payload, _COMMAND_HEADER, _COMMAND_MAGIC, n_joints, 1, key)
    q = _finite_array(buf, _COMMAND_HEADER.size, n, "positions", key, seq)
    return JointCommand(seq, state_seq, t, q)


def _clean(value):
    """JSON-safe copy: numpy to lists, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def plain(value):
    """Arrays to lists, through nested dicts: a copy that shares no array with ``value``."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    return value


def encode_json(message: dict) -> bytes:
    """A JSON message with the protocol version (``"v"``) first; NaN/inf become null."""
    body = {"v": PROTOCOL_VERSION, **message}
    try:  # fast path: arrays to lists, the encoder refuses anything non-finite
        return json.dumps(plain(body), allow_nan=False, separators=(",", ":")).encode()
    except (ValueError, TypeError):
        return json.dumps(_clean(body), allow_nan=False, separators=(",", ":")).encode()


def _no_constant(name: str):
    raise ValueError(f"{name} is not allowed")


def _bounded_int(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > 16 or abs(value := int(text)) > MAX_JSON_INT:
        raise ValueError(f"integer {excerpt(text, 24)} ({digits} digits) is beyond +-(2**53 - 1)")
    return value


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"number {excerpt(text, 24)} is beyond the range of a float")
    return value


# One decoder for every message (json.loads with hooks builds a new one per call): NaN and Infinity
# literals (which Python's json accepts), integers beyond 2**53 and floats that overflow are refused.
_DECODER = json.JSONDecoder(parse_constant=_no_constant, parse_int=_bounded_int, parse_float=_finite_float)
_STRINGS = re.compile(rb'"(?:[^"\\]|\\.)*"')
_BRACKETS = re.compile(rb"[\[\]{}]")


def _nesting_depth(buf: bytes) -> int:
    """The deepest nesting of arrays and objects in JSON text (strings skipped), without parsing it."""
    depth = deepest = 0
    for bracket in _BRACKETS.findall(_STRINGS.sub(b"", buf)):
        if bracket in b"[{":
            depth += 1
            deepest = max(deepest, depth)
        else:
            depth -= 1
    return deepest


def decode_json(payload, key: str = "", max_bytes: int = MAX_JSON_BYTES) -> dict:
    """Parse a JSON object message and check its version (size and nesting are capped first).

    ``max_bytes`` is the input messages' cap; :func:`decode_reply` reads what the service
    publishes (status, errors, acknowledgements, query replies), which may be larger.
    """
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload must be bytes, got {type(payload).__name__}", key)
    if len(payload) > max_bytes:
        raise ProtocolError(f"payload of {len(payload)} bytes is over the {max_bytes}-byte limit", key)
    buf = bytes(payload)
    depth = _nesting_depth(buf)
    if depth > MAX_JSON_DEPTH:
        raise ProtocolError(f"JSON nested {depth} levels deep is over the limit of {MAX_JSON_DEPTH}", key)
    try:
        data = _DECODER.decode(buf.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, TypeError, RecursionError, OverflowError) as exc:
        raise ProtocolError(f"payload is not valid JSON: {excerpt(str(exc), 120)}", key) from None
    if not isinstance(data, dict):
        raise ProtocolError(f"payload must be a JSON object, got {type(data).__name__}", key)
    version = data.get("v")
    if type(version) is not int or version != PROTOCOL_VERSION:  # a bool is no version (True == 1 in Python)
        raise ProtocolError(
            f"field 'v' must be {PROTOCOL_VERSION}, got {excerpt(repr(version), 40)}", key, _optional_seq_of(data)
        )
    return data


#: What a reader of the service's own messages accepts (a query reply grows with the robot's joints).
MAX_REPLY_BYTES = 1 << 20


def decode_reply(payload, key: str = "") -> dict:
    """Parse a JSON message the service published (the caps of :func:`decode_json`, at :data:`MAX_REPLY_BYTES`)."""
    return decode_json(payload, key, MAX_REPLY_BYTES)


def _optional_seq_of(data: dict) -> int | None:
    """The message's ``seq`` when it is a valid one (to name the message in an error), else None."""
    seq = data.get("seq")
    return seq if type(seq) is int and 0 <= seq <= MAX_JSON_INT else None


def _shown(value) -> str:
    return excerpt(repr(value), 80)


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _number_list(data: dict, field: str, n: int, key: str, bound: float | None = None) -> np.ndarray:
    value = data.get(field)
    if not isinstance(value, list) or len(value) != n:
        raise ProtocolError(f"field {field!r} must be a list of {n} numbers, got {_shown(value)}", key)
    if not all(_is_number(x) for x in value):
        raise ProtocolError(f"field {field!r} must hold numbers only, got {_shown(value)}", key)
    arr = np.array(value, dtype=float)
    if not all_finite(arr):
        raise ProtocolError(f"field {field!r} holds NaN or inf", key)
    if bound is not None and not all(-bound <= x <= bound for x in arr.tolist()):
        raise ProtocolError(
            f"field {field!r} must lie within +-{bound:g} in every coordinate, got {_shown(value)}", key
        )
    return arr


def _optional_int(data: dict, field: str, key: str) -> int | None:
    value = data.get(field)
    if value is None:
        return None
    if type(value) is not int or not 0 <= value <= MAX_JSON_INT:
        raise ProtocolError(f"field {field!r} must be an integer in [0, 2**53 - 1], got {_shown(value)}", key)
    return value


def _optional_float(data: dict, field: str, key: str) -> float | None:
    value = data.get(field)
    if value is None:
        return None
    if not _is_number(value) or not math.isfinite(value):
        raise ProtocolError(f"field {field!r} must be a finite number, got {_shown(value)}", key)
    return float(value)


#: A ``sender`` names the process that sends (1-64 printable ASCII characters).
_SENDER = re.compile(r"[!-~]{1,64}")


def _optional_sender(data: dict, key: str) -> str | None:
    value = data.get("sender")
    if value is None:
        return None
    if not isinstance(value, str) or not _SENDER.fullmatch(value):
        raise ProtocolError(f"field 'sender' must be 1-64 printable ASCII characters, got {_shown(value)}", key)
    return value


def _unknown_fields(data: dict, allowed: set[str], key: str) -> None:
    extra = sorted(set(data) - allowed - {"v"})
    if extra:
        raise ProtocolError(f"unknown field(s) {_shown(extra)}; allowed: {sorted(allowed)}", key)


def _message(payload, key: str, fields: set[str], parse):
    """Decode a JSON message and ``parse(data)`` it; any error names the message's seq (when it has one)."""
    data = decode_json(payload, key)
    try:
        _unknown_fields(data, fields, key)
        return parse(data)
    except ProtocolError as exc:
        raise ProtocolError(str(exc), key, _optional_seq_of(data)) from None
    except Exception as exc:  # noqa: BLE001 - a decoder may only reject: whatever else goes wrong is a rejection too
        raise ProtocolError(f"malformed message ({type(exc).__name__}: {excerpt(str(exc), 80)})", key) from None


@dataclass(frozen=True)
class TargetMsg:
    """A target (object) pose in the world frame.

    Attributes:
        position: [m], shape (3,).
        quat: Orientation (x, y, z, w), unit norm, or None for the identity.
        hold: True moves the hand with the grasp held (for example to lift), False starts or perturbs a reach.
        seq: Optional sender sequence number (must increase per ``sender``).
        stamp: Optional send time [s] (simulation time in lockstep, else Unix time).
        object: Optional position [m] of the object when it is not at the target yet
            (a falling object the hand intercepts at ``position``): the fingers then
            follow the hand's distance from the object. None: the object is at the target.
        sender: Optional name of the sending process: ``seq`` is ordered per sender.
    """

    position: np.ndarray
    quat: np.ndarray | None = None
    hold: bool = False
    seq: int | None = None
    stamp: float | None = None
    object: np.ndarray | None = None
    sender: str | None = None

    def __post_init__(self):
        """Arrays of the right shapes from whatever sequences were given; the quaternion normalised.

        Raises:
            ProtocolError: a wrong length, NaN or inf, a coordinate beyond +-MAX_POSITION_M,
                a quaternion that is not of unit norm (within 1e-3), a ``hold`` that is not a bool.
        """
        set_ = object.__setattr__  # a frozen dataclass
        set_(self, "position", _vector(self.position, "position", 3, MAX_POSITION_M))
        if self.object is not None:
            set_(self, "object", _vector(self.object, "object", 3, MAX_POSITION_M))
        if self.quat is not None:
            quat = _vector(self.quat, "quat", 4, 1.0 + 1e-3)
            norm = float(np.linalg.norm(quat))
            if not abs(norm - 1.0) <= 1e-3:
                raise ProtocolError(f"field 'quat' must be a unit quaternion (x, y, z, w), its norm is {norm:.6g}")
            set_(self, "quat", quat / norm)
        if not isinstance(self.hold, bool):
            raise ProtocolError(f"field 'hold' must be true or false, got {_shown(self.hold)}")


def _vector(value, field: str, n: int, bound: float) -> np.ndarray:
    """``value`` as a float array of shape (n,), finite and within +-``bound``; ProtocolError naming ``field`` if not."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (n,):
        raise ProtocolError(f"field {field!r} must be a list of {n} numbers, got {_shown(value)}")
    if not all_finite(arr):
        raise ProtocolError(f"field {field!r} holds NaN or inf")
    if not all(-bound <= x <= bound for x in arr.tolist()):
        raise ProtocolError(f"field {field!r} must lie within +-{bound:g} in every coordinate, got {_shown(value)}")
    return arr


def _target(data: dict, key: str) -> TargetMsg:
    position = _number_list(data, "position", 3, key, MAX_POSITION_M)
    obj = _number_list(data, "object", 3, key, MAX_POSITION_M) if data.get("object") is not None else None
    quat = _number_list(data, "quat", 4, key, 1.0 + 1e-3) if data.get("quat") is not None else None  # unit: TargetMsg
    hold = data.get("hold", False)
    if not isinstance(hold, bool):
        raise ProtocolError(f"field 'hold' must be true or false, got {_shown(hold)}", key)
    return TargetMsg(
        position,
        quat,
        hold,
        _optional_int(data, "seq", key),
        _optional_float(data, "stamp", key),
        obj,
        _optional_sender(data, key),
    )


def decode_target(payload, key: str = "") -> TargetMsg:
    """Parse ``{"v": 1, "position": [x, y, z], "quat": [x, y, z, w]?, "hold": false?, "object": [x, y, z]?, "seq": n?, "stamp": t?, "sender": s?}``."""
    fields = {"position", "quat", "hold", "object", "seq", "stamp", "sender"}
    return _message(payload, key, fields, lambda data: _target(data, key))


@dataclass(frozen=True)
class GraspMsg:
    """A grasp selection (the name is checked against the loaded grasp set by the service)."""

    grasp: str
    seq: int | None = None
    stamp: float | None = None
    sender: str | None = None

    def __post_init__(self):
        """Raises ProtocolError: ``grasp`` is not a non-empty string of at most 64 characters."""
        if not isinstance(self.grasp, str) or not 0 < len(self.grasp) <= 64:
            raise ProtocolError(
                f"field 'grasp' must be a non-empty string of at most 64 characters, got {_shown(self.grasp)}"
            )


def _grasp(data: dict, key: str) -> GraspMsg:
    seq, stamp, sender = (
        _optional_int(data, "seq", key),
        _optional_float(data, "stamp", key),
        _optional_sender(data, key),
    )
    return GraspMsg(data.get("grasp"), seq, stamp, sender)  # type: ignore[arg-type]  # GraspMsg checks it


def decode_grasp(payload, key: str = "") -> GraspMsg:
    """Parse ``{"v": 1, "grasp": "pinch", "seq": n?, "stamp": t?, "sender": s?}``."""
    return _message(payload, key, {"grasp", "seq", "stamp", "sender"}, lambda data: _grasp(data, key))


@dataclass(frozen=True)
class ResetMsg:
    """Start a new episode."""

    seq: int | None = None
    sender: str | None = None


def decode_reset(payload, key: str = "") -> ResetMsg:
    """Parse ``{"v": 1, "seq": n?, "sender": s?}``."""
    return _message(
        payload,
        key,
        {"seq", "sender"},
        lambda data: ResetMsg(_optional_int(data, "seq", key), _optional_sender(data, key)),
    )


@dataclass(frozen=True)
class TeleopMsg:
    """Teleoperation: the hand's pose and the fingers' closure, followed straight through the IK (no CDS).

    Attributes:
        position: The grasp frame's position [m] in the world, shape (3,) (needed while ``active``).
        quat: Its orientation (x, y, z, w), unit norm; None keeps the orientation the hand has.
        closure: 0 (the grasp's open posture) to 1 (its closed posture, the robot profile's).
        grasp: The grasp whose postures and frame are used (None: the service's active grasp).
        active: False leaves teleoperation: the hand holds where it is (phase ``idle``).
        seq, stamp, sender: As a target's.
    """

    position: np.ndarray | None = None
    quat: np.ndarray | None = None
    closure: float = 0.0
    grasp: str | None = None
    active: bool = True
    seq: int | None = None
    stamp: float | None = None
    sender: str | None = None

    def __post_init__(self):
        """Raises ProtocolError: a bad position or quaternion (as a target's), a closure outside [0, 1], no position."""
        if not isinstance(self.active, bool):
            raise ProtocolError(f"field 'active' must be true or false, got {_shown(self.active)}")
        if self.position is None:
            if self.active:
                raise ProtocolError("field 'position' is needed while active (send active: false to stop)")
        else:
            pose = TargetMsg(self.position, self.quat)  # the same checks as a target's
            object.__setattr__(self, "position", pose.position)
            object.__setattr__(self, "quat", pose.quat)
        if not _is_number(self.closure) or not 0.0 <= float(self.closure) <= 1.0:
            raise ProtocolError(f"field 'closure' must be a number in [0, 1], got {_shown(self.closure)}")
        object.__setattr__(self, "closure", float(self.closure))
        if self.grasp is not None and (not isinstance(self.grasp, str) or not 0 < len(self.grasp) <= 64):
            raise ProtocolError(f"field 'grasp' must be a grasp's name, got {_shown(self.grasp)}")


def _teleop(data: dict, key: str) -> TeleopMsg:
    position = _number_list(data, "position", 3, key, MAX_POSITION_M) if data.get("position") is not None else None
    quat = _number_list(data, "quat", 4, key, 1.0 + 1e-3) if data.get("quat") is not None else None
    return TeleopMsg(
        position,
        quat,
        data.get("closure", 0.0),
        data.get("grasp"),
        data.get("active", True),
        _optional_int(data, "seq", key),
        _optional_float(data, "stamp", key),
        _optional_sender(data, key),
    )


def decode_teleop(payload, key: str = "") -> TeleopMsg:
    """Parse ``{"v": 1, "position": [x, y, z]?, "quat": [x, y, z, w]?, "closure": c?, "grasp": g?, "active": b?, "seq": n?, "stamp": t?, "sender": s?}``."""
    fields = {"position", "quat", "closure", "grasp", "active", "seq", "stamp", "sender"}
    return _message(payload, key, fields, lambda data: _teleop(data, key))
