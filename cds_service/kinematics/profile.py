"""Robot profiles: everything robot-specific, as data, in one TOML file per robot.

A profile names the robot's URDF and says what the rest of the package needs to know
about it and cannot read from the URDF: which joints the IK drives for each arm, the
hand's frames per grasp kind, the finger motors and how they drive the URDF's finger
joints, how the hand's opening (the aperture) is measured, the grasp postures per
grasp label, extra IK constraints, the home posture, the body's shapes (capsules
along its links, which targets must keep out of), and where the scene (table,
stand, objects, the hand's start) sits in the robot's frame. Nothing else in the
package holds a joint name, a link name or a motor count. ``docs/robots.md`` describes
every key; the shipped profiles are package data (``kinematics/profiles/*.toml``,
listed by :func:`shipped_profiles`), a user's is a path.

The hand map is linear, ``q_fingers = C m + d`` (``C`` shape (n_joints, n_motors)):
one motor to one joint, a mimic joint (a second row on the same motor) and a
tendon coupling (the iCub's 9 motors to 20 joints) are all rows of it.

Reading a profile is plain TOML and numpy: no kinematics library is loaded.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .._numeric import all_finite
from ..errors import ConfigError, DataError, ShapeError

__all__ = [
    "ProfileError",
    "HandMap",
    "Aperture",
    "JointHalfSpaces",
    "ArmProfile",
    "GraspPosture",
    "BodyShape",
    "LinkCapsule",
    "Scene",
    "RobotProfile",
    "load_profile",
    "shipped_profiles",
    "DEFAULT_PROFILE",
]

DEFAULT_PROFILE = "icub"
_FRAME_KINDS = ("palm", "power", "pinch")
#: The experiments' scenarios (:data:`cds_service.sim.scenarios.SCENARIOS`): a profile runs all unless it says.
_SCENARIOS = ("reach", "target_jump", "falling_object", "pinch_to_power", "held_hand")


class ProfileError(ConfigError):
    """A robot profile that cannot be used: the message names the file and the key."""


# -- the parts ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class HandMap:
    """The hand's motors and the URDF finger joints they drive: ``q = C m + d``.

    Attributes:
        motors: Motor names, shape (n_motors,).
        ranges: Motor ranges [rad or m], shape (n_motors, 2).
        joints: The URDF finger joints driven, shape (n_joints,).
        matrix: ``C``, shape (n_joints, n_motors).
        offset: ``d`` [rad or m], shape (n_joints,).
        start: The motors of the relaxed hand a trial starts with, shape (n_motors,).
    """

    motors: tuple[str, ...]
    ranges: np.ndarray
    joints: tuple[str, ...]
    matrix: np.ndarray
    offset: np.ndarray
    start: np.ndarray
    _pinv: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_pinv", np.linalg.pinv(self.matrix))

    @property
    def n_motors(self) -> int:
        """Number of finger motors (the finger slave's dimension)."""
        return len(self.motors)

    @property
    def joint_ranges(self) -> np.ndarray:
        """The joints' ranges, the image of the motor ranges, shape (n_joints, 2)."""
        lo, hi = self.to_joints(self.ranges[:, 0]), self.to_joints(self.ranges[:, 1])
        return np.sort(np.stack([lo, hi], axis=1), axis=1)

    def _check(self, x, n: int, name: str) -> np.ndarray:
        arr = np.asarray(x, dtype=float)
        if arr.shape[-1:] != (n,):
            raise ShapeError(f"{name} must have {n} entries in its last axis, got shape {arr.shape}")
        if not all_finite(arr):
            raise DataError(f"{name} holds NaN or inf")
        return arr

    def to_joints(self, motors) -> np.ndarray:
        """The finger joints from the motors; batched over leading axes."""
        return self._check(motors, self.n_motors, "motors") @ self.matrix.T + self.offset

    def to_motors(self, joints) -> np.ndarray:
        """The motors that best explain the finger joints (least squares; exact in the map's image)."""
        return (self._check(joints, len(self.joints), "joints") - self.offset) @ self._pinv.T

    def clip(self, motors) -> np.ndarray:
        """``motors`` clipped into their ranges."""
        return np.clip(np.asarray(motors, dtype=float), self.ranges[:, 0], self.ranges[:, 1])


@dataclass(frozen=True, eq=False)
class Aperture:
    """How the hand's opening is measured, from the fingers alone (one formula per frame kind).

    ``pinch``: the distance between two fingertips, less ``less_m``. ``power``: twice the
    distance of one fingertip from the power frame's grasp axis (its y axis), less
    ``less_m`` (a hand closing symmetrically about that axis); or, where ``power`` names
    two fingertips (a gripper with a fixed jaw and a moving one, which closes about no
    axis of the hand), their distance, as the pinch's. Both are fixed in the hand, so
    they change only when the fingers move.

    Attributes:
        tips: Fingertip name -> (link, the tip's offset in the link [m], shape (3,)).
        pinch: The two fingertips of the pinch measure.
        power: The fingertip of the power measure, or its two fingertips.
        less_m: Subtracted from both (a phalanx's thickness) [m].
    """

    tips: dict[str, tuple[str, np.ndarray]]
    pinch: tuple[str, str]
    power: str | tuple[str, str]
    less_m: float

    def tip_links(self) -> tuple[str, ...]:
        """The links the measure needs the poses of."""
        return tuple(dict.fromkeys(link for link, _ in self.tips.values()))

    def measure(self, kind: str, link_pose, frame_pose: tuple[np.ndarray, np.ndarray] | None = None) -> float:
        """The aperture [m] across a hand of ``kind`` ("pinch", else the power measure).

        Args:
            kind: "pinch" for the tip-to-tip distance, anything else for the power measure.
            link_pose: ``link -> (position [m], rotation)`` in one frame (any kinematics library's).
            frame_pose: The power frame's (position, rotation) in that frame (the power measure).
        """

        def tip(name: str) -> np.ndarray:
            link, offset = self.tips[name]
            p, R = link_pose(link)
            return np.asarray(p, dtype=float) + np.asarray(R, dtype=float) @ offset

        def apart(a: str, b: str) -> float:
            return float(np.linalg.norm(tip(a) - tip(b))) - self.less_m

        if kind == "pinch":
            return apart(*self.pinch)
        if not isinstance(self.power, str):  # two jaws: their distance
            return apart(*self.power)
        if frame_pose is None:
            raise ValueError("the power aperture needs the power frame's pose")
        pos, R = frame_pose
        axis = np.asarray(R, dtype=float)[:, 1]
        d = tip(self.power) - np.asarray(pos, dtype=float)
        return 2.0 * float(np.linalg.norm(d - (d @ axis) * axis)) - self.less_m


@dataclass(frozen=True, eq=False)
class JointHalfSpaces:
    """An extra IK constraint by name: ``G q <= h`` on ``joints`` (a hard constraint of the QP).

    Attributes:
        name: The constraint's name (the profile's key).
        joints: The joints it bounds, shape (n,).
        G: shape (k, n).
        h: shape (k,) [rad].
    """

    name: str
    joints: tuple[str, ...]
    G: np.ndarray
    h: np.ndarray


@dataclass(frozen=True, eq=False)
class ArmProfile:
    """One arm the CDS can drive, and its hand.

    Attributes:
        name: The arm's key in the profile (the service's ``side``).
        joints: The joints the IK drives for it (torso or waist, then the arm), in QP order.
        frames: Frame kind (``palm``, ``power``, ``pinch``) -> URDF link.
        hand: Its finger motors and how they drive the finger joints.
        aperture: How its opening is measured.
        reopen_joint: The finger joint whose motion the trials record (the paper's index joint).
        reopen_sign: +1 when that joint's angle grows as the hand closes, -1 when it shrinks.
        reopened_at_least: How far that joint must move back open after a perturbation for the
            trial to count as re-opened [rad or m] (the iCub: 0.05 rad).
        held_link: The link a held-hand perturbation holds.
        held_force_n: The most force [N] the hold exerts on it (``held_force_n``, default 5000):
            more than the arm can push with, so that the hand stays where it is held.
        constraints: Extra IK constraints (half-spaces on joints).
        orientation_axes: The axes of the hand's frame (its own ``x``, ``y``, ``z``) the IK turns the
            hand about to follow the orientation slave (``orientation_axes``, default ``"xyz"``: every
            orientation). An arm of fewer than six joints cannot take every orientation: its profile
            names the turns it can make, and the IK and its orientation error leave the others free.
    """

    name: str
    joints: tuple[str, ...]
    frames: dict[str, str]
    hand: HandMap
    aperture: Aperture
    reopen_joint: str
    reopen_sign: float
    reopened_at_least: float
    held_link: str
    held_force_n: float = 5000.0
    constraints: tuple[JointHalfSpaces, ...] = ()
    orientation_axes: str = "xyz"

    @property
    def reopen_motor(self) -> int:
        """The index of the motor that drives :attr:`reopen_joint` the most (the iCub's index proximal)."""
        row = self.hand.matrix[self.hand.joints.index(self.reopen_joint)]
        return int(np.argmax(np.abs(row)))

    def frame(self, kind: str) -> str:
        """The link of a frame kind; KeyError naming the kinds."""
        if kind not in self.frames:
            raise KeyError(f"unknown frame kind {kind!r}; choose one of {list(self.frames)}")
        return self.frames[kind]


@dataclass(frozen=True, eq=False)
class GraspPosture:
    """A grasp label's hand: motors open and closed on the object, the palm relative to the object.

    Attributes:
        open: Motors with the hand open [rad or m], shape (n_motors,).
        closed: Motors closed on the object, shape (n_motors,).
        palm: The hand's orientation relative to the object's (task) frame, shape (3, 3).
        object_size_m: The typical object's width [m].
    """

    open: np.ndarray
    closed: np.ndarray
    palm: np.ndarray
    object_size_m: float


@dataclass(frozen=True)
class BodyShape:
    """A part of the robot's body as a capsule: the points within ``radius`` of a segment (a sphere when its ends meet).

    Each end is a point fixed in a link frame, so the shape moves with the robot. Fitted to the links
    (their joints' positions), not taken from the URDF's collision meshes (docs/safety.md).

    Attributes:
        name: The part's name (``[body.<name>]``), as refusals name it.
        ends: The segment's two ends: (link frame, offset in that frame [m]) each.
        radius: The capsule's radius [m].
        arm: The arm the part belongs to (None: the trunk, the head): a target of that arm is not
            refused for being inside its own arm.
        meets: The parts it meets at a joint (``meets = [...]``): they overlap there by design, and
            the pair is never checked (as for two parts that share a link frame).
    """

    name: str
    ends: tuple[tuple[str, tuple[float, float, float]], tuple[str, tuple[float, float, float]]]
    radius: float
    arm: str | None = None
    meets: tuple[str, ...] = ()

    def adjacent(self, other: BodyShape) -> bool:
        """True when the pair is never checked: the two share a link frame, or one names the other in ``meets``."""
        frames = {f for f, _ in self.ends}
        return bool(frames & {f for f, _ in other.ends}) or other.name in self.meets or self.name in other.meets


@dataclass(frozen=True)
class LinkCapsule:
    """A link's collision shape replacing its URDF's (``[collision.<link>]``): a capsule fixed in the link's frame.

    Attributes:
        link: The URDF link whose ``<collision>`` elements it replaces.
        a, b: The segment's ends in the link's frame [m].
        radius: The capsule's radius [m].
    """

    link: str
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float


@dataclass(frozen=True, eq=False)
class Scene:
    """Where the experiments' scene sits in the robot's root frame (all [m]).

    Attributes:
        table_top_z: Height of the table top.
        table_centre: The table's centre (x, y).
        table_half: The table's half extents (x, y, z).
        stand_height: Objects rest on stands this tall.
        object_x: The range an object's x is drawn from.
        object_y: The range an object's y is drawn from.
        start_offset: The hand's start, from the object, shape (3,).
        start_jitter: Half the range of the start's random offset per axis.
        jump_sign: The side a target jump goes (+1 or -1 along y): away from where the hand comes from.
        jump_direction: The direction a target jump moves the object, (x, y) in the table's plane, of
            unit length (``scene.jump_direction``; default: along y, ``(0, jump_sign)``).
        palm_down: The palm frame's rotation in the world for a palm-down grasp, shape (3, 3).
        camera: The offscreen camera's ``target`` (3,), ``distance``, ``yaw``, ``pitch`` [deg].
        floor_z: Height of the floor, where an object that leaves the table comes to rest
            (``floor_z``; default: a 0.75 m table's foot, ``table_top_z - 0.75``).
        demo_scale: The synthetic demonstrations' reach and target jumps (a person's: about 25 cm,
            jumps of 8-14 cm) scaled by this to the robot's workspace (``demo_scale``, default 1);
            their timing stays a person's (``cds_service.demos.generator``).
        scenarios: The robot's own defaults of the experiments' scenario parameters
            (``[scene.scenarios.NAME]``: scenario -> {parameter: a number, a [low, high] range or a
            grasp label}), over each scenario's defaults; what a sweep's cell or a caller gives still
            sets each (``cds_service.sim.scenarios.scenario_params``, which checks them).
    """

    table_top_z: float
    table_centre: tuple[float, float]
    table_half: tuple[float, float, float]
    stand_height: float
    object_x: tuple[float, float]
    object_y: tuple[float, float]
    start_offset: np.ndarray
    start_jitter: float
    jump_sign: float
    palm_down: np.ndarray
    camera: dict[str, Any]
    floor_z: float = -0.75
    jump_direction: tuple[float, float] = (0.0, 1.0)
    scenarios: dict[str, dict[str, Any]] = field(default_factory=dict)
    demo_scale: float = 1.0

    def on_table(self, position) -> bool:
        """False once ``position`` [m] (an object's centre) is below the table's top: the object fell off it.

        An object resting anywhere on the table has its centre above the top; one held in the
        hand is above it too, over the table or beside it (a jump can take it past the edge).
        """
        return float(position[2]) >= self.table_top_z


@dataclass(frozen=True, eq=False)
class RobotProfile:
    """A robot, as the package needs it (see the module docstring).

    Attributes:
        name: The profile's name.
        path: The file it was read from.
        summary: One line on the robot.
        urdf: The URDF file, resolved (package data, example-robot-data, or a path).
        root_frame: The robot's root link (the world frame of the service).
        extra_frames: Fixed frames added to the URDF: name -> (parent link, xyz [m], rpy [rad]).
        groups: Ordered joint groups; the canonical joint order is theirs, then any other joint in file order.
        arms: Arm name -> :class:`ArmProfile` (the first is the default).
        home: The home posture: joint -> [rad or m] (other joints: 0, clipped into the limits).
        velocity_limits: Joint -> velocity limit [rad/s or m/s] replacing the URDF's (where its are
            placeholders), with the source in the file's comments.
        grasps: Grasp label -> :class:`GraspPosture`.
        scene: Where the scene sits.
        scenarios: The experiments' scenarios this robot runs (the others need what it has not, and
            the profile says why in a comment).
        finger_stability_margin: ``[learning]``: the finger slave's contraction floor, relative to
            its demonstrations' rate, when it is not the master's (``cds learn``; None: the same).
        body: ``[body]``: the body's parts as capsules, name -> :class:`BodyShape` (empty: none
            described, no target is refused for being inside the body).
        collision: ``[collision]``: links whose URDF collision meshes do not fit them, link ->
            :class:`LinkCapsule` (the URDF the simulation loads has the capsule instead).
    """

    name: str
    path: Path
    summary: str
    urdf: Path
    root_frame: str
    extra_frames: dict[str, tuple[str, tuple[float, ...], tuple[float, ...]]]
    groups: dict[str, tuple[str, ...]]
    arms: dict[str, ArmProfile]
    home: dict[str, float]
    velocity_limits: dict[str, float]
    grasps: dict[str, GraspPosture]
    scene: Scene
    scenarios: tuple[str, ...] = ()
    finger_stability_margin: float | None = None
    body: dict[str, BodyShape] = field(default_factory=dict)
    collision: dict[str, LinkCapsule] = field(default_factory=dict)

    def arm(self, side: str | None = None) -> ArmProfile:
        """The arm named ``side`` (None or "": the profile's first); ProfileError naming the arms."""
        if not side:
            return next(iter(self.arms.values()))
        if side not in self.arms:
            raise ProfileError(f"{self.path}: robot {self.name!r} has no arm {side!r}; its arms: {list(self.arms)}")
        return self.arms[side]

    @property
    def canonical_order(self) -> tuple[str, ...]:
        """The joints of :attr:`groups`, in order."""
        return tuple(j for names in self.groups.values() for j in names)

    @property
    def finger_joints(self) -> tuple[str, ...]:
        """Every finger joint of every arm's hand."""
        return tuple(j for arm in self.arms.values() for j in arm.hand.joints)


# -- reading -----------------------------------------------------------------------------------------
def _profiles_folder() -> Path:
    return Path(str(resources.files("cds_service.kinematics").joinpath("profiles")))


def shipped_profiles() -> dict[str, Path]:
    """The profiles shipped with the package: name -> file."""
    return {p.stem: p for p in sorted(_profiles_folder().glob("*.toml"))}


class _Reader:
    """Typed access to a profile's TOML with errors that name the file and the key."""

    def __init__(self, path: Path, data: dict):
        self.path = path
        self.data = data

    def fail(self, key: str, problem: str) -> ProfileError:
        return ProfileError(f"{self.path}: {key}: {problem}")

    def get(self, key: str, default: Any = ..., table: dict | None = None, prefix: str = "") -> Any:
        node: Any = self.data if table is None else table
        full = f"{prefix}{key}"
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                if default is ...:
                    raise self.fail(full, "missing")
                return default
            node = node[part]
        return node

    def number(self, key: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise self.fail(key, f"must be a finite number, got {value!r}")
        return float(value)

    def numbers(self, key: str, value: Any, n: int | None = None) -> np.ndarray:
        if not isinstance(value, list):
            raise self.fail(key, f"must be a list of numbers, got {value!r}")
        arr = np.array([self.number(key, v) for v in value], dtype=float)
        if n is not None and arr.shape != (n,):
            raise self.fail(key, f"must have {n} numbers, got {len(value)}")
        return arr

    def matrix(self, key: str, value: Any, shape: tuple[int, int] | None = None) -> np.ndarray:
        if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
            raise self.fail(key, "must be a list of rows of numbers")
        rows = [self.numbers(key, r) for r in value]
        if len({len(r) for r in rows}) != 1:
            raise self.fail(key, "rows of different lengths")
        arr = np.array(rows)
        if shape is not None and arr.shape != shape:
            raise self.fail(key, f"must have shape {shape}, got {arr.shape}")
        return arr

    def names(self, key: str, value: Any) -> tuple[str, ...]:
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise self.fail(key, f"must be a list of names, got {value!r}")
        twice = sorted({v for v in value if value.count(v) > 1})
        if twice:
            raise self.fail(key, f"names {twice[0]!r} twice: {value}")
        return tuple(value)

    def text(self, key: str, value: Any) -> str:
        if not isinstance(value, str) or not value:
            raise self.fail(key, f"must be a non-empty string, got {value!r}")
        return value

    def rotation(self, key: str, value: Any) -> np.ndarray:
        R = self.matrix(key, value, (3, 3))
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise self.fail(key, "must be a rotation matrix (orthonormal rows, determinant +1)")
        return R


def load_profile(profile: str | Path | RobotProfile | None = None) -> RobotProfile:
    """A robot profile by shipped name (``"icub"``, ``"panda"``), by path, or passed through.

    Raises:
        ProfileError: no such profile, not TOML, or a key missing or invalid (named with the file).
    """
    if isinstance(profile, RobotProfile):
        return profile
    profile = DEFAULT_PROFILE if profile is None or profile == "" else profile
    shipped = shipped_profiles()
    path = shipped.get(str(profile)) if isinstance(profile, str) else None
    if path is None:
        path = Path(profile)
        if not path.is_file():
            raise ProfileError(f"no robot profile {str(profile)!r}: not a file, nor a shipped profile {list(shipped)}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: not valid TOML: {exc}") from None
    return _parse(_Reader(path, data))


def _urdf(r: _Reader) -> Path:
    table = r.get("urdf")
    kinds = [k for k in ("package", "example_robot_data", "file") if k in table]
    if len(kinds) != 1:
        raise r.fail("urdf", "give exactly one of package, example_robot_data or file")
    kind = kinds[0]
    ref = r.text(f"urdf.{kind}", table[kind])
    if kind == "package":
        path = Path(str(resources.files("cds_service.kinematics").joinpath("data", ref)))
    elif kind == "example_robot_data":
        from .robot_files import example_robot_data_share

        path = example_robot_data_share() / "example-robot-data" / "robots" / ref
    else:
        path = (r.path.parent / ref).resolve()
    if not path.is_file():
        raise r.fail(f"urdf.{kind}", f"no URDF at {path}")
    return path


def _hand(r: _Reader, key: str, table: dict) -> HandMap:
    motors = r.get("motors", table=table, prefix=f"{key}.")
    if not isinstance(motors, list) or not motors:
        raise r.fail(f"{key}.motors", "must be a list of {name, lower, upper} tables")
    names, ranges = [], []
    for i, m in enumerate(motors):
        k = f"{key}.motors[{i}]"
        names.append(r.text(f"{k}.name", r.get("name", table=m, prefix=f"{k}.")))
        lo = r.number(f"{k}.lower", r.get("lower", table=m, prefix=f"{k}."))
        hi = r.number(f"{k}.upper", r.get("upper", table=m, prefix=f"{k}."))
        if lo > hi:
            raise r.fail(k, f"lower {lo} above upper {hi}")
        ranges.append((lo, hi))
    if len(set(names)) != len(names):
        raise r.fail(f"{key}.motors", f"a motor is named twice: {names}")
    rows = r.get("joints", table=table, prefix=f"{key}.")
    if not isinstance(rows, list) or not rows:
        raise r.fail(f"{key}.joints", "must be a list of {joint, motors, offset} tables")
    joints, C, d = [], np.zeros((len(rows), len(names))), np.zeros(len(rows))
    for i, row in enumerate(rows):
        k = f"{key}.joints[{i}]"
        joints.append(r.text(f"{k}.joint", r.get("joint", table=row, prefix=f"{k}.")))
        d[i] = r.number(f"{k}.offset", r.get("offset", 0.0, table=row))
        gains = r.get("motors", {}, table=row)
        if not isinstance(gains, dict):
            raise r.fail(f"{k}.motors", "must be a table motor = gain")
        for motor, gain in gains.items():
            if motor not in names:
                raise r.fail(f"{k}.motors.{motor}", f"unknown motor; the hand's motors: {names}")
            C[i, names.index(motor)] = r.number(f"{k}.motors.{motor}", gain)
    if len(set(joints)) != len(joints):
        raise r.fail(f"{key}.joints", "a joint is listed twice")
    rng = np.array(ranges, dtype=float)
    start = r.numbers(f"{key}.start", r.get("start", table=table, prefix=f"{key}."), len(names))
    outside = [names[i] for i in np.flatnonzero((start < rng[:, 0]) | (start > rng[:, 1]))]
    if outside:
        raise r.fail(f"{key}.start", f"motors {outside} outside their ranges")
    return HandMap(tuple(names), rng, tuple(joints), C, d, start)


def _aperture(r: _Reader, key: str, table: dict) -> Aperture:
    tips_t = r.get("tips", table=table, prefix=f"{key}.")
    if not isinstance(tips_t, dict) or not tips_t:
        raise r.fail(f"{key}.tips", "must be a table name = {link, offset}")
    tips = {}
    for name, t in tips_t.items():
        k = f"{key}.tips.{name}"
        link = r.text(f"{k}.link", r.get("link", table=t, prefix=f"{k}."))
        tips[name] = (link, r.numbers(f"{k}.offset", r.get("offset", [0.0, 0.0, 0.0], table=t), 3))
    pinch = r.names(f"{key}.pinch", r.get("pinch", table=table, prefix=f"{key}."))
    power_v = r.get("power", table=table, prefix=f"{key}.")
    power: str | tuple[str, str]
    if isinstance(power_v, str):
        power = r.text(f"{key}.power", power_v)
        power_tips: tuple[str, ...] = (power,)
    else:
        power_tips = r.names(f"{key}.power", power_v)
        if len(power_tips) != 2:
            raise r.fail(f"{key}.power", "must name one fingertip, or two (their distance)")
        power = (power_tips[0], power_tips[1])
    for k, name in [(f"{key}.pinch", n) for n in pinch] + [(f"{key}.power", n) for n in power_tips]:
        if name not in tips:
            raise r.fail(k, f"unknown fingertip {name!r}; tips: {list(tips)}")
    if len(pinch) != 2:
        raise r.fail(f"{key}.pinch", "must name two fingertips")
    less = r.number(f"{key}.less_m", r.get("less_m", 0.0, table=table))
    return Aperture(tips, (pinch[0], pinch[1]), power, less)


def _constraint(r: _Reader, name: str) -> JointHalfSpaces:
    key = f"constraints.{name}"
    t = r.get(key)
    kind = r.get("kind", table=t, prefix=f"{key}.")
    if kind != "joint_half_spaces":
        raise r.fail(f"{key}.kind", f"unknown kind {kind!r}; kinds: ['joint_half_spaces']")
    joints = r.names(f"{key}.joints", r.get("joints", table=t, prefix=f"{key}."))
    G = r.matrix(f"{key}.G", r.get("G", table=t, prefix=f"{key}."))
    if G.shape[1] != len(joints):
        raise r.fail(f"{key}.G", f"has {G.shape[1]} columns for {len(joints)} joints")
    h = r.numbers(f"{key}.h", r.get("h", table=t, prefix=f"{key}."), G.shape[0])
    return JointHalfSpaces(name, joints, G, h)


def _arm(r: _Reader, name: str) -> ArmProfile:
    key = f"arms.{name}"
    t = r.get(key)
    frames_t = r.get("frames", table=t, prefix=f"{key}.")
    missing = [k for k in _FRAME_KINDS if k not in frames_t]
    if missing:
        raise r.fail(f"{key}.frames", f"missing the frame kinds {missing} (kinds: {list(_FRAME_KINDS)})")
    frames = {k: r.text(f"{key}.frames.{k}", frames_t[k]) for k in _FRAME_KINDS}
    hand = _hand(r, f"{key}.hand", r.get("hand", table=t, prefix=f"{key}."))
    reopen = r.get("reopen", table=t, prefix=f"{key}.")
    reopen_joint = r.text(f"{key}.reopen.joint", r.get("joint", table=reopen, prefix=f"{key}.reopen."))
    if reopen_joint not in hand.joints:
        raise r.fail(f"{key}.reopen.joint", f"{reopen_joint!r} is not a joint of the hand {list(hand.joints)}")
    closes = r.get("closes", table=reopen, prefix=f"{key}.reopen.")
    if closes not in ("up", "down"):
        raise r.fail(
            f"{key}.reopen.closes", f"must be 'up' or 'down' (the joint's angle as the hand closes), got {closes!r}"
        )
    at_least = r.number(f"{key}.reopen.at_least", r.get("at_least", table=reopen, prefix=f"{key}.reopen."))
    if not at_least > 0:
        raise r.fail(f"{key}.reopen.at_least", f"must be > 0 (in the joint's units), got {at_least:g}")
    constraints = tuple(_constraint(r, c) for c in r.names(f"{key}.constraints", r.get("constraints", [], table=t)))
    return ArmProfile(
        name=name,
        joints=r.names(f"{key}.joints", r.get("joints", table=t, prefix=f"{key}.")),
        frames=frames,
        hand=hand,
        aperture=_aperture(r, f"{key}.aperture", r.get("aperture", table=t, prefix=f"{key}.")),
        reopen_joint=reopen_joint,
        reopen_sign=1.0 if closes == "up" else -1.0,
        reopened_at_least=at_least,
        held_link=r.text(f"{key}.held_link", r.get("held_link", table=t, prefix=f"{key}.")),
        held_force_n=_positive(r, f"{key}.held_force_n", r.get("held_force_n", 5000.0, table=t)),
        constraints=constraints,
        orientation_axes=_axes(r, f"{key}.orientation_axes", r.get("orientation_axes", "xyz", table=t)),
    )


def _axes(r: _Reader, key: str, value: Any) -> str:
    """Some of a frame's axes, in order (``"xyz"``, ``"yz"``, ...)."""
    text = r.text(key, value)
    if not set(text) <= set("xyz") or len(set(text)) != len(text):
        raise r.fail(key, f"must name some of the axes x, y and z once each (like 'yz'), got {text!r}")
    return "".join(a for a in "xyz" if a in text)


def _grasps(r: _Reader, n_motors: int) -> dict[str, GraspPosture]:
    out = {}
    for label, t in r.get("grasps").items():
        key = f"grasps.{label}"
        out[label] = GraspPosture(
            open=r.numbers(f"{key}.open", r.get("open", table=t, prefix=f"{key}."), n_motors),
            closed=r.numbers(f"{key}.closed", r.get("closed", table=t, prefix=f"{key}."), n_motors),
            palm=r.rotation(f"{key}.palm", r.get("palm", table=t, prefix=f"{key}.")),
            object_size_m=r.number(f"{key}.object_size_m", r.get("object_size_m", table=t, prefix=f"{key}.")),
        )
    if not out:
        raise r.fail("grasps", "no grasp labels")
    return out


def _pair(r: _Reader, key: str) -> tuple[float, float]:
    a, b = r.numbers(key, r.get(key), 2)
    if a > b:
        raise r.fail(key, f"low {a} above high {b}")
    return float(a), float(b)


def _scene(r: _Reader) -> Scene:
    cam = r.get("scene.camera")
    camera = {
        "target": tuple(r.numbers("scene.camera.target", r.get("target", table=cam, prefix="scene.camera."), 3)),
        **{
            k: r.number(f"scene.camera.{k}", r.get(k, table=cam, prefix="scene.camera."))
            for k in ("distance", "yaw", "pitch")
        },
    }
    sign = r.number("scene.jump_sign", r.get("scene.jump_sign"))
    if sign not in (-1.0, 1.0):
        raise r.fail("scene.jump_sign", f"must be 1 or -1, got {sign:g}")
    return Scene(
        table_top_z=r.number("scene.table_top_z", r.get("scene.table_top_z")),
        table_centre=tuple(r.numbers("scene.table_centre", r.get("scene.table_centre"), 2)),
        table_half=tuple(r.numbers("scene.table_half", r.get("scene.table_half"), 3)),
        stand_height=r.number("scene.stand_height", r.get("scene.stand_height")),
        object_x=_pair(r, "scene.object_x"),
        object_y=_pair(r, "scene.object_y"),
        start_offset=r.numbers("scene.start_offset", r.get("scene.start_offset"), 3),
        start_jitter=r.number("scene.start_jitter", r.get("scene.start_jitter")),
        jump_sign=sign,
        palm_down=r.rotation("scene.palm_down", r.get("scene.palm_down")),
        camera=camera,
        floor_z=_floor(r),
        jump_direction=_jump_direction(r, sign),
        scenarios=_scenario_defaults(r),
        demo_scale=_positive(r, "scene.demo_scale", r.get("scene.demo_scale", 1.0)),
    )


def _scenario_defaults(r: _Reader) -> dict[str, dict[str, Any]]:
    """``[scene.scenarios.NAME]``: parameter -> a number, a [low, high] pair or a name (checked by their user)."""
    given = r.get("scene.scenarios", {})
    if not isinstance(given, dict):
        raise r.fail("scene.scenarios", "must be a table of scenario tables (scene.scenarios.NAME)")
    out: dict[str, dict[str, Any]] = {}
    for name, table in given.items():
        key = f"scene.scenarios.{name}"
        if name not in _SCENARIOS:
            raise r.fail(key, f"unknown scenario {name!r}; choose from {list(_SCENARIOS)}")
        if not isinstance(table, dict):
            raise r.fail(key, "must be a table of parameter = value")
        values: dict[str, Any] = {}
        for k, v in table.items():
            if isinstance(v, str):
                values[k] = v
            elif isinstance(v, list):
                values[k] = tuple(r.numbers(f"{key}.{k}", v, 2))
            else:
                values[k] = r.number(f"{key}.{k}", v)
        out[name] = values
    return out


def _jump_direction(r: _Reader, sign: float) -> tuple[float, float]:
    given = r.get("scene.jump_direction", None)
    if given is None:
        return (0.0, sign)
    x, y = r.numbers("scene.jump_direction", given, 2)
    n = math.hypot(x, y)
    if abs(n - 1.0) > 1e-6:
        raise r.fail("scene.jump_direction", f"must be of unit length, got [{x:g}, {y:g}] (length {n:g})")
    return (float(x), float(y))


def _floor(r: _Reader) -> float:
    top = r.number("scene.table_top_z", r.get("scene.table_top_z"))
    floor = r.number("scene.floor_z", r.get("scene.floor_z", top - 0.75))
    if floor >= top:
        raise r.fail("scene.floor_z", f"must lie below the table top ({top:g}), got {floor:g}")
    return floor


def _parse(r: _Reader) -> RobotProfile:
    groups_t = r.get("joints")
    if not isinstance(groups_t, dict) or not groups_t:
        raise r.fail("joints", "must be a table of joint groups (group = [names])")
    groups = {g: r.names(f"joints.{g}", v) for g, v in groups_t.items()}
    arms_t = r.get("arms")
    if not isinstance(arms_t, dict) or not arms_t:
        raise r.fail("arms", "must hold at least one arm table")
    arms = {name: _arm(r, name) for name in arms_t}
    n_motors = {a.hand.n_motors for a in arms.values()}
    if len(n_motors) != 1:
        raise r.fail("arms", "every arm's hand must have the same number of motors")
    extra = {}
    for name, t in r.get("frames", {}).items():
        key = f"frames.{name}"
        extra[name] = (
            r.text(f"{key}.parent", r.get("parent", table=t, prefix=f"{key}.")),
            tuple(r.numbers(f"{key}.xyz", r.get("xyz", [0.0, 0.0, 0.0], table=t), 3)),
            tuple(r.numbers(f"{key}.rpy", r.get("rpy", [0.0, 0.0, 0.0], table=t), 3)),
        )
    home = {j: r.number(f"home.{j}", v) for j, v in r.get("home", {}).items()}
    velocity = {j: r.number(f"velocity_limits.{j}", v) for j, v in r.get("velocity_limits", {}).items()}
    bad = [j for j, v in velocity.items() if v <= 0]
    if bad:
        raise r.fail(f"velocity_limits.{bad[0]}", "must be > 0")
    return RobotProfile(
        name=r.text("name", r.get("name")),
        path=r.path,
        summary=str(r.get("summary", "")),
        urdf=_urdf(r),
        root_frame=r.text("urdf.root", r.get("urdf.root")),
        extra_frames=extra,
        groups=groups,
        arms=arms,
        home=home,
        velocity_limits=velocity,
        grasps=_grasps(r, n_motors.pop()),
        scene=_scene(r),
        scenarios=r.names("scenarios", r.get("scenarios", list(_SCENARIOS))),
        finger_stability_margin=_margin(r),
        body=_body(r, arms),
        collision=_collision(r),
    )


def _xyz(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _entries(r: _Reader, section: str, what: str, keys: tuple[str, ...]):
    """``(name, key, table)`` for each ``[section.<name>]`` table, its keys among ``keys``; ProfileError naming what is wrong."""
    table = r.get(section, {})
    holds = ", ".join(keys)
    if not isinstance(table, dict):
        raise r.fail(section, f"must be a table of {what}s ([{section}.<name>] with {holds})")
    for name, t in table.items():
        key = f"{section}.{name}"
        if not isinstance(t, dict):
            raise r.fail(key, f"must be a table ({holds})")
        unknown = sorted(set(t) - set(keys))
        if unknown:
            raise r.fail(f"{key}.{unknown[0]}", f"unknown key; a {what} holds {holds}")
        yield name, key, t


def _body(r: _Reader, arms: dict) -> dict[str, BodyShape]:
    shapes = {}
    keys = ("from", "to", "from_xyz", "to_xyz", "radius", "arm", "meets")
    for name, key, t in _entries(r, "body", "part", keys):
        if "to_xyz" in t and "to" not in t:
            raise r.fail(f"{key}.to_xyz", "needs to (the link frame it is in); a sphere has neither")
        ends = [
            (
                r.text(f"{key}.{k}", r.get(k, table=t, prefix=f"{key}.")),
                r.numbers(f"{key}.{k}_xyz", r.get(f"{k}_xyz", [0.0, 0.0, 0.0], table=t), 3),
            )
            for k in ("from", "to")
            if k == "from" or "to" in t
        ]
        if len(ends) == 1:  # a sphere: both ends at the one point
            ends.append(ends[0])
        (fa, oa), (fb, ob) = ends
        arm = r.get("arm", None, table=t)
        if arm is not None and arm not in arms:
            raise r.fail(f"{key}.arm", f"names no arm of the profile ({list(arms)}), got {arm!r}")
        radius = _positive(r, f"{key}.radius", r.get("radius", table=t, prefix=f"{key}."))
        meets = r.names(f"{key}.meets", t.get("meets", []))
        shapes[name] = BodyShape(name, ((fa, _xyz(oa)), (fb, _xyz(ob))), radius, arm, meets)
    parts = set(shapes)
    for name, shape in shapes.items():
        for other in shape.meets:
            if other == name or other not in parts:
                what = "itself" if other == name else f"no part of [body] ({sorted(parts)})"
                raise r.fail(f"body.{name}.meets", f"names {what}, got {other!r}")
    return shapes


def _collision(r: _Reader) -> dict[str, LinkCapsule]:
    out = {}
    for link, key, t in _entries(r, "collision", "link's capsule", ("from_xyz", "to_xyz", "radius")):
        a = r.numbers(f"{key}.from_xyz", r.get("from_xyz", table=t, prefix=f"{key}."), 3)
        b = r.numbers(f"{key}.to_xyz", r.get("to_xyz", table=t, prefix=f"{key}."), 3)
        radius = _positive(r, f"{key}.radius", r.get("radius", table=t, prefix=f"{key}."))
        out[link] = LinkCapsule(link, _xyz(a), _xyz(b), radius)
    return out


def _positive(r: _Reader, key: str, value: Any) -> float:
    number = r.number(key, value)
    if not number > 0:
        raise r.fail(key, f"must be > 0, got {number:g}")
    return number


def _margin(r: _Reader) -> float | None:
    table = r.get("learning", {})
    if not isinstance(table, dict):
        raise r.fail("learning", "must be a table")
    unknown = sorted(set(table) - {"finger_stability_margin"})
    if unknown:
        raise r.fail(f"learning.{unknown[0]}", "unknown key; [learning] holds finger_stability_margin")
    value = r.get("learning.finger_stability_margin", None)
    if value is None:
        return None
    margin = r.number("learning.finger_stability_margin", value)
    if not 0.0 < margin <= 50.0:
        raise r.fail("learning.finger_stability_margin", f"must lie in (0, 50], got {margin:g}")
    return margin
