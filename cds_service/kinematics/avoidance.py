"""Keeping the reaching arm out of the rest of the body and the table: the IK's linearised distance rows.

The body is the profile's ``[body]`` capsules (:class:`~cds_service.kinematics.body.Body`). Each
tick :meth:`Avoidance.rows` measures, at the posture the QP starts from, the gap between every
capsule of the reaching arm and every part it may meet (the other arm, the trunk, the head, and its
own parts that share no link frame with it), and between the arm's capsules and the table's top
(their ends over its footprint; a segment's lowest point is one of its ends). A gap below the
*trigger* becomes a row of a hard joint-space constraint: the gap's first-order change with the
QP's joints keeps it at or above its margin after the step,

    gap + dgap/dq . (q - q0) >= margin,

(the gradient from the two nearest points' Jacobians along the line between them). From a start
already inside the margin (a measured posture pushed in), the row asks the gap to grow by
``recovery`` a step instead, which the velocity limits allow. Rows of gaps above the trigger are
``0 <= 1``: the QP's answer away from the body and the table is the one without avoidance.

numpy and the Pinocchio model of :class:`Body`; nothing of placo (:class:`~cds_service.kinematics.ik.WholeBodyIK` adds the rows).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .body import Body, nearest_candidates
from .profile import Scene

__all__ = ["Avoidance", "Gaps", "Rows", "LINEARISATION_TOL_M"]


#: How far [m] a step may end inside a margin: the rows are linearised; a step further in is solved again (WholeBodyIK).
LINEARISATION_TOL_M = 5e-4

#: Where along each of the arm's parts its distance to the table is kept (a row each).
_SAMPLES = (0.0, 0.25, 0.5, 0.75, 1.0)

#: Rows per pair of parts: one for each of the candidate nearest points (body.nearest_candidates).
_CANDIDATES = 5


@dataclass(frozen=True, eq=False)
class Rows:
    """One step's rows: ``G q[joints] <= h``; ``wanted`` the gap [m] each row asks for (nan: an inactive row, ``0 <= 1``)."""

    G: np.ndarray
    h: np.ndarray
    wanted: np.ndarray

    @property
    def active(self) -> int:
        """How many rows ask for something."""
        return int(np.isfinite(self.wanted).sum())


@dataclass(frozen=True)
class Gaps:
    """How close a posture comes: the reaching arm's nearest part of the body and the table [m] (inf: none in view)."""

    body: float
    body_pair: tuple[str, str] | None
    table: float
    table_part: str | None


