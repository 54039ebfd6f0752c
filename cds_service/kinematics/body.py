"""The robot's body as capsules along its links, and the table, as targets must keep out of them.

A profile's ``[body]`` describes the body's parts (:class:`~cds_service.kinematics.profile.BodyShape`):
capsules whose ends are points fixed in link frames, fitted to the joints' positions rather than
taken from the URDF's collision meshes (example-robot-data's iCub meshes sit centimetres off their
links; docs/safety.md). :class:`Body` places them at a posture (Pinocchio's forward kinematics on
the profile's URDF, loaded on first use) and answers the questions the service asks of a target:
which part of the body it is inside (:meth:`Body.part_at`), and whether it is below the table's top
(:func:`below_table`). The same capsules measure how close two parts come (:meth:`Body.nearest_pairs`).

Everything here is numpy once the model is loaded; nothing of the service, the network or the physics.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import CDSError
from .profile import BodyShape, RobotProfile, Scene, load_profile
from .robot_model import RobotDescription, load_description, urdf_text

__all__ = [
    "Capsule",
    "Body",
    "Reach",
    "point_segment_distance",
    "closest_points",
    "nearest_candidates",
    "segment_distance",
    "below_table",
    "clear_of",
]


@dataclass(frozen=True)
class Capsule:
    """A body part placed at a posture: the segment ``a``-``b`` [m, root frame] and its radius [m]."""

    name: str
    a: np.ndarray
    b: np.ndarray
    radius: float
    arm: str | None = None


def point_segment_distance(p, a, b) -> float:
    """Distance [m] from point ``p`` to the segment ``a``-``b`` (a point when they meet)."""
    p, a, b = (np.asarray(v, dtype=float) for v in (p, a, b))
    ab = b - a
    n = float(ab @ ab)
    t = 0.0 if n == 0.0 else min(1.0, max(0.0, float((p - a) @ ab) / n))
    return float(np.linalg.norm(p - (a + t * ab)))


def closest_points(a, b, c, d) -> tuple[float, float, float]:
    """The nearest points of the segments ``a``-``b`` and ``c``-``d``: ``(s, t, distance)``.

    They are ``a + s (b - a)`` and ``c + t (d - c)``, ``s`` and ``t`` in [0, 1]; either segment may
    be a point. Plain floats: a few microseconds a pair, which numpy's small arrays are not.
    """
    return min(nearest_candidates(a, b, c, d), key=lambda c: c[2])


def nearest_candidates(a, b, c, d) -> list[tuple[float, float, float]]:
    """The five pairs of points :func:`closest_points` chooses from, ``(s, t, distance)`` each.

    The nearest points of the two lines clamped to the segments, then each end of one segment and
    its nearest point on the other. Each is a smooth function of the segments where the nearest of
    them may jump (nearly parallel segments): keeping every one apart keeps the segments apart.
    """
    ax, ay, az = (float(x) for x in a)
    bx, by, bz = (float(x) for x in b)
    cx, cy, cz = (float(x) for x in c)
    dx, dy, dz = (float(x) for x in d)
    ux, uy, uz = bx - ax, by - ay, bz - az
    vx, vy, vz = dx - cx, dy - cy, dz - cz
    wx, wy, wz = ax - cx, ay - cy, az - cz
    uu, vv, uv = ux * ux + uy * uy + uz * uz, vx * vx + vy * vy + vz * vz, ux * vx + uy * vy + uz * vz
    uw, vw = ux * wx + uy * wy + uz * wz, vx * wx + vy * wy + vz * wz
    den = uu * vv - uv * uv
    # The nearest pair on the two infinite lines, clamped to the segments; the ends tried too, so that
    # parallel and degenerate segments (a sphere is one) need no case of their own.
    s = _ratio(uv * vw - vv * uw, den) if den > 1e-12 * max(uu * vv, 1e-30) else 0.0
    t = _ratio(vw + s * uv, vv)
    s = _ratio(t * uv - uw, uu)
    return _candidates(wx, wy, wz, ux, uy, uz, vx, vy, vz, (s, t), uu, vv, uv, uw, vw)


def _candidates(wx, wy, wz, ux, uy, uz, vx, vy, vz, lines, uu, vv, uv, uw, vw) -> list[tuple[float, float, float]]:
    out = []
    for s, t in (
        lines,
        (0.0, _ratio(vw, vv)),
        (1.0, _ratio(vw + uv, vv)),
        (_ratio(-uw, uu), 0.0),
        (_ratio(uv - uw, uu), 1.0),
    ):
        gx, gy, gz = wx + s * ux - t * vx, wy + s * uy - t * vy, wz + s * uz - t * vz
        out.append((s, t, math.sqrt(gx * gx + gy * gy + gz * gz)))
    return out


def _ratio(num: float, den: float) -> float:
    """``num / den`` clamped to [0, 1]; 0 when ``den`` is 0 (a segment that is a point)."""
    return 0.0 if den <= 0.0 else min(1.0, max(0.0, num / den))


def segment_distance(a, b, c, d) -> float:
    """Shortest distance [m] between the segments ``a``-``b`` and ``c``-``d`` (either may be a point)."""
    return closest_points(a, b, c, d)[2]


def below_table(scene: Scene, point, margin: float = 0.0) -> bool:
    """True when ``point`` [m] lies over the scene's table (its footprint grown by ``margin``) and less than ``margin`` above its top."""
    return _below_box(point, scene.table_centre, scene.table_half[:2], scene.table_top_z, margin)


