"""The robot's URDF (named by its profile, :mod:`~cds_service.kinematics.profile`), its joints and limits, and resolved copies.

Reading the URDF here is plain XML parsing (no Pinocchio), so the service can check
commands against the limits without loading a kinematics library. A profile's extra
frames are added to the text as fixed links. URDFs from example-robot-data keep its
``package://`` mesh references (portable); :func:`resolved_urdf_text` and
:func:`resolved_urdf_file` turn them into absolute paths of the installed package for
loaders that need files (PyBullet).
"""

from __future__ import annotations

import hashlib
import math
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._numeric import all_finite
from ..errors import CDSError, ParameterError, ShapeError
from .profile import RobotProfile, load_profile
from .robot_files import resolve_package_uris

__all__ = [
    "robot_urdf_path",
    "urdf_text",
    "resolved_urdf_text",
    "resolved_urdf_file",
    "chain_urdf_text",
    "welded_urdf_text",
    "RobotDescription",
    "load_description",
]

ProfileLike = str | Path | RobotProfile | None


def robot_urdf_path(profile: ProfileLike = None) -> Path:
    """The URDF file the robot's profile names (default: the iCub's ``icub_cds.urdf``, package data).

    Its meshes may be ``package://example-robot-data/...`` references: other tools want
    :func:`resolved_urdf_text` (or ``cds robot --urdf-out FILE``), which makes them absolute.
    """
    return load_profile(profile).urdf


def urdf_text(profile: ProfileLike = None) -> str:
    """The URDF text of the profile's robot: its extra frames added as fixed links, its ``[collision]`` shapes in.

    A link the URDF gives no ``<inertial>`` is massless, as the URDF specification and Pinocchio
    read it; it gets an explicit massless one, since PyBullet would give it 1 kg (the G1's sensor
    links: four kilograms on its torso and pelvis).
    """
    prof = load_profile(profile)
    text = prof.urdf.read_text()
    root = ET.fromstring(text)
    massless = [link for link in root.findall("link") if link.find("inertial") is None]
    if not prof.extra_frames and not prof.collision and not massless:
        return text
    links = {link.get("name") for link in root.findall("link")}
    for link in massless:
        _massless(link)
    _fit_collisions(root, prof)
    for name, (parent, xyz, rpy) in prof.extra_frames.items():
        if parent not in links:
            raise CDSError(f"{prof.path}: frames.{name}.parent: {prof.urdf} has no link {parent!r}")
        if name in links:
            raise CDSError(f"{prof.path}: frames.{name}: {prof.urdf} has a link {name!r} already")
        _massless(ET.SubElement(root, "link", {"name": name}))
        joint = ET.SubElement(root, "joint", {"name": f"{name}_joint", "type": "fixed"})
        ET.SubElement(joint, "parent", {"link": parent})
        ET.SubElement(joint, "child", {"link": name})
        ET.SubElement(joint, "origin", {"xyz": _floats(xyz), "rpy": _floats(rpy)})
    return ET.tostring(root, encoding="unicode")