class Avoidance:
    """The rows of the module docstring for one arm of a body.

    Args:
        body: The robot's parts.
        arm: The reaching arm's name in the profile (its parts are the ones kept out).
        joints: The QP's joints, as indices into the body's description: the rows' columns.
        body_margin: Gap [m] kept between the arm's parts and the rest of the body.
        scene: The table (None: no table).
        table_margin: Gap [m] kept between the arm's parts and the table's top.
        trigger: A gap above its margin plus this [m] adds no row (it cannot close in one step).
        recovery: How much [m] a step must widen a gap that starts inside its margin.
        step: How far each of the QP's joints may move in a step [rad] (None: unbounded). A gap is
            asked to widen by at most half of what those steps can widen it: near a joint (an upper
            arm by its shoulder) the velocity limits allow less than ``recovery``.
    """

    def __init__(
        self,
        body: Body,
        arm: str,
        joints: Sequence[int],
        body_margin: float,
        scene: Scene | None = None,
        table_margin: float = 0.0,
        trigger: float = 0.015,
        recovery: float = 0.002,
        step: Sequence[float] | None = None,
    ):
        self.body, self.arm = body, arm
        self.joints = list(joints)
        self._step = None if step is None else np.abs(np.asarray(step, dtype=float))
        if self._step is not None and self._step.shape != (len(self.joints),):
            raise ValueError(f"step: one bound per joint ({len(self.joints)}), got shape {self._step.shape}")
        self.body_margin, self.scene, self.table_margin = float(body_margin), scene, float(table_margin)
        self.trigger, self.recovery = float(trigger), float(recovery)
        shapes = body.shapes
        self.mine = [i for i, s in enumerate(shapes) if s.arm == arm]
        pairs = []
        for i in self.mine:
            for j, s in enumerate(shapes):
                if j == i or body.adjacent(i, j) or (s.arm == arm and j < i):
                    continue
                pairs.append((i, j))
        self.pairs = pairs
        self._radii = [s.radius for s in shapes]
        self._box = None  # the table's box: centre, half extents [m]
        if scene is not None:
            centre = np.array([*scene.table_centre, scene.table_top_z - scene.table_half[2]], dtype=float)
            self._box = (centre, np.asarray(scene.table_half, dtype=float))
        self._along = np.array(_SAMPLES)
        self._mine_radii = np.array([shapes[i].radius for i in self.mine])
        self._sum_radii = [shapes[i].radius + shapes[j].radius for i, j in pairs]
        # The pairs' two parts as index arrays, and their radii summed: the prefilter of _pair_gaps, every pair at once.
        self._first = np.array([i for i, _ in pairs], dtype=int)
        self._second = np.array([j for _, j in pairs], dtype=int)
        self._reach = np.array(self._sum_radii)
        self._lowest = float(self._mine_radii.max()) if self.mine else 0.0  # the arm's widest part [m]
        self.n_rows = _CANDIDATES * len(pairs) + (len(_SAMPLES) * len(self.mine) if scene is not None else 0)
        names = body.names
        self.row_names = [f"{names[i]}/{names[j]}" for i, j in pairs for _ in range(_CANDIDATES)]
        if scene is not None:
            self.row_names += [f"{names[i]}/table" for i in self.mine for _ in _SAMPLES]

    def binding(self, rows: Rows, x, tol: float = 1e-6) -> tuple[str, ...]:
        """The names of the ``rows`` that joint positions ``x`` (the QP's joints) meet, without repeats."""
        hit = np.flatnonzero((rows.G @ np.asarray(x, dtype=float) >= rows.h - tol) & np.isfinite(rows.wanted))
        return tuple(dict.fromkeys(self.row_names[k] for k in hit))

    def gaps(self, q) -> Gaps:
        """The nearest approach at posture ``q`` (description order): to the body (which pair) and to the table."""
        ends = self.body.ends(q)
        names = self.body.names
        best, pair = np.inf, None
        for _, k, _, _, _, gap in self._pair_gaps(ends):
            if gap < best:
                best, pair = gap, (names[self.pairs[k][0]], names[self.pairs[k][1]])
        table, part = np.inf, None
        for i, _, d, _ in self._table_gaps(ends):
            if d < table:
                table, part = d, names[i]
        return Gaps(float(best), pair, float(table), part)

    def _pair_gaps(self, ends: np.ndarray, within: float = np.inf) -> list[tuple[int, int, float, float, float, float]]:
        """(row, pair, s, t, axis distance, surface gap) of each candidate nearest points of the pairs whose gap may be under ``within``.

        The candidates are :func:`~cds_service.kinematics.body.nearest_candidates`' (a row each). A pair is left out when the spheres round its two segments (centred at their middles) are
        farther apart than that: its gap is larger.
        """
        points = ends.tolist()  # plain floats: quicker than numpy's small arrays for the few pairs near
        if np.isfinite(within) and self.pairs:
            span = ends[:, 1] - ends[:, 0]
            middles, halves = 0.5 * (ends[:, 0] + ends[:, 1]), 0.5 * np.sqrt((span * span).sum(axis=1))
            i, j = self._first, self._second
            apart = middles[i] - middles[j]  # (pairs, 3)
            bound = np.sqrt((apart * apart).sum(axis=1)) - halves[i] - halves[j] - self._reach
            # 1e-9 m: the bound's own rounding, so that it never leaves out a pair at the edge
            near = np.flatnonzero(bound < within + 1e-9).tolist()
        else:
            near = range(len(self.pairs))
        out = []
        for k in near:
            i, j = self.pairs[k]
            radii = self._sum_radii[k]
            for c, (s, t, dist) in enumerate(
                nearest_candidates(points[i][0], points[i][1], points[j][0], points[j][1])
            ):
                out.append((_CANDIDATES * k + c, k, s, t, dist, dist - radii))
        return out

    def _table_gaps(self, ends: np.ndarray, within: float | None = None):
        """(part, sample, gap [m], outward normal) for points along each of the arm's parts against the table's box.

        The samples are :data:`_SAMPLES` along each segment; the gap is the point's signed
        distance to the box (negative inside it) less the part's radius. With ``within`` [m], only
        the samples whose gap is under it.
        """
        if self._box is None:
            return
        centre, half = self._box
        mine = ends[self.mine]  # (parts, 2, 3)
        # Every point above the top is at least its height over the top from the box, and a part's
        # lowest point is one of its ends: high enough, no sample is near.
        if within is not None and float(mine[:, :, 2].min()) - self._lowest - (centre[2] + half[2]) >= within:
            return
        points = mine[:, :1] + self._along[None, :, None] * (mine[:, 1:] - mine[:, :1]) - centre  # (parts, samples, 3)
        q = np.abs(points) - half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=2)
        distance = np.where(outside > 0.0, outside, q.max(axis=2)) - self._mine_radii[:, None]
        near = np.ones(distance.shape, dtype=bool) if within is None else distance < within
        for m, k in zip(*np.nonzero(near), strict=True):
            yield self.mine[m], int(k), float(distance[m, k]), _box_normal(points[m, k], half)

    def rows(self, q, wanted: np.ndarray | None = None, recovery: float | None = None) -> Rows:
        """The rows at posture ``q``: the step's ``q_new[joints]`` must satisfy ``G q_new <= h``.

        A row asks for its margin; a gap already inside it must not close, and the nearest of
        a pair's candidates (and a table row) must widen by ``recovery`` (default: the
        avoidance's; 0 for a step that only holds its own where the QP cannot do more); with
        ``wanted`` (a :class:`Rows`' own, for the same step linearised again at a posture nearer
        the answer) it asks for that instead, where that is a number.
        """
        q = np.asarray(q, dtype=float)
        G = np.zeros((self.n_rows, len(self.joints)))
        h = np.ones(self.n_rows)
        asked = np.full(self.n_rows, np.nan)
        ends = self.body.ends(q)
        # (row, gap, margin, what the gap is between: a pair and its nearest points, or an end and the table)
        near: list[tuple[int, float, float, tuple]] = []
        for row, k, s, t, dist, gap in self._pair_gaps(ends, self.body_margin + self.trigger):
            if gap < self.body_margin + self.trigger:
                i, j = self.pairs[k]
                near.append((row, gap, self.body_margin, ("pair", i, j, s, t, dist)))
        base = _CANDIDATES * len(self.pairs)
        for i, k, gap, n in self._table_gaps(ends, self.table_margin + self.trigger):
            if gap < self.table_margin + self.trigger:
                row = base + len(_SAMPLES) * self.mine.index(i) + k
                near.append((row, gap, self.table_margin, ("table", i, _SAMPLES[k], n)))
        if not near:
            return Rows(G, h, asked)
        x0 = q[self.joints]
        recovery = self.recovery if recovery is None else recovery
        deepest: dict[tuple[int, int], float] = {}  # a pair's nearest candidate: the one a recovery widens
        for _, gap, _, what in near:
            if what[0] == "pair":
                deepest[what[1:3]] = min(gap, deepest.get(what[1:3], np.inf))
        for (row, gap, margin, what), g in zip(near, self._gradients(ends, near), strict=True):
            widen = recovery if what[0] == "table" or gap <= deepest[what[1:3]] else 0.0
            if widen > 0.0 and self._step is not None:
                widen = min(widen, 0.5 * float(np.abs(g) @ self._step))
            want = min(margin, gap + widen)
            if wanted is not None and np.isfinite(wanted[row]):
                want = float(wanted[row])
            # gap + g . (x - x0) >= want  <=>  -g . x <= gap - want - g . x0
            G[row] = -g
            h[row] = gap - want - float(g @ x0)
            asked[row] = want
        return Rows(G, h, asked)

    def short(self, rows: Rows, q, tol: float = LINEARISATION_TOL_M) -> bool:
        """True when posture ``q`` leaves a gap of ``rows`` more than ``tol`` [m] under what that row asked (the linearisation's error)."""
        asked = rows.wanted
        finite = np.isfinite(asked)
        if not finite.any():
            return False
        gaps = self.row_gaps(q, within=float(asked[finite].max()))
        return bool(np.any(finite & (gaps < asked - tol)))

    def row_gaps(self, q, within: float = np.inf) -> np.ndarray:
        """Every row's gap at posture ``q`` [m]; with ``within`` [m], inf for the rows whose gap is surely not under it."""
        ends = self.body.ends(q)
        out = np.full(self.n_rows, np.inf)
        for row, _, _, _, _, gap in self._pair_gaps(ends, within):
            out[row] = gap
        base = _CANDIDATES * len(self.pairs)
        for i, k, gap, _ in self._table_gaps(ends, None if np.isinf(within) else within):
            out[base + len(_SAMPLES) * self.mine.index(i) + k] = gap
        return out

    def _gradients(self, ends: np.ndarray, near: list) -> list[np.ndarray]:
        """Each near row's gap gradient over the QP's joints, from its nearest points' Jacobians."""
        wanted: list[tuple[int, int]] = []
        for _, _, _, what in near:
            wanted += [(what[1], 0), (what[1], 1)] + ([] if what[0] == "table" else [(what[2], 0), (what[2], 1)])
        slots = {end: k for k, end in enumerate(dict.fromkeys(wanted))}
        J = self.body.end_jacobians(self.joints, list(slots))
        out = []
        for _, _, _, what in near:
            if what[0] == "table":  # the sample point moves away from the box along its normal
                _, i, s, n = what
                out.append(n @ ((1.0 - s) * J[slots[(i, 0)]] + s * J[slots[(i, 1)]]))
                continue
            _, i, j, s, t, dist = what
            pa = (1.0 - s) * ends[i, 0] + s * ends[i, 1]
            pb = (1.0 - t) * ends[j, 0] + t * ends[j, 1]
            n = pa - pb
            if dist < 1e-9:  # the axes meet: push apart along the line between the segments' middles
                n = ends[i].mean(axis=0) - ends[j].mean(axis=0)
            n = n / max(float(np.linalg.norm(n)), 1e-12)
            Ja = (1.0 - s) * J[slots[(i, 0)]] + s * J[slots[(i, 1)]]
            Jb = (1.0 - t) * J[slots[(j, 0)]] + t * J[slots[(j, 1)]]
            out.append(n @ (Ja - Jb))
        return out


def _box_normal(p: np.ndarray, half: np.ndarray) -> np.ndarray:
    """The outward normal of the box of half-extents ``half`` (centred at 0) nearest point ``p``: from it, or of the nearest face."""
    q = np.abs(p) - half
    if np.any(q > 0.0):
        out = np.maximum(q, 0.0) * np.sign(p)
        return out / np.linalg.norm(out)
    n = np.zeros(3)
    k = int(np.argmax(q))
    n[k] = 1.0 if p[k] >= 0.0 else -1.0
    return n
