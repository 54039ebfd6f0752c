"""The tick as a function: ``step(setup, ik, state, inputs, now) -> (state, output)``.

Per tick:

1. the latest measured joint state gives the hand frame by forward kinematics
   (the master state is closed on the real hand);
2. the targets and grasps accepted since the tick before (``inputs``) are applied, as a
   perturbation of the running CDS (alpha and beta predicted from the hand speed so
   far), with no re-planning; then the CDS of the active grasp takes one step
   (Algorithm 1);
3. the whole-body IK turns the desired hand position and orientation into joint
   positions, and the robot profile's hand map turns the finger motors into the finger
   joints;
4. a last filter makes every command finite, inside the position limits and within
   velocity limit x dt of the previous command.

The grasp models live in a *task frame* (the frame the demonstrations were recorded
in), rotated by ``task_frame_yaw_deg`` about the world's z axis; targets and commands
are in the world frame and converted here (``p_world_target``, ``R_world_task``).

A step reads nothing but its arguments: the clocks (``now``, ``unix_now``) and the last
compute time are inputs, and the IK is two functions of the measured start, its forward
kinematics (``pose``) and one step towards the hand's goal (``solve``; it may keep a warm
start inside). It never raises: a failure inside a tick is a *fault*, the tick commands the
held posture, the reach is dropped, and the output's error record says why.

A tick run again with messages that came after it (``recomputed``) or before its time
(``advanced``) is given the command it follows as ``state.stream_ref``: its command
stays within velocity limit x dt of the command before the tick, and within velocity
limit x (the time since) of that one, so the published stream never asks for more than
the velocity limits.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from ..._numeric import all_finite
from ...errors import CDSError
from ...kinematics.goal import HandGoal
from ...kinematics.robot_model import RobotDescription
from ..protocol import JointState, excerpt
from .intake import error_record
from .state import GraspIn, Input, LoopSetup, LoopState, TargetIn, Teleop, TeleopIn, TickOutput, without_reach
from .status import status_record

__all__ = ["HandIK", "step"]


class HandIK(Protocol):
    """What the loop needs of an IK (:class:`~cds_service.kinematics.ik.WholeBodyIK` is one).

    Two functions of the start: ``pose(q, frame)``, the forward kinematics, and
    ``solve(q_start, goal)``, one step towards a :class:`~cds_service.kinematics.goal.HandGoal`
    returning the joint positions and a status with ``ok``, ``position_error``,
    ``orientation_error`` and ``message``. An IK may keep a warm start between steps.
    """

    description: RobotDescription

    def frame_name(self, kind: str) -> str:
        """The frame a hand of ``kind`` ("palm", "power" or "pinch") is controlled by."""
        ...

    def pose(self, q, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """World position [m] and rotation of ``frame`` at joint positions ``q`` [rad] (canonical order)."""
        ...

    def solve(self, q_start, goal: HandGoal) -> tuple[np.ndarray, Any]:
        """One step from ``q_start`` towards ``goal``: (q, status)."""
        ...


def step(
    setup: LoopSetup,
    ik: HandIK,
    s: LoopState,
    inputs: Sequence[Input],
    now: float,
    *,
    unix_now: float,
    compute_ms: float = 0.0,
    recomputed: bool = False,
    advanced: bool = False,
) -> tuple[LoopState, TickOutput]:
    """One tick on state ``s`` at ``now`` [s, monotonic], with ``inputs`` applied first; ``(state after, output)``.

    ``unix_now`` is Unix time (the error records' ``unix_time``), ``compute_ms`` the last
    tick's compute time (the status reports it); ``recomputed`` and ``advanced`` mark the
    tick in its status (see the module docstring). Never raises.
    """
    try:
        return _tick(setup, ik, s, inputs, now, unix_now, compute_ms, recomputed, advanced)
    except Exception as exc:  # noqa: BLE001 - whatever fails in a tick, the robot gets a safe command
        return _fault(setup, s, now, unix_now, compute_ms, exc)


def _joints(s: LoopState) -> JointState:
    """The state's latest joint state (a tick that has none raises: a fault, never a crash)."""
    if s.robot is None:
        raise CDSError("no joint state yet")
    return s.robot


def is_fresh(setup: LoopSetup, s: LoopState, now: float) -> bool:
    """True while the latest joint state is younger than the watchdog's timeout."""
    return s.robot is not None and now - s.robot_arrival <= setup.config.service.watchdog_timeout_s


def _tick(setup, ik, s, inputs, now, unix_now, compute_ms, recomputed, advanced) -> tuple[LoopState, TickOutput]:
    inputs = (*s.pending, *inputs)
    if s.robot is None:  # the inputs wait for a joint state
        s = s.replace(tick_count=s.tick_count + 1, phase="waiting", pending=_latest_of_each(inputs))
        return s, TickOutput(None, -1, status_record(s, compute_ms))
    if not is_fresh(setup, s, now):  # the watchdog: hold; the inputs wait for a fresh joint state
        resume = s.phase if s.phase != "holding" else s.resume_phase
        hold = _held(setup, s)
        s = s.replace(
            tick_count=s.tick_count + 1, resume_phase=resume, phase="holding", pending=_latest_of_each(inputs)
        )
        s = s.with_command(hold, now)
        return s, TickOutput(np.array(hold), _joints(s).seq, status_record(s, compute_ms))
    phase = s.resume_phase if s.phase == "holding" else s.phase
    s = s.replace(tick_count=s.tick_count + 1, phase="idle" if phase == "waiting" else phase, pending=())
    q_start = _measured_start(setup, s)
    s, applied, error = _apply_inputs(setup, ik, s, inputs, q_start, unix_now)
    q, s = _command(setup, ik, s, q_start)
    q = _safe(setup, s, q, now)
    s = s.with_command(q, now)
    status = status_record(s, compute_ms, recomputed, advanced)
    return s, TickOutput(np.array(q), _joints(s).seq, status, applied, recomputed, advanced, error)


def _latest_of_each(inputs: Sequence[Input]) -> tuple[Input, ...]:
    """The last input of each kind, in their order: all that a tick applies of them (see :func:`_apply_inputs`).

    What waits for a joint state is kept so, not whole: a service with no robot for hours,
    sent a target every second, keeps one target, not thousands (measured: 0.2 KB a message).
    """
    last = {type(i): n for n, i in enumerate(inputs)}
    return tuple(i for n, i in enumerate(inputs) if last[type(i)] == n)


def _apply_inputs(setup, ik, s: LoopState, inputs: Sequence[Input], q_start, unix_now: float):
    """``s`` with the latest target and grasp of ``inputs`` applied: (state, applied, error record or None)."""
    target = next((i for i in reversed(inputs) if isinstance(i, TargetIn)), None)
    grasp = next((i for i in reversed(inputs) if isinstance(i, GraspIn)), None)
    last = [i for i in inputs if isinstance(i, TargetIn | TeleopIn)]
    if last and isinstance(last[-1], TeleopIn):  # teleoperation after any target: the operator's hand
        s, _, error = _apply_inputs(setup, ik, s, [i for i in inputs if isinstance(i, GraspIn)], q_start, unix_now)
        return _apply_teleop(setup, ik, s, last[-1], q_start), True, error
    if target is None and grasp is None:
        return s, False, None
    try:
        s, changed = _apply(setup, ik, s, target, grasp, q_start)
        if target is not None and s.teleop is not None:  # a target ends teleoperation: the CDS takes over
            s = s.replace(teleop=None)
    except CDSError as exc:  # a perturbation the controller refused (should not happen after validation)
        key = setup.keys.target if target is not None else setup.keys.grasp
        record = error_record(key, f"could not apply: {exc}", None, s.time, unix_now)
        return s.replace(rejected=s.rejected + 1), True, record
    return s, changed, None


def _apply(setup, ik, s: LoopState, target: TargetIn | None, grasp: GraspIn | None, q_start: np.ndarray):
    """``s`` with a grasp and/or target applied; also True when something changed.

    False: the same target again, with only the object moved.
    """
    ctrl = copy.copy(s.controller)
    target_seq, grasp_seq = s.applied_seqs
    if grasp is not None:
        grasp_seq = grasp.seq
        if s.phase == "reaching":
            ctrl.set_grasp(grasp.grasp)
        else:
            ctrl.grasp = grasp.grasp
        if s.phase == "converged":  # the next tick judges convergence afresh, on the new grasp
            s = s.replace(phase="reaching")
    if target is None:
        return s.replace(controller=ctrl, applied_seqs=(target_seq, grasp_seq)), True
    s = s.replace(controller=ctrl, applied_seqs=(target.seq, grasp_seq), target_world=target.position)
    R_world_task = setup.R_world_task
    R_task_world = R_world_task.T
    if target.hold:
        _, R_task_hand = _hand_task(setup, ik, q_start, setup.frame_kind(ctrl.grasp))
        held = s.last_command if s.last_command is not None else q_start
        carry = (R_task_world @ target.position, R_task_hand, np.array(held[setup.fingers_idx]))
        return s.replace(phase="carrying", carry=carry), True
    # The object's orientation relative to its canonical pose (identity in the world), in the task frame.
    goal = (R_task_world @ target.position, R_task_world @ target.rotation @ R_world_task)
    p_task_object = None if target.object is None else R_task_world @ target.object
    if s.phase == "converged" and grasp is None and target.object is None and ctrl.aims_at(*goal):
        return s, False  # the target it converged on, again (a replay, a client re-sending): it stays converged
    started = s.phase != "reaching"
    if started:
        p_task_hand, R_task_hand = _hand_task(setup, ik, q_start, setup.frame_kind(ctrl.grasp))
        ctrl.reset(p_task_hand, R_task_hand, _fingers_motors(setup, q_start), *goal)
        s = s.replace(phase="reaching", blocked_watch=None, blocked=None)
    moved = ctrl.set_target(*goal, object_pos=p_task_object)  # after a reset: the same target, only the object
    if started or moved:  # the stall watch measures progress towards one target
        s = s.replace(stall_watch=None, stalled=None)
    return s, started or moved or grasp is not None


def _apply_teleop(setup: LoopSetup, ik: HandIK, s: LoopState, tele: TeleopIn, q_start: np.ndarray) -> LoopState:
    """``s`` in phase ``teleop`` with the message's goal (or ``idle``, holding, when it leaves teleoperation)."""
    if not tele.active:
        return s.replace(phase="idle", teleop=None, blocked=None, stall_watch=None, stalled=None)
    kind = setup.frame_kind(tele.grasp)
    if tele.rotation is not None:
        R = tele.rotation
    elif s.teleop is not None and s.teleop.kind == kind:
        R = s.teleop.rotation
    else:  # no orientation asked: the one the hand has
        R = ik.pose(q_start, setup.hand_frames[kind])[1]
    assert tele.position is not None and tele.motors is not None  # an active message has them (TeleopMsg)
    ctrl = copy.copy(s.controller)
    ctrl.grasp = tele.grasp
    goal = Teleop(tele.position, R, tele.motors, kind, tele.closure, s.time)
    return s.replace(controller=ctrl, phase="teleop", teleop=goal, blocked=None, stall_watch=None, stalled=None)


def _teleop_command(setup: LoopSetup, ik: HandIK, s: LoopState, q_start: np.ndarray) -> tuple[np.ndarray, LoopState]:
    """The operator's pose through the IK and the closure's finger motors; the posture held once the stream went stale."""
    tele = s.teleop
    assert tele is not None
    stale = s.time - tele.since > setup.config.service.teleop_timeout_s
    if stale != tele.stale:
        s = s.replace(teleop=dataclasses.replace(tele, stale=stale))
    if stale:  # the dead-man: no teleop message for teleop_timeout_s
        return _held(setup, s), s
    fingers = setup.hand.to_joints(setup.hand.clip(tele.motors))
    start = q_start.copy()
    start[setup.fingers_idx] = fingers
    q, report = ik.solve(start, HandGoal(tele.kind, tele.position, tele.rotation, s.last_command))
    q = q.copy()
    q[setup.fingers_idx] = fingers
    return q, s.replace(last_ik=report)


def _measured_start(setup: LoopSetup, s: LoopState) -> np.ndarray:
    """Measured joints, with the fingers taken from the last command (so a grip keeps squeezing)."""
    q = _joints(s).positions.copy()
    if s.last_command is not None:
        q[setup.fingers_idx] = s.last_command[setup.fingers_idx]
    return q


def _hand_task(setup: LoopSetup, ik: HandIK, q: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(p_task_hand, R_task_hand) of the hand of ``kind`` at joint positions ``q``."""
    p_world_hand, R_world_hand = ik.pose(q, setup.hand_frames[kind])
    R_task_world = setup.R_world_task.T
    return R_task_world @ p_world_hand, R_task_world @ R_world_hand


def _fingers_motors(setup: LoopSetup, q: np.ndarray) -> np.ndarray:
    return setup.hand.clip(setup.hand.to_motors(q[setup.fingers_idx]))


def _command(setup: LoopSetup, ik: HandIK, s: LoopState, q_start: np.ndarray) -> tuple[np.ndarray, LoopState]:
    """The phase's joint positions before the safety filter, and the state with the CDS stepped."""
    kind = setup.frame_kind(s.controller.grasp)
    R_world_task = setup.R_world_task
    if s.phase in ("reaching", "converged"):
        ctrl = copy.copy(s.controller)
        p_task_hand = _hand_task(setup, ik, q_start, kind)[0]
        cmd = ctrl.tick(p_task_hand)  # the CDS runs in the task frame
        # Where the IK's avoidance holds the arm, its answer keeps within the safety filter's reach of the
        # last command, so that the filter does not move it back inside the margins.
        goal = HandGoal(kind, R_world_task @ cmd.hand_pos, R_world_task @ cmd.hand_rotation, s.last_command)
        fingers = setup.hand.to_joints(cmd.fingers)  # the finger slave, through the hand map
        start = q_start.copy()
        start[setup.fingers_idx] = fingers  # the IK keeps the fingers clear where they are going
        q, report = ik.solve(start, goal)
        q = q.copy()
        q[setup.fingers_idx] = fingers
        # Converged stays converged until a new target or grasp: the master, closed on the measured
        # hand, speeds up again whenever the hand is pushed (the object, the fingers closing on it).
        phase = "converged" if cmd.converged or s.phase == "converged" else "reaching"
        s = s.replace(controller=ctrl, phase=phase, last_ik=report, alpha_beta=(cmd.alpha, cmd.beta))
        p_world_hand = R_world_task @ p_task_hand
        s = _watch_blocked(setup, s, report, p_world_hand)
        s = _watch_stall(setup, s, cmd.state.xi_m_dot, p_world_hand)
        return (_held(setup, s), s) if s.phase == "blocked" else (q, s)
    if s.phase == "teleop":
        return _teleop_command(setup, ik, s, q_start)
    if s.phase == "carrying":
        # Carrying is not a CDS reach: a straight move at a gentle capped speed, so that
        # the grasp is not shaken loose (the learned reach peaks near 0.5 m/s).
        if s.carry is None:
            raise CDSError("carrying without a carry goal")
        p_task_goal, R_task_hold, fingers_q = s.carry
        p_task_hand = _hand_task(setup, ik, q_start, kind)[0]
        to_goal = p_task_goal - p_task_hand
        dist = float(np.linalg.norm(to_goal))
        v = to_goal * min(4.0, setup.config.service.carry_speed_m_s / max(dist, 1e-9))
        p_world_next = R_world_task @ (p_task_hand + v * setup.dt)
        q, report = ik.solve(q_start, HandGoal(kind, p_world_next, R_world_task @ R_task_hold, s.last_command))
        q[setup.fingers_idx] = fingers_q
        return q, s.replace(last_ik=report)
    return _held(setup, s), s  # idle: hold the posture


def _watch_blocked(setup: LoopSetup, s: LoopState, report, p_world_hand: np.ndarray) -> LoopState:
    """``s`` in phase ``blocked`` once a reach held back for ``blocked_after_s`` got less than ``blocked_progress_m`` nearer.

    Held back: the IK kept the arm out of the body or the table (its status names the pairs),
    or could not follow the master's step by more than ``blocked_ik_error_m`` or the orientation
    slave's by more than ``blocked_ik_orientation_rad`` (the joints' limits: the target is out of
    reach, or out of reach with the grasp's orientation). Either way the target cannot be reached
    from here: the loop holds the posture instead of pressing on, and says why (``blocked`` in the
    status); a new target starts again. A hand held by something outside the robot's model (a person's hand)
    is not held back in this sense: the IK follows the step, the physics does not.
    """
    svc = setup.config.service
    keeping_out = tuple(getattr(report, "keeping_out", ()))
    turned = report.orientation_error > svc.blocked_ik_orientation_rad
    short = report.position_error > svc.blocked_ik_error_m or turned
    if s.phase != "reaching" or s.target_world is None or not (keeping_out or short):
        return s if s.blocked_watch is None else s.replace(blocked_watch=None)
    distance = float(np.linalg.norm(p_world_hand - s.target_world))
    if s.blocked_watch is None:
        return s.replace(blocked_watch=(s.time, distance))
    since, then = s.blocked_watch
    if s.time - since < svc.blocked_after_s:
        return s
    if then - distance >= svc.blocked_progress_m:  # still getting there: watch afresh
        return s.replace(blocked_watch=(s.time, distance))
    mm = f"{1e3 * distance:.0f} mm"
    why = f"kept out of the body and the table ({', '.join(keeping_out)})" if keeping_out else "out of reach"
    off = f", {math.degrees(report.orientation_error):.0f} deg off the grasp's orientation" if turned else ""
    blocked = f"{why}: the hand stops {mm} short of the target{off}"
    return s.replace(phase="blocked", blocked_watch=None, blocked=blocked)


#: A window asking the hand to move less than this [m] says nothing of a stall (a reach's last millimetres).
STALL_ASKED_M = 0.002
#: A hand that came less than this [m] nearer the target over a window, asked to move, has stalled.
STALL_CAME_M = 0.001


def _watch_stall(setup: LoopSetup, s: LoopState, xi_m_dot, p_world_hand: np.ndarray) -> LoopState:
    """``s`` with ``stalled`` said (or cleared) at the end of each ``stalled_after_s`` window of a reach.

    Stalled: over the window the master asked the hand to move at least :data:`STALL_ASKED_M`
    (its speed, integrated), and the measured hand came less than :data:`STALL_CAME_M` nearer
    the target (a robot that lags its commands still comes nearer: a real one's reach asks
    twice what it covers in its fastest second). The robot is not following, for a reason outside the IK (which ``blocked`` covers):
    the physics (gravity against the joints' gains, an object pressed on), something holding the
    hand. The reach goes on (a grasp pressing on its object keeps closing); the status says how
    far short the hand stands.
    """
    if s.phase != "reaching" or s.target_world is None:
        return s if s.stall_watch is None and s.stalled is None else s.replace(stall_watch=None, stalled=None)
    distance = float(np.linalg.norm(p_world_hand - s.target_world))
    asked_now = 0.0 if xi_m_dot is None else float(np.linalg.norm(xi_m_dot)) * setup.dt
    since, then, asked = s.stall_watch if s.stall_watch is not None else (s.time, distance, 0.0)
    asked += asked_now
    window = setup.config.service.stalled_after_s
    if s.time - since < window - 1e-9:
        return s.replace(stall_watch=(since, then, asked))
    came = then - distance
    stalled = None
    if asked >= STALL_ASKED_M and came < STALL_CAME_M:
        stalled = (
            f"stalled {1e3 * distance:.1f} mm short of the target: the hand came {1e3 * max(came, 0.0):.1f} mm"
            f" nearer in {window:g} s where the reach asked {1e3 * asked:.1f} mm (the robot does not follow the commands)"
        )
    return s.replace(stall_watch=(s.time, distance, 0.0), stalled=stalled)


def _held(setup: LoopSetup, s: LoopState) -> np.ndarray:
    """The posture to hold: the last command, or the measured one inside the limits."""
    if s.last_command is not None:
        return s.last_command
    return setup.desc.clip(_joints(s).positions)


def _safe(setup: LoopSetup, s: LoopState, q: np.ndarray, now: float) -> np.ndarray:
    """Finite, inside the position limits, within v_max dt of the previous command.

    Next to a recomputed or advanced tick also within v_max x the time since the command
    it follows (``s.stream_ref``), so that two commands close in time stay close in space.
    """
    desc = setup.desc
    ref = s.last_command if s.last_command is not None else desc.clip(_joints(s).positions)
    if not all_finite(q):
        q = ref.copy()
    if s.stream_ref is None:
        return desc.limited(q, (ref, setup.step))
    prev, t_prev = s.stream_ref
    return desc.limited(q, (ref, setup.step), (prev, desc.velocity * min(setup.dt, max(0.0, now - t_prev))))


def _fault(setup, s: LoopState, now: float, unix_now: float, compute_ms: float, exc: BaseException):
    """A tick that failed: hold the posture, drop the reach, report it; the loop goes on."""
    hold = None
    if s.robot is not None:
        held = _held(setup, s)
        hold = held if all_finite(held) else setup.desc.clip(_joints(s).positions)
    after = without_reach(setup, s.replace(faults=s.faults + 1))
    if hold is not None:  # the next tick keeps to the velocity limits from the held posture
        after = after.with_command(hold, now)
    error = error_record(
        setup.keys.joint_command,
        f"tick {s.tick_count} failed ({type(exc).__name__}: {excerpt(str(exc), 120)}): holding the posture;"
        " the reach is dropped (send a target to start again)",
        None,
        s.time,
        unix_now,
        fault=True,
    )
    state_seq = s.robot.seq if s.robot is not None else -1
    command = None if hold is None else np.array(hold)
    return after, TickOutput(command, state_seq, status_record(after, compute_ms), error=error)
