"""The wire protocol of the CDS service (pure: no zenoh here). Documented in ``docs/protocol.md``.

Keys live under ``cds/<robot_id>/``. Encodings are chosen per stream:

- joint state (in) and joint commands (out) are the high-rate streams (one per
  tick, up to 1 kHz, 60 joints): a fixed little-endian binary layout, a 24-byte
  header then float64 arrays; no parsing cost, exact round trip, size known from
  the header, so a truncated or padded payload is detected at once.
- target, grasp, status, errors and the query replies are low-rate and read by
  people and scripts: JSON objects with a ``"v"`` version field.

Every decoder raises :class:`~cds_service.errors.ProtocolError` with the reason and
the key; it never returns NaN or inf.
"""

from __future__ import annotations

import json
import math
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
    "encode_json",
    "decode_json",
    "plain",
]

PROTOCOL_VERSION = 1

_STATE_MAGIC = b"CJST"
_COMMAND_MAGIC = b"CJCM"
# magic, version, n joints, seq, (pad), time [s]
_STATE_HEADER = struct.Struct("<4sHHI4xd")
# magic, version, n joints, seq, seq of the joint state it answers, time [s]
_COMMAND_HEADER = struct.Struct("<4sHHIId")
_MAX_JOINTS = 1024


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
    def accepted(self) -> str:
        """Out, JSON: one acknowledgement per accepted target or grasp message (with its seq)."""
        return self._k("accepted")

    @property
    def sim_errors(self) -> str:
        """Out (simulation client), JSON: commands the simulator rejected."""
        return self._k("sim/errors")

    @property
    def objects(self) -> str:
        """Out (simulation client), JSON: object poses."""
        return self._k("sim/objects")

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
    """Measured joints: ``seq`` increases by message, ``time`` [s] (simulation time in lockstep)."""

    seq: int
    time: float
    positions: np.ndarray
    velocities: np.ndarray


@dataclass(frozen=True)
class JointCommand:
    """Joint position command [rad] answering joint state ``state_seq``."""

    seq: int
    state_seq: int
    time: float
    positions: np.ndarray


def _finite_array(buf: memoryview | bytes, offset: int, n: int, what: str, key: str) -> np.ndarray:
    arr = np.frombuffer(buf, dtype="<f8", count=n, offset=offset).astype(float)
    if not all_finite(arr):
        bad = np.flatnonzero(~np.isfinite(arr))[:5].tolist()
        raise ProtocolError(f"{what} hold NaN or inf (indices {bad})", key)
    return arr


def _header(payload, header: struct.Struct, magic: bytes, n_expected: int | None, arrays: int, key: str):
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload must be bytes, got {type(payload).__name__}", key)
    buf = bytes(payload)
    if len(buf) < header.size:
        raise ProtocolError(f"payload of {len(buf)} bytes is shorter than the {header.size}-byte header", key)
    fields = header.unpack_from(buf)
    if fields[0] != magic:
        raise ProtocolError(f"bad magic {fields[0]!r}, expected {magic!r}", key)
    if fields[1] != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {fields[1]} is not supported (this is version {PROTOCOL_VERSION})", key)
    n = fields[2]
    if n_expected is not None and n != n_expected:
        raise ProtocolError(f"message has {n} joints, the robot has {n_expected}", key)
    size = header.size + 8 * n * arrays
    if len(buf) != size:
        raise ProtocolError(f"payload is {len(buf)} bytes, {n} joints need exactly {size}", key)
    if not math.isfinite(fields[-1]):
        raise ProtocolError("time is NaN or inf", key)
    return buf, fields


def encode_joint_state(seq: int, time: float, positions, velocities=None) -> bytes:
    """Binary joint state: header then positions and velocities (float64, little-endian)."""
    q = np.ascontiguousarray(positions, dtype="<f8").reshape(-1)
    v = np.zeros_like(q) if velocities is None else np.ascontiguousarray(velocities, dtype="<f8").reshape(-1)
    if v.shape != q.shape or q.size > _MAX_JOINTS:
        raise ProtocolError(f"positions and velocities must have one equal length <= {_MAX_JOINTS}")
    return _STATE_HEADER.pack(_STATE_MAGIC, PROTOCOL_VERSION, q.size, seq, float(time)) + q.tobytes() + v.tobytes()


def decode_joint_state(payload, n_joints: int | None = None, key: str = "") -> JointState:
    """Parse and validate a joint state (length, magic, version, joint count, finite values)."""
    buf, (_, _, n, seq, t) = _header(payload, _STATE_HEADER, _STATE_MAGIC, n_joints, 2, key)
    off = _STATE_HEADER.size
    q = _finite_array(buf, off, n, "positions", key)
    v = _finite_array(buf, off + 8 * n, n, "velocities", key)
    return JointState(seq, t, q, v)


def encode_joint_command(seq: int, state_seq: int, time: float, positions) -> bytes:
    """Binary joint command: header then positions (float64, little-endian)."""
    q = np.ascontiguousarray(positions, dtype="<f8").reshape(-1)
    return _COMMAND_HEADER.pack(_COMMAND_MAGIC, PROTOCOL_VERSION, q.size, seq, state_seq, float(time)) + q.tobytes()


