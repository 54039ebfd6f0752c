"""Whole-body (torso-inclusive) QP inverse kinematics with placo.

:class:`WholeBodyIK` holds the one stateful placo solver. Each :meth:`~WholeBodyIK.tick`
takes the CDS outputs for the hand (desired position from the master, desired
orientation from the orientation slave) and returns a joint position command for
every movable joint of the robot:

- The QP runs over the joints the robot's profile says move the controlled hand
  (:attr:`~cds_service.kinematics.profile.ArmProfile.joints`: for the iCub, torso (3)
  and that arm (7)). Tasks: hand position (weight ``position_weight``, the high one),
  hand orientation (soft), posture regularisation towards the home posture (tiny).
  Hard constraints: joint position limits, joint velocity limits over ``dt``, the
  profile's extra constraints as joint-space half-spaces (the iCub's shoulder tendons),
  and (``avoid``) the arm kept out of the rest of the body and the table: each tick's
  linearised gaps between the profile's ``[body]`` capsules, as joint-space half-spaces
  too (:mod:`~cds_service.kinematics.avoidance`).
- Joints that cannot move that hand (the other arm, the neck, every finger) are left
  out of the QP and driven straight to the home posture, rate-limited and clipped; the
  fingers are the caller's (the control tick maps the finger slave's motors to them
  through the profile's hand map). Inside the QP they would decouple from the rest and
  get the same answer, at several times the cost. placo loads only the chain that
  carries the hand frames (:func:`~cds_service.kinematics.robot_model.chain_urdf_text`),
  so its forward kinematics, Jacobians and QP are those of 10 joints, not 60.
- Every command passes a final guard: finite, inside the position limits, and no
  joint moves more than its velocity limit x dt from the previous command. A QP
  failure holds the previous command and says so in the status; the loop never
  sees an exception or a NaN from here.

placo and pinocchio are imported by this module only (not by ``cds_service.kinematics``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._numeric import all_finite
from ..cds.rotations import log_so3
from ..errors import ParameterError
from .avoidance import Avoidance, Rows
from .body import Body
from .goal import HandGoal, IKSettings, IKStatus
from .profile import JointHalfSpaces, RobotProfile, load_profile
from .robot_model import RobotDescription, chain_urdf_text, load_description, resolved_urdf_file

try:
    import placo
except ImportError as exc:  # pragma: no cover - depends on the installed extras
    raise ImportError("the IK needs placo: pip install 'cds_service[robot]'") from exc

__all__ = ["IKSettings", "IKStatus", "WholeBodyIK", "load_placo_robot", "nominal_posture"]


def load_placo_robot(profile=None, description: RobotDescription | None = None, frames=None):
    """The profile's robot as a ``placo.RobotWrapper``, with the URDF's limits enforced exactly.

    With ``frames`` (link names), only the kinematic chain that carries them is loaded
    (:func:`~cds_service.kinematics.robot_model.chain_urdf_text`): what the IK of one
    hand needs. placo reads a joint whose lower and upper limits are equal (the iCub's
    ``middle_0``: the middle finger has no spread) as unbounded; its limits are set back here.
    The velocity limits are the description's (a profile's ``[velocity_limits]`` replace the
    URDF's placeholders): the QP plans no step that the rate limit after it would cut.
    """
    prof = load_profile(profile)
    description = load_description(prof) if description is None else description
    if frames is None:
        robot = placo.RobotWrapper(str(resolved_urdf_file(prof)), placo.Flags.ignore_collisions)
    else:
        robot = placo.RobotWrapper(str(prof.urdf.parent), placo.Flags.ignore_collisions, chain_urdf_text(frames, prof))
    present = set(robot.joint_names())
    limits = zip(description.joint_names, description.lower, description.upper, description.velocity, strict=True)
    for name, lo, hi, velocity in limits:
        if name not in present:
            continue
        if lo == hi:
            robot.set_joint_limits(name, float(lo), float(hi))
        robot.set_velocity_limit(name, float(velocity))
    return robot


def nominal_posture(description: RobotDescription) -> np.ndarray:
    """The robot's home posture (its profile's ``[home]``), inside all limits."""
    return description.home()


@dataclass
class _HalfSpaces:
    spec: JointHalfSpaces
    task: Any  # placo's half-spaces constraint
    idx: np.ndarray  # its joints in the description
    recovery: float  # how much [rad] a step reduces a violation


@dataclass
class _Tasks:
    frame: str
    position: Any  # placo's position task
    orientation: Any  # placo's orientation task


class WholeBodyIK:
    """Torso-inclusive IK for one hand of the profile's robot (see the module docstring).

    Args:
        settings: Weights, period and side; defaults to :class:`IKSettings`.
        profile: The robot profile (a shipped name, a path, or a loaded one; default: the iCub).
        q0: Initial joint positions [rad], canonical order, shape (n,) (default: the home posture).

    Raises:
        ProfileError: the settings' side is not an arm of the profile.
    """

    def __init__(self, settings: IKSettings | None = None, profile: str | Path | RobotProfile | None = None, q0=None):
        self.settings = IKSettings() if settings is None else settings
        self.profile = load_profile(profile)
        self.arm = self.profile.arm(self.settings.side)
        self.description = load_description(self.profile)
        self.nominal = nominal_posture(self.description)
        self._frames = dict(self.arm.frames)
        axes = self.arm.orientation_axes
        #: The hand frame's axes the orientation error is measured about (None: all, the whole rotation).
        self._kept_axes = None if axes == "xyz" else ["xyz".index(a) for a in axes]
        # The chain root -> torso -> this arm -> hand frames: all the QP moves or looks at.
        self._robot = load_placo_robot(self.profile, self.description, frames=self._frames.values())
        self._names = self.description.joint_names
        self._qp_idx = self.description.groups(self.arm)["qp"]
        self._qp_offsets = np.array([self._robot.get_joint_offset(self._names[i]) for i in self._qp_idx])
        self._step = self.description.velocity * self.settings.dt
        self._frame_names = set(self._robot.frame_names())
        self.avoidance = self._make_avoidance()
        self._last_target: tuple[np.ndarray, np.ndarray | None] | None = None
        self._solver = self._make_solver()
        self._tasks: _Tasks | None = None
        self._free_target = self.nominal.copy()
        self._orientation_on = True
        self._stale = False  # robot state written, kinematics not updated yet
        self._unwritten = False  # the last command not written to the robot yet
        self._reset_to: np.ndarray | None = None  # the start the robot stands at (see _start_at), None: moved since
        self.reset(self.nominal if q0 is None else q0)

    # -- setup -------------------------------------------------------------------------------------
    def _make_solver(self):
        solver = placo.KinematicsSolver(self._robot)
        solver.mask_fbase(True)
        solver.enable_joint_limits(True)
        solver.enable_velocity_limits(True)
        solver.dt = self.settings.dt
        self._constraints = [self._half_spaces(solver, c) for c in self.arm.constraints]
        self._keep_out = None
        if self.avoidance is not None:
            n = self.avoidance.n_rows
            self._keep_out = solver.add_joint_space_half_spaces_constraint(
                np.zeros((n, self._robot.model.nq)), np.ones(n)
            )
            self._keep_out.configure("keep_out", "hard")
        self._keep_out_on = False  # rows written at the last tick
        # The step within v_max dt of a second posture (HandGoal.limit_from): x <= ref + step, -x <= step - ref.
        n = len(self._qp_idx)
        G = np.zeros((2 * n, self._robot.model.nq))
        G[np.arange(n), self._qp_offsets] = 1.0
        G[n + np.arange(n), self._qp_offsets] = -1.0
        self._near = solver.add_joint_space_half_spaces_constraint(G, np.full(2 * n, 1e9))
        self._near.configure("limit_from", "hard")
        self._limit_from: np.ndarray | None = None
        posture = solver.add_joints_task()
        posture.set_joints({self._names[i]: float(self.nominal[i]) for i in self._qp_idx})
        posture.configure("posture", "soft", self.settings.posture_weight)
        solver.add_regularization_task(1e-6)
        return solver

    def _make_avoidance(self) -> Avoidance | None:
        """The rows that keep the arm out of the body and the table (None: avoidance off, or no ``[body]``)."""
        s = self.settings
        if not (s.avoid and self.profile.body):
            return None
        body = Body(self.profile, self.description)
        scene = self.profile.scene if s.table else None
        idx = self._qp_idx
        return Avoidance(body, self.arm.name, idx.tolist(), s.body_margin, scene, s.table_margin, step=self._step[idx])

    def _half_spaces(self, solver, c: JointHalfSpaces) -> _HalfSpaces:
        """The profile's constraint ``G q <= h`` as a hard constraint of the QP."""
        G = np.zeros((c.G.shape[0], self._robot.model.nq))
        G[:, self._robot_offsets(c.joints)] = c.G
        task = solver.add_joint_space_half_spaces_constraint(G, c.h.copy())
        task.configure(c.name, "hard")
        idx = self.description.index(c.joints)
        # From a start that breaks the constraint (a measured state), each step must reduce the
        # violation by this much [rad] instead of removing it at once (which the velocity limits forbid).
        recovery = 0.25 * float(np.min(self._step[idx]))
        return _HalfSpaces(c, task, idx, recovery)

    def _robot_offsets(self, names) -> np.ndarray:
        return np.array([self._robot.get_joint_offset(n) for n in names])

    def _ensure_tasks(self, frame: str) -> _Tasks:
        if self._tasks is not None and self._tasks.frame == frame:
            return self._tasks
        if self._tasks is not None:
            self._solver.remove_task(self._tasks.position)
            self._solver.remove_task(self._tasks.orientation)
        self._fresh()
        T = self._robot.get_T_world_frame(frame)
        position = self._solver.add_position_task(frame, T[:3, 3].copy())
        position.configure(f"{frame}_position", "soft", self.settings.position_weight)
        orientation = self._solver.add_orientation_task(frame, T[:3, :3].copy())
        orientation.configure(f"{frame}_orientation", "soft", self.settings.orientation_weight)
        if self.arm.orientation_axes != "xyz":  # an arm that cannot take every orientation: the turns it can make
            orientation.mask.set_axises(self.arm.orientation_axes, "local")
        self._tasks = _Tasks(frame, position, orientation)
        self._orientation_on = True
        return self._tasks

    # -- state -------------------------------------------------------------------------------------
    def constraint_recovery(self, name: str) -> float:
        """How much [rad] each tick reduces a broken constraint ``name`` of the profile (a start outside it)."""
        for c in self._constraints:
            if c.spec.name == name:
                return c.recovery
        raise ParameterError(f"no constraint {name!r}; the arm's: {[c.spec.name for c in self._constraints]}")

    @property
    def q(self) -> np.ndarray:
        """The last command (joint positions [rad], canonical order)."""
        return self._q.copy()

    def reset(self, q) -> None:
        """Start from joint positions ``q`` [rad] (for example the measured state); clipped into the limits.

        Raises:
            ShapeError: ``q`` has the wrong length.
            ParameterError: ``q`` holds NaN or inf.
        """
        self._q = self.description.checked(q)
        self._write(self._q)
        self._reset_to = None

    def _write(self, q: np.ndarray, update: bool = True) -> None:
        """Set the robot's joints; ``update=False`` defers the forward kinematics to :meth:`_fresh`."""
        state = self._robot.state.q
        state[self._qp_offsets] = q[self._qp_idx]
        self._robot.state.q = state
        self._unwritten = False
        self._stale = not update
        if update:
            self._robot.update_kinematics()

    def _fresh(self) -> None:
        """Bring the robot up to date with the last command (deferred after a solve) and its kinematics."""
        if self._unwritten:
            self._write(self._q, update=False)
        if self._stale:
            self._robot.update_kinematics()
            self._stale = False

    def frame_pose(self, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """Position [m] and rotation matrix of ``frame`` in the world at the current command."""
        self._fresh()
        T = self._robot.get_T_world_frame(frame)
        return T[:3, 3].copy(), T[:3, :3].copy()

    def frame_position(self, frame: str) -> np.ndarray:
        """Position [m] of ``frame`` in the world at the current command (:meth:`frame_pose` without the rotation)."""
        self._fresh()
        return self._robot.get_T_world_frame(frame)[:3, 3].copy()

    def frame_name(self, kind: str) -> str:
        """Frame of the controlled hand by kind: ``palm``, ``power`` or ``pinch`` (the profile's links)."""
        if kind not in self._frames:
            raise ParameterError(f"unknown frame kind {kind!r}; choose one of {list(self._frames)}")
        return self._frames[kind]

    # -- as a function of the start ----------------------------------------------------------------
    def pose(self, q, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics: the world position [m] and rotation of ``frame`` at joint positions ``q``."""
        self._start_at(q)
        return self.frame_pose(frame)

    def solve(self, q_start, goal: HandGoal) -> tuple[np.ndarray, IKStatus]:
        """One control step from ``q_start`` towards ``goal``: (joint command [rad], status).

        The answer depends on ``q_start`` and ``goal`` and on the solver's warm start (the
        tasks it keeps between steps; a new :class:`WholeBodyIK` has none).
        """
        self._start_at(q_start)
        self._limit_from = goal.limit_from
        try:
            return self.tick(goal.position, goal.rotation, goal.frame)
        finally:
            self._limit_from = None

    def _start_at(self, q) -> None:
        """:meth:`reset` to ``q``, unless the robot stands there already since the last reset.

        Only the QP's joints are written to the solver's robot: a start that differs from the
        last reset in the other joints only (the fingers the tick sets) keeps its kinematics.
        """
        q = np.asarray(q, dtype=float)
        last = self._reset_to
        if last is not None and np.array_equal(q, last):
            return
        if last is not None and np.array_equal(q[self._qp_idx], last[self._qp_idx]):
            self._q = self.description.checked(q)
        else:
            self.reset(q)
        self._reset_to = q.copy()

    # -- one tick ----------------------------------------------------------------------------------
    def tick(self, position, rotation=None, frame: str = "palm") -> tuple[np.ndarray, IKStatus]:
        """One control step towards the targets; returns (joint command [rad], status).

        The joints outside the QP (the fingers among them) go towards the home posture: the
        caller sets the fingers it wants (:class:`~cds_service.kinematics.profile.HandMap`).

        Args:
            position: Desired position of the frame in the world [m], shape (3,).
            rotation: Desired orientation (3x3 rotation matrix), or None to leave orientation free.
            frame: Frame kind of the controlled hand (``palm``, ``power``, ``pinch``) or a frame name.

        Bad targets (wrong shape, NaN) are not applied: the previous command is held and the
        status says why.
        """
        name = self._frames.get(frame, frame)
        if name not in self._frame_names:
            return self.q, self._status(
                False, self._frames["palm"], f"unknown frame {frame!r}; hand frames: {list(self._frames)}"
            )
        try:
            p = np.asarray(position, dtype=float).reshape(3)
            R = None if rotation is None else np.asarray(rotation, dtype=float).reshape(3, 3)
            bad = [k for k, v in (("position", p), ("rotation", R)) if v is not None and not all_finite(v)]
            if bad:
                raise ValueError(f"{', '.join(bad)} hold NaN or inf")
            tasks = self._ensure_tasks(name)
        except (ValueError, TypeError, RuntimeError) as exc:
            return self.q, self._status(False, name, f"target rejected: {exc}")
        self._last_target = (p, R)
        tasks.position.target_world = p
        if R is not None:
            tasks.orientation.R_world_frame = R
        if (R is not None) != self._orientation_on:
            self._orientation_on = R is not None
            weight = self.settings.orientation_weight if self._orientation_on else 0.0
            tasks.orientation.configure(f"{name}_orientation", "soft", weight)
        q_prev = self._q
        message = ""
        for c in self._constraints:
            c.task.b = np.maximum(c.spec.h, c.spec.G @ q_prev[c.idx] - c.recovery)
        rows = self._keep_out_rows(q_prev)
        self._fresh()  # the QP linearises at the robot's current kinematics
        ok, q_cmd, rows, message = self._solve_from(q_prev, rows)
        held = self._held(rows, q_cmd)
        if ok and rows is not None and self._limit_from is not None and self._again(q_prev, q_cmd, rows, held):
            # Held back, or the loop's filter would clip the answer joint by joint into a posture inside a
            # margin: the step again within the filter's reach of the last command too.
            start, near = self._limit_near(q_prev)
            rows_near = self._keep_out_rows(near)
            self._write(start)
            again = self._solve_from(start, rows_near)
            self._near.b = np.full(2 * self._qp_idx.size, 1e9)
            if again[0]:
                ok, q_cmd, rows, message = again
                held = self._held(rows, q_cmd)
        self._q = q_cmd
        self._reset_to = None
        # Written to the robot when something asks for it: the next tick usually starts from a measured state.
        self._unwritten = self._stale = True
        return q_cmd.copy(), self._status(ok, name, message, held)

    def _solve_from(self, q_prev: np.ndarray, rows: Rows | None) -> tuple[bool, np.ndarray, Rows | None, str]:
        """One step from ``q_prev`` (written to the robot) with ``rows``: (solved, the command, its rows, why not)."""
        q_new = self._free_target.copy()  # the joints outside the QP go straight to their targets
        ok, solved, message = self._solve()
        if not ok and rows is not None:  # inside the margins, the velocity limits may not allow the recovery
            rows = self._keep_out_rows(q_prev, recovery=0.0)
            self._write(q_prev)
            ok, solved, message = self._solve()
        q_new[self._qp_idx] = solved if ok else q_prev[self._qp_idx]
        q_cmd = self._guard(q_prev, q_new)
        if ok and rows is not None:
            q_cmd, rows = self._closer(q_prev, q_cmd, rows)
        return ok, q_cmd, rows, message

    def _held(self, rows: Rows | None, q_cmd: np.ndarray) -> tuple[str, ...]:
        """The names of the rows ``q_cmd`` meets (the pairs that held the step back)."""
        return () if rows is None or self.avoidance is None else self.avoidance.binding(rows, q_cmd[self._qp_idx])

    def _again(self, q_prev: np.ndarray, q_cmd: np.ndarray, rows: Rows, held: tuple[str, ...]) -> bool:
        """Whether the step is solved again within ``v_max dt`` of :attr:`_limit_from` (the loop's last command) too.

        When the rows held it back (and a step meets both postures), or when the loop's safety
        filter, clipping ``q_cmd`` joint by joint to that reach, would leave a gap the rows ask
        for short of it. Otherwise the filter's clipping, if any, keeps the margins: nothing changes.
        """
        idx, step = self._qp_idx, self._step
        ref = np.asarray(self._limit_from, dtype=float)
        if held and not self._lagging(q_prev):
            return True
        if not np.any(np.abs(q_cmd[idx] - ref[idx]) > step[idx]) or self.avoidance is None:
            return False  # the filter lets it through as it is
        return self.avoidance.short(rows, self._arm_at(q_prev, self.description.limited(q_cmd, (ref, step))))

    def _lagging(self, q_prev: np.ndarray) -> bool:
        """True when ``q_prev`` is more than two steps from :attr:`_limit_from` in a joint of the QP: no step meets both."""
        idx = self._qp_idx
        return bool(
            np.any(np.abs(np.asarray(self._limit_from, dtype=float)[idx] - q_prev[idx]) > 2.0 * self._step[idx])
        )

    def _arm_at(self, q_prev: np.ndarray, q: np.ndarray) -> np.ndarray:
        """``q_prev`` with the QP's joints of ``q``: a step's answer as its rows see it (the other joints where it starts)."""
        out = q_prev.copy()
        out[self._qp_idx] = q[self._qp_idx]
        return out

    def _solve(self) -> tuple[bool, np.ndarray | None, str]:
        """One QP solve: (solved, the QP joints' answer, why not)."""
        try:
            self._solver.solve(True)
        except RuntimeError as exc:
            return False, None, f"QP failed ({exc}): holding"
        solved = self._robot.state.q[self._qp_offsets]
        if not all_finite(solved):
            return False, None, "QP returned NaN: holding"
        return True, solved, ""

    def _limit_near(self, q_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bound the step to ``v_max dt`` of :attr:`_limit_from` too: (where the step starts, where its rows are taken).

        Where the start's bound and that one meet, both bound the step and the rows are taken
        at :attr:`_limit_from`'s posture (its gaps are the ones the loop's filter holds the
        answer to); where they do not (a measured posture lagging the last command by more
        than two steps), the step starts from there instead.
        """
        step = self._step[self._qp_idx]
        near = self._arm_at(q_prev, np.asarray(self._limit_from, dtype=float))
        if self._lagging(q_prev):  # no step meets both: step from the last command
            return near, near
        x = near[self._qp_idx]
        self._near.b = np.concatenate([x + step, step - x])
        return q_prev, near

    def _keep_out_rows(
        self, q_lin: np.ndarray, wanted: np.ndarray | None = None, recovery: float | None = None
    ) -> Rows | None:
        """Write this tick's avoidance rows, linearised at ``q_lin``; returns them (None: none near)."""
        if self.avoidance is None or self._keep_out is None:
            return None
        rows = self.avoidance.rows(q_lin, wanted, recovery)
        active = rows.active
        if not active and not self._keep_out_on:
            return None  # the rows are 0 <= 1 already
        # Only the rows that ask for something go to the QP (the others are 0 <= 1): one such row at least.
        asking = np.flatnonzero(np.isfinite(rows.wanted))[: max(active, 1)]
        A = np.zeros((max(active, 1), self._robot.model.nq))
        b = np.ones(A.shape[0])
        if active:
            A[:, self._qp_offsets] = rows.G[asking]
            b = rows.h[asking].copy()
        self._keep_out.A = A
        self._keep_out.b = b
        self._keep_out_on = active > 0
        return rows if active else None

    def _closer(self, q_prev: np.ndarray, q_cmd: np.ndarray, rows: Rows) -> tuple[np.ndarray, Rows]:
        """The step again, its rows linearised at its answer, while that answer is short of a gap they asked for.

        A fast joint swings a part far enough in one tick for the first-order rows to be off by
        millimetres; each pass (at most two) takes the rows from nearer the answer, asking the same gaps.
        """
        av = self.avoidance
        for _ in range(2):
            reached = self._arm_at(q_prev, q_cmd)
            if av is None or not av.short(rows, reached):
                break
            again = self._keep_out_rows(reached, rows.wanted)
            if again is None:
                break
            self._write(q_prev)  # the QP steps from the start again
            ok, solved, _ = self._solve()
            if not ok:
                break
            q_new = q_cmd.copy()
            q_new[self._qp_idx] = solved
            q_cmd, rows = self._guard(q_prev, q_new), again
        return q_cmd, rows

    def _guard(self, q_prev: np.ndarray, q_new: np.ndarray) -> np.ndarray:
        """Rate-limit to v_max * dt from the previous command, then clip into the position limits."""
        return self.description.limited(q_new, (q_prev, self._step))

    def _status(self, ok: bool, frame: str, message: str, keeping_out: tuple[str, ...] = ()) -> IKStatus:
        """The step's errors against the last accepted target (0 before the first one)."""
        if self._last_target is None:
            return IKStatus(ok, frame, message, keeping_out=keeping_out)
        self._fresh()  # the forward kinematics of the command just made
        return IKStatus(ok, frame, message, *self._errors(frame, *self._last_target), keeping_out=keeping_out)

    def _errors(self, frame: str, p: np.ndarray, R: np.ndarray | None) -> tuple[float, float]:
        T = self._robot.get_T_world_frame(frame)
        d = T[:3, 3] - p
        ori_err = 0.0
        if R is not None and self._kept_axes is not None:  # the turns the arm can make, in the hand's own frame
            ori_err = float(np.linalg.norm(log_so3(T[:3, :3].T @ R)[self._kept_axes]))
        elif R is not None:
            cos = (float((T[:3, :3] * R).sum()) - 1.0) / 2.0
            ori_err = math.acos(max(-1.0, min(1.0, cos)))
        return math.sqrt(float(d @ d)), ori_err