def _massless(link) -> None:
    """Give ``link`` a massless ``<inertial>`` (PyBullet gives a link without one 1 kg)."""
    inertial = ET.Element("inertial")
    ET.SubElement(inertial, "mass", {"value": "0"})
    ET.SubElement(inertial, "inertia", {k: "0" for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")})
    link.insert(0, inertial)


def _fit_collisions(root, prof) -> None:
    """Replace the ``<collision>`` of each link of the profile's ``[collision]`` by its capsule.

    A capsule is written as a cylinder and a sphere at each end (every URDF reader takes those;
    urdfdom drops ``<capsule>``).
    """
    by_name = {link.get("name"): link for link in root.findall("link")}
    for name, cap in prof.collision.items():
        link = by_name.get(name)
        if link is None:
            raise CDSError(f"{prof.path}: collision.{name}: {prof.urdf} has no link {name!r}")
        for old in link.findall("collision"):
            link.remove(old)
        a, b = np.array(cap.a), np.array(cap.b)
        axis = b - a
        length = float(np.linalg.norm(axis))
        if length > 0.0:
            roll_pitch_yaw = _rpy_z_to(axis / length)
            _collision(
                link, f"{name}_capsule", (a + b) / 2.0, roll_pitch_yaw, "cylinder", radius=cap.radius, length=length
            )
        for end, point in (("a", a), ("b", b)):
            _collision(link, f"{name}_capsule_{end}", point, (0.0, 0.0, 0.0), "sphere", radius=cap.radius)


def _collision(link, name: str, xyz, rpy, shape: str, **size: float) -> None:
    element = ET.SubElement(link, "collision", {"name": name})
    ET.SubElement(element, "origin", {"xyz": _floats(xyz), "rpy": _floats(rpy)})
    geometry = ET.SubElement(element, "geometry")
    ET.SubElement(geometry, shape, {k: repr(float(v)) for k, v in size.items()})


def _rpy_z_to(d: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw [rad] of a rotation taking the z axis to the unit vector ``d`` (a cylinder's axis)."""
    pitch = math.atan2(math.hypot(d[0], d[1]), d[2])
    yaw = math.atan2(d[1], d[0])
    return (0.0, pitch, yaw)  # R = Rz(yaw) Ry(pitch): z -> (sin p cos y, sin p sin y, cos p)


def _floats(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def resolved_urdf_text(profile: ProfileLike = None) -> str:
    """URDF text (:func:`urdf_text`) with every ``package://example-robot-data/`` reference made absolute."""
    return resolve_package_uris(urdf_text(profile))


def resolved_urdf_file(profile: ProfileLike = None, folder: str | Path | None = None, text: str | None = None) -> Path:
    """Write the resolved URDF (or ``text``, a URDF made from it) to ``folder`` (default: the system temp folder).

    Returns its path. The file name carries a hash of the content, so concurrent processes share one copy.
    """
    text = resolved_urdf_text(profile) if text is None else text
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    folder = Path(tempfile.gettempdir()) if folder is None else Path(folder)
    out = folder / f"{load_profile(profile).name}-{digest}.urdf"
    if not out.is_file() or out.read_text() != text:
        tmp = out.with_suffix(f".{np.random.default_rng().integers(1 << 30)}.tmp")
        tmp.write_text(text)
        tmp.replace(out)
    return out


def _child_attr(element, tag: str, attr: str) -> str:
    """``element``'s child ``tag``'s attribute ``attr``; CDSError naming what is missing."""
    child = element.find(tag)
    value = None if child is None else child.get(attr)
    if value is None:
        raise CDSError(f"URDF element <{element.tag} name={element.get('name')!r}> has no <{tag} {attr}=...>")
    return value


def chain_urdf_text(frames, profile: ProfileLike = None) -> str:
    """The URDF cut down to the kinematic chain that carries ``frames`` (link names).

    Kept: the links from the root to each frame, the joints between them, and the
    links fixed to the frames' parents (their sibling frames); visuals and collisions
    are dropped. Everything else (for the hand frames of one side: the neck, the
    other arm, the fingers) cannot move those frames, so a kinematics library that
    loads this text computes their poses and Jacobians at a fraction of the cost.

    Raises:
        CDSError: a frame is not a link of the URDF.
    """
    path = robot_urdf_path(profile)
    root = ET.fromstring(urdf_text(profile))
    joints = root.findall("joint")
    by_child = {_child_attr(j, "child", "link"): j for j in joints}
    links = {link.get("name") for link in root.findall("link")}
    keep: set[str] = set()
    for frame in frames:
        if frame not in links:
            raise CDSError(f"{path} has no link {frame!r}")
        link = frame
        while link not in keep:
            keep.add(link)
            joint = by_child.get(link)
            if joint is None:
                break
            link = _child_attr(joint, "parent", "link")
    parents = {_child_attr(by_child[f], "parent", "link") for f in frames if f in by_child}
    for j in joints:  # the frames' fixed siblings (other frames of the same hand)
        if j.get("type") == "fixed" and _child_attr(j, "parent", "link") in parents:
            keep.add(_child_attr(j, "child", "link"))
    for link in root.findall("link"):
        if link.get("name") not in keep:
            root.remove(link)
            continue
        for tag in ("visual", "collision"):
            for element in link.findall(tag):
                link.remove(element)
    for j in joints:
        if _child_attr(j, "child", "link") not in keep:
            root.remove(j)
    return ET.tostring(root, encoding="unicode")


def welded_urdf_text(angles: dict, profile: ProfileLike = None) -> str:
    """The resolved URDF with the joints of ``angles`` (name -> [rad]) welded: fixed at those angles.

    Each welded joint becomes ``fixed`` with its rotation at that angle folded into its
    origin, so the links below it sit exactly where the movable joint would hold them.
    A simulator steps the rest of the robot without the welded joints (for a service that
    drives one arm: the other arm, its hand and the neck).

    Raises:
        CDSError: a name is not a revolute or prismatic joint of the URDF.
    """
    from scipy.spatial.transform import Rotation

    root = ET.fromstring(resolved_urdf_text(profile))
    by_name = {j.get("name"): j for j in root.findall("joint")}
    for name, angle in angles.items():
        joint = by_name.get(name)
        if joint is None or joint.get("type") not in ("revolute", "continuous", "prismatic"):
            raise CDSError(f"cannot weld {name!r}: not a revolute or prismatic joint of the URDF")
        origin = joint.find("origin")
        if origin is None:
            origin = ET.SubElement(joint, "origin", {"xyz": "0 0 0", "rpy": "0 0 0"})
        axis_el = joint.find("axis")
        axis = np.array([float(v) for v in (axis_el.get("xyz", "1 0 0") if axis_el is not None else "1 0 0").split()])
        rpy = [float(v) for v in origin.get("rpy", "0 0 0").split()]
        unit = axis / np.linalg.norm(axis)
        if joint.get("type") == "prismatic":  # a slide along the axis, in the joint's frame
            xyz = np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
            xyz += Rotation.from_euler("xyz", rpy).apply(unit * float(angle))
            origin.set("xyz", " ".join(f"{v:.12g}" for v in xyz))
        else:
            R = Rotation.from_euler("xyz", rpy) * Rotation.from_rotvec(unit * float(angle))
            origin.set("rpy", " ".join(f"{v:.12g}" for v in R.as_euler("xyz")))
        joint.set("type", "fixed")
        for tag in ("axis", "limit", "dynamics", "mimic", "safety_controller"):
            for element in joint.findall(tag):
                joint.remove(element)
    return ET.tostring(root, encoding="unicode")


@dataclass(frozen=True)
class RobotDescription:
    """Movable joints of the robot and their limits.

    The order is canonical: the profile's joint groups in order (for the iCub: torso,
    neck, right arm, right fingers, left arm, left fingers), then any other joint, in
    file order. Joint vectors on the wire use it.

    Attributes:
        joint_names: Names of the movable joints, shape (n,).
        lower: Lower position limits [rad], shape (n,).
        upper: Upper position limits [rad], shape (n,).
        velocity: Velocity limits [rad/s], shape (n,).
        home_q: The profile's home posture [rad], shape (n,) (None: :meth:`neutral`).
    """

    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    home_q: np.ndarray | None = None

    @property
    def n_joints(self) -> int:
        """Number of movable joints."""
        return len(self.joint_names)

    def index(self, names) -> np.ndarray:
        """Indices of ``names`` in :attr:`joint_names`; raises ``KeyError`` naming an unknown joint."""
        lookup = {n: i for i, n in enumerate(self.joint_names)}
        missing = [n for n in names if n not in lookup]
        if missing:
            raise KeyError(f"unknown joints {missing}; the robot has {list(self.joint_names)}")
        return np.array([lookup[n] for n in names], dtype=int)

    def groups(self, arm) -> dict[str, np.ndarray]:
        """Index arrays of one arm (an :class:`~cds_service.kinematics.profile.ArmProfile`).

        ``qp``: the joints its IK drives (torso or waist, then the arm); ``fingers``: its
        hand's finger joints; ``rest``: every other joint.
        """
        qp, fingers = self.index(arm.joints), self.index(arm.hand.joints)
        return {"qp": qp, "fingers": fingers, "rest": np.setdiff1d(np.arange(self.n_joints), np.union1d(qp, fingers))}

    def clip(self, q) -> np.ndarray:
        """``q`` clipped into the position limits; ``q`` must have one entry per joint."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n_joints,):
            raise ShapeError(f"joint vector must have shape ({self.n_joints},), got {q.shape}")
        return np.minimum(np.maximum(q, self.lower), self.upper)

    def checked(self, q, name: str = "q") -> np.ndarray:
        """``q`` as a joint vector clipped into the limits (an IK's start, say).

        Raises:
            ShapeError: ``q`` has the wrong length.
            ParameterError: ``q`` holds NaN or inf.
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n_joints,):
            raise ShapeError(f"{name} must have shape ({self.n_joints},), got {q.shape}")
        if not all_finite(q):
            raise ParameterError(f"{name} holds NaN or inf")
        return self.clip(q)

    def limited(self, q, *bounds) -> np.ndarray:
        """``q`` kept within each ``(ref, step)`` of ``bounds`` in turn (``ref - step .. ref + step``), then inside the limits.

        The one rate limit and clip of a command: the IK's guard and the control tick's safety
        filter (``step``: velocity limit x the time [rad or m], shape (n,)).
        """
        q = np.asarray(q, dtype=float)
        for ref, step in bounds:
            q = np.minimum(np.maximum(q, ref - step), ref + step)
        return np.minimum(np.maximum(q, self.lower), self.upper)

    def neutral(self) -> np.ndarray:
        """A posture inside all limits: 0 where allowed, else the nearest limit."""
        return np.clip(np.zeros(self.n_joints), self.lower, self.upper)

    def home(self) -> np.ndarray:
        """The robot's home posture (its profile's ``[home]``; other joints as :meth:`neutral`), inside the limits."""
        return self.neutral() if self.home_q is None else self.home_q.copy()


def load_description(profile: ProfileLike = None) -> RobotDescription:
    """The movable joints (revolute or prismatic; a mimic joint too, which the hand map drives) and their limits.

    Raises:
        CDSError: the URDF lacks a joint the profile names or a frame its arms use.
    """
    prof = load_profile(profile)
    text = urdf_text(prof)
    root = ET.fromstring(text)
    limits: dict[str, tuple[float, float, float]] = {}
    for joint in root.findall("joint"):
        if joint.get("type") not in ("revolute", "prismatic"):
            continue
        name = joint.get("name")
        if name is None:
            raise CDSError(f"{prof.urdf}: a {joint.get('type')} joint has no name")
        lo, hi, vel = (float(_child_attr(joint, "limit", a)) for a in ("lower", "upper", "velocity"))
        limits[name] = (lo, hi, vel)
    canonical = prof.canonical_order
    unknown = [n for n in canonical if n not in limits]
    if unknown:
        raise CDSError(f"{prof.path}: joints: {prof.urdf} has no movable joints {unknown}")
    names = list(canonical) + [n for n in limits if n not in canonical]
    unknown = [n for n in prof.velocity_limits if n not in limits]
    if unknown:
        raise CDSError(f"{prof.path}: velocity_limits: {prof.urdf} has no movable joints {unknown}")
    for n, v in prof.velocity_limits.items():  # the profile's figures where the URDF's are placeholders
        limits[n] = (limits[n][0], limits[n][1], v)
    lower, upper, velocity = (np.array([limits[n][k] for n in names]) for k in range(3))
    unknown = [n for n in prof.home if n not in limits]
    if unknown:
        raise CDSError(f"{prof.path}: home: {prof.urdf} has no movable joints {unknown}")
    home = np.clip(np.zeros(len(names)), lower, upper)
    for i, n in enumerate(names):
        home[i] = prof.home.get(n, home[i])
    home = np.minimum(np.maximum(home, lower), upper)
    links = {el.get("name") for el in root.findall("link")}
    for arm in prof.arms.values():
        for kind, frame in arm.frames.items():
            if frame not in links:
                raise CDSError(f"{prof.path}: arms.{arm.name}.frames.{kind}: {prof.urdf} has no link {frame!r}")
        for name in (*arm.joints, *arm.hand.joints):
            if name not in limits:
                raise CDSError(f"{prof.path}: arms.{arm.name}: {prof.urdf} has no movable joint {name!r}")
    return RobotDescription(tuple(names), lower, upper, velocity, home)