def decode_joint_command(payload, n_joints: int | None = None, key: str = "") -> JointCommand:
    """Parse and validate a joint command."""
    buf, (_, _, n, seq, state_seq, t) = _header(payload, _COMMAND_HEADER, _COMMAND_MAGIC, n_joints, 1, key)
    q = _finite_array(buf, _COMMAND_HEADER.size, n, "positions", key)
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


# One decoder for every message (json.loads with a hook builds a new one per call): NaN and
# Infinity literals, which Python's json accepts, are refused.
_DECODER = json.JSONDecoder(parse_constant=_no_constant)


def decode_json(payload, key: str = "") -> dict:
    """Parse a JSON object message and check its version."""
    try:
        text = bytes(payload).decode("utf-8")
        data = _DECODER.decode(text)
    except (UnicodeDecodeError, ValueError, TypeError) as exc:
        raise ProtocolError(f"payload is not valid JSON: {exc}", key) from None
    if not isinstance(data, dict):
        raise ProtocolError(f"payload must be a JSON object, got {type(data).__name__}", key)
    if data.get("v") != PROTOCOL_VERSION:
        raise ProtocolError(f"field 'v' must be {PROTOCOL_VERSION}, got {data.get('v')!r}", key)
    return data


def _number_list(data: dict, field: str, n: int, key: str) -> np.ndarray:
    value = data.get(field)
    if not isinstance(value, list) or len(value) != n:
        raise ProtocolError(f"field {field!r} must be a list of {n} numbers, got {value!r}"[:200], key)
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
        raise ProtocolError(f"field {field!r} must hold numbers only, got {value!r}"[:200], key)
    arr = np.array(value, dtype=float)
    if not all_finite(arr):
        raise ProtocolError(f"field {field!r} holds NaN or inf", key)
    return arr


def _optional_int(data: dict, field: str, key: str) -> int | None:
    value = data.get(field)
    if value is None:
        return None
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ProtocolError(f"field {field!r} must be an integer >= 0, got {value!r}"[:200], key)
    return value


def _optional_float(data: dict, field: str, key: str) -> float | None:
    value = data.get(field)
    if value is None:
        return None
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ProtocolError(f"field {field!r} must be a finite number, got {value!r}"[:200], key)
    return float(value)


def _unknown_fields(data: dict, allowed: set[str], key: str) -> None:
    extra = sorted(set(data) - allowed - {"v"})
    if extra:
        raise ProtocolError(f"unknown field(s) {extra}; allowed: {sorted(allowed)}", key)


@dataclass(frozen=True)
class TargetMsg:
    """A target (object) pose in the world frame.

    Attributes:
        position: [m], shape (3,).
        quat: Orientation (x, y, z, w), unit norm, or None for the identity.
        hold: True moves the hand with the grasp held (for example to lift), False starts or perturbs a reach.
        seq: Optional sender sequence number (must increase).
        stamp: Optional send time [s] (simulation time in lockstep, else Unix time).
        object: Optional position [m] of the object when it is not at the target yet
            (a falling object the hand intercepts at ``position``): the fingers then
            follow the hand's distance from the object. None: the object is at the target.
    """

    position: np.ndarray
    quat: np.ndarray | None
    hold: bool
    seq: int | None
    stamp: float | None
    object: np.ndarray | None = None


def decode_target(payload, key: str = "") -> TargetMsg:
    """Parse ``{"v": 1, "position": [x, y, z], "quat": [x, y, z, w]?, "hold": false?, "object": [x, y, z]?, "seq": n?, "stamp": t?}``."""
    data = decode_json(payload, key)
    _unknown_fields(data, {"position", "quat", "hold", "object", "seq", "stamp"}, key)
    position = _number_list(data, "position", 3, key)
    obj = _number_list(data, "object", 3, key) if data.get("object") is not None else None
    quat = None
    if data.get("quat") is not None:
        quat = _number_list(data, "quat", 4, key)
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1.0) > 1e-3:
            raise ProtocolError(f"field 'quat' must be a unit quaternion (x, y, z, w), its norm is {norm:.6g}", key)
        quat = quat / norm
    hold = data.get("hold", False)
    if not isinstance(hold, bool):
        raise ProtocolError(f"field 'hold' must be true or false, got {hold!r}"[:200], key)
    return TargetMsg(position, quat, hold, _optional_int(data, "seq", key), _optional_float(data, "stamp", key), obj)


@dataclass(frozen=True)
class GraspMsg:
    """A grasp selection (the name is checked against the loaded grasp set by the service)."""

    grasp: str
    seq: int | None
    stamp: float | None


def decode_grasp(payload, key: str = "") -> GraspMsg:
    """Parse ``{"v": 1, "grasp": "pinch", "seq": n?, "stamp": t?}``."""
    data = decode_json(payload, key)
    _unknown_fields(data, {"grasp", "seq", "stamp"}, key)
    grasp = data.get("grasp")
    if not isinstance(grasp, str) or not grasp:
        raise ProtocolError(f"field 'grasp' must be a non-empty string, got {grasp!r}"[:200], key)
    return GraspMsg(grasp, _optional_int(data, "seq", key), _optional_float(data, "stamp", key))
