"""The robot this project drives: ``icub_cds.urdf`` (package data, built by ``robots/build_icub_cds.py``), its joints and limits, and resolved copies.

Reading the URDF here is plain XML parsing (no Pinocchio), so the service can check
commands against the limits without loading a kinematics library. The generated
URDF keeps example-robot-data's ``package://`` mesh references (it is portable);
:func:`resolved_urdf_text` and :func:`resolved_urdf_file` turn them into absolute
paths of the installed package for loaders that need files (PyBullet).
"""

from __future__ import annotations

import hashlib
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import CDSError, ShapeError
from .icub import NECK_JOINTS, SIDES, TORSO_JOINTS, arm_joints, finger_joints, hand_frames
from .robot_files import resolve_package_uris

__all__ = [
    "robot_urdf_path",
    "resolved_urdf_text",
    "resolved_urdf_file",
    "chain_urdf_text",
    "welded_urdf_text",
    "RobotDescription",
    "load_description",
]

_URDF_NAME = "icub_cds.urdf"


def robot_urdf_path() -> Path:
    """The generated URDF, shipped in the package (``cds_service/kinematics/data/``).

    Its meshes are ``package://example-robot-data/...`` references: other tools want
    :func:`resolved_urdf_text` (or ``cds robot --urdf-out FILE``), which makes them absolute.

    Raises:
        CDSError: the file is missing, or the package is not installed as plain files.
    """
    ref = resources.files("cds_service.kinematics").joinpath("data", _URDF_NAME)
    path = Path(str(ref))
    if not path.is_file():
        raise CDSError(f"robot URDF not found at {path}: the package must be installed as files, with its data")
    return path


def resolved_urdf_text(path: str | Path | None = None) -> str:
    """URDF text with every ``package://example-robot-data/`` reference made absolute."""
    path = robot_urdf_path() if path is None else Path(path)
    return resolve_package_uris(path.read_text())


def resolved_urdf_file(
    path: str | Path | None = None, folder: str | Path | None = None, text: str | None = None
) -> Path:
    """Write the resolved URDF (or ``text``, a URDF made from it) to ``folder`` (default: the system temp folder).

    Returns its path. The file name carries a hash of the content, so concurrent processes share one copy.
    """
    text = resolved_urdf_text(path) if text is None else text
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    folder = Path(tempfile.gettempdir()) if folder is None else Path(folder)
    out = folder / f"icub_cds-{digest}.urdf"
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


def chain_urdf_text(frames, path: str | Path | None = None) -> str:
    """The URDF cut down to the kinematic chain that carries ``frames`` (link names).

    Kept: the links from the root to each frame, the joints between them, and the
    links fixed to the frames' parents (their sibling frames); visuals and collisions
    are dropped. Everything else (for the hand frames of one side: the neck, the
    other arm, the fingers) cannot move those frames, so a kinematics library that
    loads this text computes their poses and Jacobians at a fraction of the cost.

    Raises:
        CDSError: a frame is not a link of the URDF.
    """
    path = robot_urdf_path() if path is None else Path(path)
    root = ET.fromstring(path.read_text())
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