def _below_box(point, centre, half, top_z: float, margin: float) -> bool:
    """True when ``point`` is over the footprint ``centre`` +- ``half`` grown by ``margin``, and less than ``margin`` above ``top_z``."""
    p = np.asarray(point, dtype=float)
    over = abs(p[0] - centre[0]) <= half[0] + margin and abs(p[1] - centre[1]) <= half[1] + margin
    return bool(over and p[2] < top_z + margin)


def clear_of(keep_out: dict, point, extra_m: float = 0.0) -> bool:
    """True when ``point`` [m] keeps out of what a service's models query describes as ``keep_out``.

    ``keep_out`` is that reply's ``keep_out`` entry (the body's parts at the home posture, the
    table, the hand's reach from the arm's base); ``extra_m`` [m] is added to each margin (the
    body moves a little from home while it reaches: a client drawing targets it wants taken
    keeps a few centimetres more).
    """
    p = np.asarray(point, dtype=float)
    body = keep_out.get("body") or {}
    margin = float(body.get("margin_m", 0.0)) + extra_m
    for part in body.get("parts", []):
        if point_segment_distance(p, part["a"], part["b"]) < part["radius"] + margin:
            return False
    reach = keep_out.get("reach")
    if reach and reach["frames"]:
        allowed = float(reach["tolerance_m"]) - extra_m
        if min(float(np.linalg.norm(p - np.asarray(f["centre"]))) - f["radius"] for f in reach["frames"]) > allowed:
            return False
    table = keep_out.get("table")
    return not (table and _below_box(p, table["centre"], table["half"], table["top_z"], table["margin_m"] + extra_m))


