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

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import CDSError
from .profile import BodyShape, RobotProfile, Scene, load_profile
from .robot_model import RobotDescription, load_description, urdf_text

__all__ = ["Capsule", "Body", "point_segment_distance", "segment_distance", "below_table", "clear_of"]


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


def segment_distance(a, b, c, d) -> float:
    """Shortest distance [m] between the segments ``a``-``b`` and ``c``-``d`` (either may be a point)."""
    a, b, c, d = (np.asarray(v, dtype=float) for v in (a, b, c, d))
    u, v, w = b - a, d - c, a - c
    uu, vv, uv, uw, vw = u @ u, v @ v, u @ v, u @ w, v @ w
    den = uu * vv - uv * uv
    # The nearest pair on the two infinite lines, clamped to the segments; the ends checked too, so that
    # parallel and degenerate segments (a sphere is one) need no case of their own.
    s = 0.0 if den <= 1e-12 * max(uu * vv, 1e-30) else min(1.0, max(0.0, (uv * vw - vv * uw) / den))
    t = 0.0 if vv == 0.0 else min(1.0, max(0.0, (vw + s * uv) / vv))
    s = 0.0 if uu == 0.0 else min(1.0, max(0.0, (t * uv - uw) / uu))
    best = float(np.linalg.norm(a + s * u - (c + t * v)))
    return min(
        best,
        point_segment_distance(a, c, d),
        point_segment_distance(b, c, d),
        point_segment_distance(c, a, b),
        point_segment_distance(d, a, b),
    )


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
    table); ``extra_m`` [m] is added to each margin (the body moves a little from home while it
    reaches: a client drawing targets it wants taken keeps a few centimetres more).
    """
    p = np.asarray(point, dtype=float)
    body = keep_out.get("body") or {}
    margin = float(body.get("margin_m", 0.0)) + extra_m
    for part in body.get("parts", []):
        if point_segment_distance(p, part["a"], part["b"]) < part["radius"] + margin:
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
        self._slots: list[tuple[int, int]] = []  # (index in the description, index in Pinocchio's q)
        for i, name in enumerate(self.description.joint_names):
            if self._model.existJointName(name):
                joint = self._model.joints[self._model.getJointId(name)]
                if joint.nq == 1:
                    self._slots.append((i, joint.idx_q))

    @property
    def names(self) -> tuple[str, ...]:
        """The parts' names, in the profile's order."""
        return tuple(s.name for s in self.shapes)

    def capsules(self, q=None) -> list[Capsule]:
        """Every part placed at posture ``q`` [rad] (description order; default the home posture)."""
        q = self.description.home() if q is None else self.description.checked(q)
        pin_q = self._pin.neutral(self._model)
        for i, k in self._slots:
            pin_q[k] = q[i]
        self._pin.framesForwardKinematics(self._model, self._data, pin_q)
        out = []
        for s in self.shapes:
            ends = []
            for frame, offset in s.ends:
                pose = self._data.oMf[self._frames[frame]]
                ends.append(pose.rotation @ np.asarray(offset) + pose.translation)
            out.append(Capsule(s.name, ends[0], ends[1], s.radius, s.arm))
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
        """Every pair of parts that do not share a link frame, and the gap between their surfaces [m], nearest first.

        A negative gap is an overlap. ``skip`` leaves out pairs named either way round.
        """
        placed = self.capsules(q)
        frames = {s.name: {f for f, _ in s.ends} for s in self.shapes}
        skipped = {frozenset(p) for p in skip}
        out = []
        for i, c in enumerate(placed):
            for d in placed[i + 1 :]:
                if frames[c.name] & frames[d.name] or frozenset((c.name, d.name)) in skipped:
                    continue
                out.append((c.name, d.name, segment_distance(c.a, c.b, d.a, d.b) - c.radius - d.radius))
        return sorted(out, key=lambda t: t[2])