def welded_urdf_text(angles: dict, path: str | Path | None = None) -> str:
    """The resolved URDF with the joints of ``angles`` (name -> [rad]) welded: fixed at those angles.

    Each welded joint becomes ``fixed`` with its rotation at that angle folded into its
    origin, so the links below it sit exactly where the movable joint would hold them.
    A simulator steps the rest of the robot without the welded joints (for a service that
    drives one arm: the other arm, its hand and the neck).

    Raises:
        CDSError: a name is not a revolute joint of the URDF.
    """
    from scipy.spatial.transform import Rotation

    root = ET.fromstring(resolved_urdf_text(path))
    by_name = {j.get("name"): j for j in root.findall("joint")}
    for name, angle in angles.items():
        joint = by_name.get(name)
        if joint is None or joint.get("type") not in ("revolute", "continuous"):
            raise CDSError(f"cannot weld {name!r}: not a revolute joint of the URDF")
        origin = joint.find("origin")
        if origin is None:
            origin = ET.SubElement(joint, "origin", {"xyz": "0 0 0", "rpy": "0 0 0"})
        axis_el = joint.find("axis")
        axis = np.array([float(v) for v in (axis_el.get("xyz", "1 0 0") if axis_el is not None else "1 0 0").split()])
        rpy = [float(v) for v in origin.get("rpy", "0 0 0").split()]
        R = Rotation.from_euler("xyz", rpy) * Rotation.from_rotvec(axis / np.linalg.norm(axis) * float(angle))
        origin.set("rpy", " ".join(f"{v:.12g}" for v in R.as_euler("xyz")))
        joint.set("type", "fixed")
        for tag in ("axis", "limit", "dynamics", "mimic", "safety_controller"):
            for element in joint.findall(tag):
                joint.remove(element)
    return ET.tostring(root, encoding="unicode")


@dataclass(frozen=True)
class RobotDescription:
    """Movable joints of the robot and their limits.

    The order is canonical: torso, neck, right arm, right fingers, left arm, left
    fingers (then any other joint, in file order). Joint vectors on the wire use it.

    Attributes:
        joint_names: Names of the movable joints, shape (n,).
        lower: Lower position limits [rad], shape (n,).
        upper: Upper position limits [rad], shape (n,).
        velocity: Velocity limits [rad/s], shape (n,).
    """

    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray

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

    def groups(self, side: str = "r") -> dict[str, np.ndarray]:
        """Index arrays of the joint groups around one arm: torso, arm, fingers, other arm, other fingers, neck."""
        other = "l" if side == "r" else "r"
        return {
            "torso": self.index(TORSO_JOINTS),
            "arm": self.index(arm_joints(side)),
            "fingers": self.index(finger_joints(side)),
            "other_arm": self.index(arm_joints(other)),
            "other_fingers": self.index(finger_joints(other)),
            "neck": self.index(NECK_JOINTS),
        }

    def clip(self, q) -> np.ndarray:
        """``q`` clipped into the position limits; ``q`` must have one entry per joint."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n_joints,):
            raise ShapeError(f"joint vector must have shape ({self.n_joints},), got {q.shape}")
        return np.minimum(np.maximum(q, self.lower), self.upper)

    def neutral(self) -> np.ndarray:
        """A posture inside all limits: 0 where allowed, else the nearest limit."""
        return np.clip(np.zeros(self.n_joints), self.lower, self.upper)


def load_description(path: str | Path | None = None) -> RobotDescription:
    """Parse the movable joints (revolute or prismatic) and their limits from the URDF, in canonical order."""
    path = robot_urdf_path() if path is None else Path(path)
    root = ET.fromstring(path.read_text())
    limits: dict[str, tuple[float, float, float]] = {}
    for joint in root.findall("joint"):
        if joint.get("type") not in ("revolute", "prismatic"):
            continue
        name = joint.get("name")
        if name is None:
            raise CDSError(f"{path}: a {joint.get('type')} joint has no name")
        lo, hi, vel = (float(_child_attr(joint, "limit", a)) for a in ("lower", "upper", "velocity"))
        limits[name] = (lo, hi, vel)
    canonical = [*TORSO_JOINTS, *NECK_JOINTS]
    for side in SIDES:
        canonical += [*arm_joints(side), *finger_joints(side)]
    names = [n for n in canonical if n in limits] + [n for n in limits if n not in canonical]
    lower, upper, velocity = (np.array([limits[n][k] for n in names]) for k in range(3))
    for side in SIDES:
        for frame in hand_frames(side).values():
            if root.find(f"link[@name='{frame}']") is None:
                raise CDSError(f"{path} has no frame {frame!r}: rebuild it with robots/build_icub_cds.py")
    return RobotDescription(tuple(names), lower, upper, velocity)