class Body:
    """The profile's body parts at a posture.

    Args:
        profile: The robot profile (name, path or loaded), whose ``[body]`` is used.
        description: Its joints (default: loaded from the profile); postures are in its order.

    Raises:
        CDSError: a part names a link frame the URDF does not have.
    """

    def __init__(self, profile: str | RobotProfile | None = None, description: RobotDescription | None = None):
        import pinocchio as pin  # loaded on first use, as the IK's placo is

        self.profile = load_profile(profile)
        self.description = description or load_description(self.profile)
        self.shapes: tuple[BodyShape, ...] = tuple(self.profile.body.values())
        self._pin = pin
        self._model = pin.buildModelFromXML(urdf_text(self.profile))
        self._data = self._model.createData()
        missing = sorted({f for s in self.shapes for f, _ in s.ends if not self._model.existFrame(f)})
        if missing:
            raise CDSError(f"{self.profile.path}: body: the URDF has no link frames {missing}")
        self._frames = {f: self._model.getFrameId(f) for s in self.shapes for f, _ in s.ends}
        # (index in the description, index in Pinocchio's q, in its velocity)
        self._slots: list[tuple[int, int, int]] = []
        for i, name in enumerate(self.description.joint_names):
            if self._model.existJointName(name):
                joint = self._model.joints[self._model.getJointId(name)]
                if joint.nq == 1:
                    self._slots.append((i, joint.idx_q, joint.idx_v))
        self._columns = {i: v for i, _, v in self._slots}
        self._neutral = pin.neutral(self._model)
        self._from_desc = np.array([i for i, _, _ in self._slots], dtype=int)
        self._to_pin = np.array([k for _, k, _ in self._slots], dtype=int)
        self._placed: tuple[np.ndarray, np.ndarray] | None = None  # the last ends(): Pinocchio's q, the offsets
        self._frame_ids = list(self._frames.values())
        slot = {f: k for k, f in enumerate(self._frames)}
        self._end_frames = np.array([slot[f] for s in self.shapes for f, _ in s.ends], dtype=int)
        hands = {name: self._hand_links(arm.hand.joints) for name, arm in self.profile.arms.items()}
        #: The arm whose hand each part is on (a frame of it on the hand's links), or None.
        self._hand_of = [
            next((a for a, links in hands.items() if {f for f, _ in s.ends} & links), None) for s in self.shapes
        ]
        self._end_offsets = np.array([o for s in self.shapes for _, o in s.ends], dtype=float).reshape(-1, 3)

    def _hand_links(self, joints) -> set[str]:
        """The link frames a hand's ``joints`` move, and the one they are mounted on (the hand's own)."""
        model, pin = self._model, self._pin
        ids = {model.getJointId(j) for j in joints if model.existJointName(j)}
        ids |= {model.parents[j] for j in ids}
        return {f.name for f in model.frames if f.type == pin.FrameType.BODY and f.parentJoint in ids}

    def adjacent(self, i: int, j: int) -> bool:
        """True when parts ``i`` and ``j`` are never measured against each other.

        They meet at a joint (:meth:`~cds_service.kinematics.profile.BodyShape.adjacent`: a shared link
        frame, or ``meets``), or both are on one arm's hand (a frame on the links its finger joints move
        or are mounted on: the palm, the phalanges, the forearm that carries it), which closes on itself.
        """
        a, b = self.shapes[i], self.shapes[j]
        return a.adjacent(b) or (self._hand_of[i] is not None and self._hand_of[i] == self._hand_of[j])

    def has_frame(self, name: str) -> bool:
        """True when the profile's URDF has a frame (a link, a joint or an added frame) ``name``."""
        return bool(self._model.existFrame(name))

    @property
    def names(self) -> tuple[str, ...]:
        """The parts' names, in the profile's order."""
        return tuple(s.name for s in self.shapes)

    def capsules(self, q=None) -> list[Capsule]:
        """Every part placed at posture ``q`` [rad] (description order; default the home posture)."""
        ends = self.ends(q)
        return [Capsule(s.name, e[0], e[1], s.radius, s.arm) for s, e in zip(self.shapes, ends, strict=True)]

    def ends(self, q=None) -> np.ndarray:
        """The parts' segment ends at posture ``q`` [m], shape (parts, 2, 3), in the profile's order."""
        pin = self._pin
        q = self.description.home() if q is None else self.description.checked(q)
        pin_q = self._neutral.copy()
        pin_q[self._to_pin] = q[self._from_desc]
        model, data = self._model, self._data
        pin.forwardKinematics(model, data, pin_q)
        placed = np.array([pin.updateFramePlacement(model, data, fid).homogeneous for fid in self._frame_ids])
        R, p = placed[:, :3, :3], placed[:, :3, 3]
        offsets = np.einsum("eij,ej->ei", R[self._end_frames], self._end_offsets)  # (2 parts, 3), in the world
        self._placed = (pin_q, offsets)
        return (offsets + p[self._end_frames]).reshape(-1, 2, 3)

    def end_jacobians(self, joints: Sequence[int], ends: Sequence[tuple[int, int]]) -> np.ndarray:
        """How the ``ends`` (part, 0 or 1) move with ``joints`` (indices into the description) [m/rad], at the last :meth:`ends`' posture.

        Shape (len(ends), 3, len(joints)).
        """
        if self._placed is None:
            raise CDSError("Body.end_jacobians: place the parts with Body.ends(q) first")
        pin, (pin_q, offsets) = self._pin, self._placed
        pin.computeJointJacobians(self._model, self._data, pin_q)
        columns = [self._columns[i] for i in joints]
        frame_jacobians: dict[int, np.ndarray] = {}
        out = np.empty((len(ends), 3, len(columns)))
        for k, (part, e) in enumerate(ends):
            slot = int(self._end_frames[2 * part + e])
            if slot not in frame_jacobians:
                J = pin.getFrameJacobian(self._model, self._data, self._frame_ids[slot], pin.LOCAL_WORLD_ALIGNED)
                frame_jacobians[slot] = J[:, columns]
            J = frame_jacobians[slot]
            x, y, z = offsets[2 * part + e]  # the end's offset r from its frame, in the world
            skew = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
            out[k] = J[:3] - skew @ J[3:]  # the point's velocity: the frame's v + w x r = v - [r]x w
        return out

    def part_at(self, point, q=None, margin: float = 0.0, arm: str | None = None) -> tuple[str, float] | None:
        """The part ``point`` [m] is inside (within its radius plus ``margin``) and how deep [m]; None: no part.

        Parts of ``arm`` are left out: the arm's hand goes to the point, its own links with it.
        When several hold the point, the one it is deepest in.
        """
        p = np.asarray(point, dtype=float)
        best: tuple[str, float] | None = None
        for c in self.capsules(q):
            if arm is not None and c.arm == arm:
                continue
            depth = c.radius + margin - point_segment_distance(p, c.a, c.b)
            if depth > 0.0 and (best is None or depth > best[1]):
                best = (c.name, depth)
        return best

    def nearest_pairs(self, q=None, skip: Sequence[tuple[str, str]] = ()) -> list[tuple[str, str, float]]:
        """Every pair of parts that are measured (:meth:`adjacent`), and the gap between their surfaces [m], nearest first.

        A negative gap is an overlap. ``skip`` leaves out pairs named either way round.
        """
        placed = self.capsules(q)
        skipped = {frozenset(p) for p in skip}
        out = []
        for i, c in enumerate(placed):
            for k, d in enumerate(placed[i + 1 :], start=i + 1):
                if self.adjacent(i, k) or frozenset((c.name, d.name)) in skipped:
                    continue
                out.append((c.name, d.name, segment_distance(c.a, c.b, d.a, d.b) - c.radius - d.radius))
        return sorted(out, key=lambda t: t[2])


class Reach:
    """How far a hand frame surely stays from a point: the length of its chain from the arm's base.

    However the arm's joints (``joints``, description indices) move, frame ``frame`` stays
    within the sum of the chain's link lengths of the origin of the chain's first of them
    (its *base*: the torso's first joint, or the arm's own), plus the travel of the chain's
    sliding joints. A point farther than that from the base is out of reach by at least the
    difference, whatever the limits, the orientation or the avoidance; a nearer one may still
    be (the runtime phase ``blocked`` says so). The base is placed at the current posture (the
    joints before it are not the arm's).

    Raises:
        CDSError: the URDF has no frame ``frame``, or none of ``joints`` moves it.
    """

    def __init__(self, body: Body, frame: str, joints: Sequence[int]):
        model = body._model
        if not model.existFrame(frame):
            raise CDSError(f"{body.profile.path}: the URDF has no frame {frame!r}")
        self.body, self.frame = body, frame
        ours = {model.getJointId(body.description.joint_names[i]) for i in joints}
        ranges = {
            model.getJointId(n): max(abs(lo), abs(hi))
            for n, lo, hi in zip(
                body.description.joint_names, body.description.lower, body.description.upper, strict=True
            )
            if model.existJointName(n)
        }
        fid = model.getFrameId(frame)
        length = float(np.linalg.norm(model.frames[fid].placement.translation))
        base, radius = None, 0.0
        j = model.frames[fid].parentJoint
        while j > 0:  # from the frame towards the root: each joint's origin, and the chain's length from it
            if model.joints[j].shortname().startswith("JointModelP"):
                length += ranges.get(j, 0.0)  # a sliding joint reaches as far as its travel
            if j in ours:
                base, radius = j, length
            length += float(np.linalg.norm(model.jointPlacements[j].translation))
            j = model.parents[j]
        if base is None:
            raise CDSError(f"{body.profile.path}: none of the arm's joints moves frame {frame!r}")
        self._base, self.radius = base, radius

    def centre(self, q=None) -> np.ndarray:
        """The base's origin [m] at posture ``q`` (description order; default home)."""
        body, pin = self.body, self.body._pin
        x = body.description.home() if q is None else body.description.checked(q)
        pin_q = body._neutral.copy()
        pin_q[body._to_pin] = x[body._from_desc]
        pin.forwardKinematics(body._model, body._data, pin_q)
        return body._data.oMi[self._base].translation.copy()

    def short(self, point, q=None) -> float:
        """How far [m] the frame stays from ``point`` at least (0 or less: it may reach it)."""
        return float(np.linalg.norm(np.asarray(point, dtype=float) - self.centre(q))) - self.radius
