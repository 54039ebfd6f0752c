"""The control loop of the service, without transport: messages in, one tick, command and status out.

:class:`ControlLoop` is driven by the Zenoh node (:mod:`cds_service.service.node`)
and, in tests, directly. Per tick:

1. the latest measured joint state gives the hand frame by forward kinematics
   (the master state is closed on the real hand);
2. the CDS of the active grasp takes one step (Algorithm 1); a target move or
   grasp change received since the last tick has been applied before it, as a
   perturbation (alpha and beta predicted from the hand speed so far), with no
   re-planning (mid-reach as the message arrives, since the CDS state does not
   change between ticks; otherwise at the tick's start);
3. the whole-body IK turns the desired hand position, orientation and finger
   motors into joint positions;
4. a last filter makes every command finite, inside the position limits and
   within velocity limit x dt of the previous command.

In real time a target or grasp accepted between two ticks need not wait for the
next one: :meth:`ControlLoop.recompute` puts back what the last tick changed,
applies the message as if it had come before that tick, and computes the tick
again from the latest measured state. The new command replaces the last one for
the rest of the period; it stays within velocity limit x dt of the command before
the replaced one, and within velocity limit x (time since) of the replaced one,
so the published stream never asks for more than the velocity limits. When there
is no time left for that before the next tick, the service can run the next tick
early instead (``tick(now, advanced=True)``), with its command within velocity
limit x (time since) of the last one.

The grasp models live in a *task frame* (the frame the demonstrations were
recorded in), rotated by ``task_frame_yaw_deg`` about the world's z axis; targets
and commands are in the world frame and converted here.

Every bad input is rejected with a reason (returned as an error record for the
errors key) and changes nothing; the loop never raises on input. A failure inside
a tick (a bug, or a value no check foresaw) is a *fault*: the tick commands the
held posture, the reach is dropped, an error record says why, and the loop goes on.

Joint states carry their sender's session (``epoch``) and a u32 ``seq`` compared by
serial-number arithmetic (it may wrap). A state from a new session, or one that
breaks the sequence after the sequence in use has been silent for
``watchdog_timeout_s``, is a restarted robot: it is taken at once, the command
stream starts again from its measured posture, and the reach is dropped. Targets
and grasps are ordered per ``sender`` (a bounded number of senders is remembered);
their ``stamp`` is judged against Unix time in real time, simulation time in lockstep.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .._numeric import all_finite
from ..cds.coupling import norm_with_tolerance
from ..cds.grasp_set import CDSController, GraspSet
from ..cds.rotations import quat_to_matrix
from ..config import Config
from ..errors import CDSError, ProtocolError
from ..kinematics.hand_coupling import MOTOR_RANGES_RAD, joints_to_motors
from ..kinematics.icub import finger_joints
from ..kinematics.ik import IKSettings, WholeBodyIK
from .protocol import (
    JointState,
    Keys,
    decode_grasp,
    decode_joint_state,
    decode_reset,
    decode_target,
    excerpt,
    seq_after,
)

__all__ = ["ControlLoop", "TickOutput", "PHASES", "MAX_SENDERS"]

#: Senders whose last ``seq`` is remembered per key (the least recently heard is forgotten first).
MAX_SENDERS = 64

#: idle (no target yet), reaching (CDS running), converged (CDS at rest on the target),
#: carrying (moving with the grasp held), holding (watchdog: joint state too old), waiting (no joint state yet).
PHASES = ("waiting", "idle", "reaching", "converged", "carrying", "holding")


@dataclass
class TickOutput:
    """One tick's outputs: the command to publish (None: publish nothing) and the status record.

    The status is built on first access (telemetry is decimated, so most ticks never
    build it); read it before the next tick. ``applied`` is True on a tick that applied
    a target or grasp message (its status is worth publishing at once); ``recomputed``
    on a tick computed again by :meth:`ControlLoop.recompute` (its command replaces the last one);
    ``advanced`` on a tick run before its time (``ControlLoop.tick(now, advanced=True)``);
    ``error`` is the error record of a tick that failed (a fault: the command holds the posture).
    """

    command: np.ndarray | None
    state_seq: int
    _make_status: Callable[[], dict] = field(repr=False)
    applied: bool = False
    recomputed: bool = False
    advanced: bool = False
    error: dict | None = None
    _status: dict | None = field(default=None, init=False, repr=False)

    @property
    def status(self) -> dict:
        """The status record of this tick."""
        if self._status is None:
            self._status = self._make_status()
        return self._status


@dataclass
class _Pending:
    target: tuple | None = None  # (position world, R world, hold, object position world or None, seq)
    grasp: tuple | None = None  # (name, seq)


@dataclass
class _Rewind:
    """What a tick changes, as it was before the tick (see :meth:`ControlLoop.recompute`)."""

    tick_count: int
    phase: str
    resume_phase: str
    pending: _Pending
    applied_early: bool
    controller: CDSController
    last_command: np.ndarray | None
    carry_goal: np.ndarray | None
    carry_hold: tuple | None
    target_world: np.ndarray | None
    last_ik: object
    alpha_beta: tuple
    stream_ref: tuple | None
    command_time: float
    applied_seqs: tuple


def _rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _with_arrival_tolerance(grasp_set: GraspSet, tol: float) -> GraspSet:
    """The same models, with the arrival tolerance ``tol`` [m] in their coupling."""
    return GraspSet(
        {
            n: dataclasses.replace(g, cds=dataclasses.replace(g.cds, coupling=norm_with_tolerance(tol)))
            for n, g in grasp_set.grasps.items()
        },
        grasp_set.alpha_beta,
        grasp_set.report,
    )


class ControlLoop:
    """CDS + IK + safety filter for one robot (see the module docstring).

    Args:
        grasp_set: The learned grasp set.
        config: Service configuration (rate, side, workspace, ...).
        ik: A whole-body IK to use (default: one built from ``config``).
    """

    def __init__(self, grasp_set: GraspSet, config: Config | None = None, ik: WholeBodyIK | None = None):
        self.config = Config() if config is None else config
        svc = self.config.service
        self.keys = Keys(svc.robot_id)
        self.grasp_set = grasp_set
        self.dt = 1.0 / svc.rate_hz
        self.ik = ik or WholeBodyIK(
            IKSettings(
                dt=self.dt,
                position_weight=self.config.ik.position_weight,
                orientation_weight=self.config.ik.orientation_weight,
                posture_weight=self.config.ik.posture_weight,
                side=svc.side,
            )
        )
        if svc.arrival_tolerance_m > 0:
            grasp_set = self.grasp_set = _with_arrival_tolerance(grasp_set, svc.arrival_tolerance_m)
        self.desc = self.ik.description
        self._fingers_idx = self.desc.index(finger_joints(svc.side))
        self._step = self.desc.velocity * self.dt
        grasp = svc.initial_grasp or grasp_set.names[0]
        grasp_set[grasp]  # raises on an unknown grasp
        self.controller = self._new_controller(grasp)
        self.R_task = _rot_z(svc.task_frame_yaw_deg)
        self._R_task_T = np.ascontiguousarray(self.R_task.T)
        self._hand_frames = {kind: self.ik.frame_name(kind) for kind in ("power", "pinch")}
        self.ws_min, self.ws_max = np.array(svc.workspace_min), np.array(svc.workspace_max)
        self._ws_lo, self._ws_hi = self.ws_min.tolist(), self.ws_max.tolist()
        self.phase = "waiting"
        self._resume_phase = "idle"  # the phase the watchdog interrupted
        self.tick_count = 0
        self.rejected = 0
        self.faults = 0  # ticks that failed and held the posture
        self.restarts = 0  # joint-state senders seen to restart (a new session, or a new sequence after silence)
        #: The clock ``stamp`` is judged against in real time: Unix time [s].
        self.unix_clock: Callable[[], float] = time.time
        self.last_error: dict | None = None
        self.last_accepted: dict | None = None
        self._state: JointState | None = None
        self._state_arrival = -math.inf
        self._last_command: np.ndarray | None = None
        self._pending = _Pending()
        self._applied_early = False  # a message applied since the last tick (see apply_early)
        self._seqs: OrderedDict[tuple[str, str], int] = OrderedDict()  # (key, sender) -> last seq
        self._applied_seqs: tuple[int | None, int | None] = (None, None)  # seq of the last applied target, grasp
        self._carry_goal: np.ndarray | None = None
        self._carry_hold: tuple | None = None
        self._target_world: np.ndarray | None = None
        self._last_ik = None
        self._compute_ms = 0.0
        self._alpha_beta = (self.controller.alpha, self.controller.beta)
        #: Real time with ``recompute_on_message``: each tick keeps what it changes, for :meth:`recompute`.
        self.recomputable = svc.clock == "realtime" and svc.recompute_on_message
        self._rewind: _Rewind | None = None  # the state before the last tick, while it can be recomputed
        self._since_tick: list[tuple[str, object]] = []  # targets and grasps accepted since the last tick
        # (command, time) the next command must stay within velocity limit x (time since) of, besides
        # velocity limit x dt of the last command: the command published less than dt before it. One is
        # enough: each command keeps to the one before it, so the bound chains back by the triangle inequality.
        self._stream_ref: tuple[np.ndarray, float] | None = None
        self._command_time = -math.inf  # the time of the last command's tick

    def _new_controller(self, grasp: str) -> CDSController:
        svc = self.config.service
        return CDSController(
            self.grasp_set,
            grasp,
            dt=self.dt,
            epsilon=svc.epsilon,
            coupled=svc.coupled,
            explicit_step=svc.explicit_step,
            clocked=svc.clocked,
        )

    @property
    def state_time(self) -> float:
        """Time [s] of the latest accepted joint state (0 before the first)."""
        return self._state.time if self._state is not None else 0.0

    @property
    def last_compute_s(self) -> float:
        """Compute time [s] of the last tick (or recomputation)."""
        return self._compute_ms * 1e-3

    @property
    def last_command(self) -> np.ndarray | None:
        """The last command (joint positions [rad], canonical order), or None."""
        return None if self._last_command is None else self._last_command.copy()

    # -- inputs --------------------------------------------------------------------------------------
    def _record(self, key: str, reason: str, seq: int | None = None, **extra) -> dict:
        record = {"key": key, "reason": excerpt(reason), "seq": seq, "time": self.state_time, **extra}
        self.last_error = record | {"unix_time": self.unix_clock()}
        return self.last_error

    def _reject(self, key: str, reason: str, now: float, seq: int | None = None) -> dict:
        self.rejected += 1
        return self._record(key, reason, seq)

    def _rejection(self, exc: ProtocolError, key: str) -> dict:
        return self._reject(exc.key or key, str(exc), 0.0, exc.seq)

    def reject_invalid(self, key: str, reason: str, seq: int | None = None) -> dict:
        """The error record for a message refused before it reached the loop (a ROS message that is not one)."""
        return self._reject(key, reason, 0.0, seq)

    def reject_unhandled(self, key: str, exc: BaseException) -> dict:
        """The error record for a message whose handling failed unexpectedly (counted as a rejection)."""
        return self._reject(key, f"could not handle the message ({type(exc).__name__}: {excerpt(str(exc), 120)})", 0.0)

    def _check_seq(self, key: str, seq: int | None, sender: str | None) -> None:
        """Order the messages of one named sender; a message without ``sender`` or ``seq`` is not ordered."""
        if seq is None or sender is None:
            return
        last = self._seqs.get((key, sender))
        if last is not None and seq <= last:
            raise ProtocolError(f"out of order: seq {seq} after {last} from sender {sender!r}", key, seq)

    def _remember_seq(self, key: str, seq: int | None, sender: str | None) -> None:
        if seq is None or sender is None:
            return
        self._seqs[(key, sender)] = seq
        self._seqs.move_to_end((key, sender))
        while len(self._seqs) > MAX_SENDERS:
            self._seqs.popitem(last=False)

    def _check_stamp(self, key: str, stamp: float | None, seq: int | None) -> None:
        """Refuse a stamp older (or further ahead) than ``target_max_age_s``.

        The reference is Unix time in real time, the latest joint state's time in lockstep
        (before the first joint state a lockstep stamp cannot be judged and passes).
        """
        max_age = self.config.service.target_max_age_s
        if stamp is None or max_age <= 0:
            return
        if self.config.service.clock == "lockstep":
            if self._state is None:
                return
            reference, clock = self._state.time, "the simulation time"
        else:
            reference, clock = self.unix_clock(), "Unix time"
        age = reference - stamp
        if age > max_age:
            raise ProtocolError(
                f"stale: stamp {stamp:.3f} s is {age:.3f} s older than {clock} {reference:.3f} s (max {max_age:g} s)",
                key,
                seq,
            )
        if age < -max_age:
            raise ProtocolError(
                f"stamp {stamp:.3f} s is {-age:.3f} s ahead of {clock} {reference:.3f} s (max {max_age:g} s):"
                " are the clocks synchronised?",
                key,
                seq,
            )

    def on_joint_state(self, payload, now: float) -> dict | None:
        """Take a joint-state message (arrival time ``now`` [s], monotonic); returns an error record or None.

        A state from a new sender session (``epoch``), or one that breaks the sequence after
        the sequence in use has been silent for ``watchdog_timeout_s``, is a restarted robot
        (see :meth:`_restart`): it is taken at once.
        """
        key = self.keys.joint_state
        try:
            state = decode_joint_state(payload, self.desc.n_joints, key)
            restart = self._is_restart(state, now)
        except ProtocolError as exc:
            return self._rejection(exc, key)
        if restart:
            self._restart()
        self._state = state
        self._state_arrival = now
        return None

    def _is_restart(self, state: JointState, now: float) -> bool:
        """True for a restarted sender; raises ProtocolError for a state out of sequence."""
        last, key = self._state, self.keys.joint_state
        if last is None:
            return False
        if state.epoch != last.epoch:
            return True
        if seq_after(state.seq, last.seq) and state.time >= last.time:
            return False
        if now - self._state_arrival >= self.config.service.watchdog_timeout_s:
            return True  # the sequence it breaks has gone silent: a sender that restarted without a new epoch
        if not seq_after(state.seq, last.seq):
            raise ProtocolError(f"out of order: seq {state.seq} after {last.seq} (epoch {state.epoch})", key, state.seq)
        raise ProtocolError(f"out of order: time {state.time:.6f} s before {last.time:.6f} s", key, state.seq)

    def _restart(self) -> None:
        """A restarted robot: commands start again from its measured posture, the reach is dropped."""
        self.restarts += 1
        self._drop_reach()

    def _drop_reach(self) -> None:
        """Forget the reach and the command stream: the next tick holds the measured posture."""
        self._last_command, self._stream_ref = None, None
        self._pending, self._applied_early = _Pending(), False
        self._rewind, self._since_tick = None, []
        self._carry_goal, self._carry_hold = None, None
        self._last_ik = None
        if self.phase not in ("waiting", "idle"):
            self.phase = "idle"
        self._resume_phase = "idle"
        self.controller = self._new_controller(self.controller.grasp)
        self._alpha_beta = (self.controller.alpha, self.controller.beta)

    def on_target(self, payload, now: float, early: bool = True) -> dict | None:
        """Take a target message; returns an error record or None.

        Mid-reach it is applied at once (see :meth:`apply_early`), otherwise on the next
        tick. ``early=False`` leaves it pending for the caller's :meth:`recompute` or
        :meth:`apply_early` (the next tick applies it if neither comes).
        """
        key = self.keys.target
        try:
            msg = decode_target(payload, key)
            p = msg.position
            if not all(lo <= v <= hi for lo, v, hi in zip(self._ws_lo, p.tolist(), self._ws_hi, strict=True)):
                raise ProtocolError(
                    f"target {p.round(4).tolist()} is outside the workspace {self.ws_min.tolist()}..{self.ws_max.tolist()}",
                    key,
                    msg.seq,
                )
            self._check_stamp(key, msg.stamp, msg.seq)
            self._check_seq(key, msg.seq, msg.sender)
        except ProtocolError as exc:
            return self._rejection(exc, key)
        self._remember_seq(key, msg.seq, msg.sender)
        R = np.eye(3) if msg.quat is None else quat_to_matrix(msg.quat)
        self._pending.target = (p, R, msg.hold, msg.object, msg.seq)
        self._since_tick.append(("target", self._pending.target))
        self.last_accepted = self._acknowledgement(key, msg.seq, msg.sender)
        return self.apply_early() if early else None

    def _acknowledgement(self, key: str, seq: int | None, sender: str | None) -> dict:
        ack = {"key": key, "seq": seq, "time": self.state_time}
        return ack if sender is None else ack | {"sender": sender}

    def on_grasp(self, payload, now: float, early: bool = True) -> dict | None:
        """Take a grasp selection; returns an error record or None.

        Mid-reach it is applied at once (see :meth:`apply_early`), otherwise on the next
        tick; ``early`` as in :meth:`on_target`.
        """
        key = self.keys.grasp
        try:
            msg = decode_grasp(payload, key)
            if msg.grasp not in self.grasp_set.names:
                raise ProtocolError(
                    f"unknown grasp {msg.grasp!r}; the model has {list(self.grasp_set.names)}", key, msg.seq
                )
            self._check_stamp(key, msg.stamp, msg.seq)
            self._check_seq(key, msg.seq, msg.sender)
        except ProtocolError as exc:
            return self._rejection(exc, key)
        self._remember_seq(key, msg.seq, msg.sender)
        self._pending.grasp = (msg.grasp, msg.seq)
        self._since_tick.append(("grasp", self._pending.grasp))
        self.last_accepted = self._acknowledgement(key, msg.seq, msg.sender)
        return self.apply_early() if early else None

    def on_reset(self, payload, now: float) -> dict | None:
        """Start over (a new episode): forget the reach, the last command and the watchdog state.

        The next joint state is taken as it is (the robot may have been moved by hand or
        teleported in simulation); the next target starts a new reach. Every sender's
        sequence is forgotten (the reset's own sender keeps its order).
        """
        key = self.keys.reset
        try:
            msg = decode_reset(payload, key)
            self._check_seq(key, msg.seq, msg.sender)
        except ProtocolError as exc:
            return self._rejection(exc, key)
        self._drop_reach()
        self._target_world = None
        self._applied_seqs = (None, None)
        self._state = None
        self._state_arrival = -math.inf
        self.phase = "waiting"
        self._seqs.clear()
        self._remember_seq(key, msg.seq, msg.sender)
        self.last_accepted = self._acknowledgement(key, msg.seq, msg.sender)
        return None

    # -- helpers -------------------------------------------------------------------------------------
    def _frame_kind(self, grasp: str) -> str:
        return "pinch" if grasp in self.config.service.pinch_grasps else "power"

    def _measured_start(self) -> np.ndarray:
        """Measured joints, with the fingers taken from the last command (so a grip keeps squeezing)."""
        q = self._state.positions.copy()
        if self._last_command is not None:
            q[self._fingers_idx] = self._last_command[self._fingers_idx]
        return q

    def _hand_task(self, frame: str):
        p, R = self.ik.frame_pose(self._hand_frames[frame])
        return self._R_task_T.dot(p), self._R_task_T.dot(R)

    def _hand_position(self, frame: str) -> np.ndarray:
        return self._R_task_T.dot(self.ik.frame_position(self._hand_frames[frame]))

    def _fingers_motors(self, q: np.ndarray) -> np.ndarray:
        m = joints_to_motors(q[self._fingers_idx])
        return np.clip(m, MOTOR_RANGES_RAD[:, 0], MOTOR_RANGES_RAD[:, 1])

    def apply_early(self) -> dict | None:
        """Mid-reach, apply a new target or grasp as it arrives instead of at the next tick's start.

        Between two ticks the CDS state, the hand speed and the phase do not change, so
        the perturbation computed now is the one the next tick would compute; doing it
        now takes its cost off the reaction time. A target with ``hold``, or one that
        starts a reach, needs the measured state of the next tick and waits for it.
        """
        key = self.keys.target if self._pending.target is not None else self.keys.grasp
        try:
            self._apply_now()
        except CDSError as exc:  # a perturbation the controller refused (should not happen after validation)
            return self._reject(key, f"could not apply: {exc}", 0.0)
        except Exception as exc:  # noqa: BLE001 - a failure no check foresaw: the reach may be half-changed
            self._drop_reach()
            return self.reject_unhandled(key, exc)
        return None

    def _apply_now(self) -> None:
        """Mid-reach, apply the pending message to the controller (raises CDSError); otherwise leave it pending."""
        pending = self._pending
        empty = pending.target is None and pending.grasp is None
        if empty or self.phase != "reaching" or (pending.target is not None and pending.target[2]):
            return
        self._pending = _Pending()
        self._applied_early |= self._apply(pending, None)

    def _apply_pending(self, q_start: np.ndarray) -> bool:
        """Apply the target and grasp received since the last tick; True when there was one."""
        pending, self._pending = self._pending, _Pending()
        applied, self._applied_early = self._applied_early, False
        if pending.grasp is None and pending.target is None:
            return applied
        return self._apply(pending, q_start) or applied

    def _apply(self, pending: _Pending, q_start: np.ndarray | None) -> bool:
        """Apply a grasp and/or target (``q_start``: the measured start, needed unless reaching).

        Returns True when something changed (False: the same target again, with only the object moved).
        """
        ctrl = self.controller
        target_seq, grasp_seq = self._applied_seqs
        if pending.grasp is not None:
            name, grasp_seq = pending.grasp
            if self.phase == "reaching":
                ctrl.set_grasp(name)
            else:
                ctrl.grasp = name
            self._applied_seqs = (target_seq, grasp_seq)
        if pending.target is None:
            return True
        p_world, R_world, hold, obj_world, target_seq = pending.target
        self._applied_seqs = (target_seq, grasp_seq)
        self._target_world = p_world
        if hold:
            self.phase = "carrying"
            self._carry_goal = self.R_task.T @ p_world
            p, R = self._hand_task(self._frame_kind(ctrl.grasp))
            self._carry_hold = (
                R,
                self._last_command[self._fingers_idx].copy()
                if self._last_command is not None
                else q_start[self._fingers_idx],
            )
            return True
        # The object's orientation relative to its canonical pose (identity in the world), in the task frame.
        target = (self.R_task.T @ p_world, self.R_task.T @ R_world @ self.R_task)
        obj = None if obj_world is None else self.R_task.T @ obj_world
        started = self.phase != "reaching"
        if started:
            hand_p, hand_R = self._hand_task(self._frame_kind(ctrl.grasp))
            ctrl.reset(hand_p, hand_R, self._fingers_motors(q_start), *target)
            self.phase = "reaching"
        moved = ctrl.set_target(*target, object_pos=obj)  # after a reset: the same target, only the object
        return started or moved or pending.grasp is not None

    def _safe(self, q: np.ndarray, now: float) -> np.ndarray:
        """Finite, inside the position limits, within v_max dt of the previous command.

        Next to a recomputed or advanced tick (see :meth:`recompute`) also within v_max x the
        time since the command published less than dt before it, so that two commands close
        in time stay close in space.
        """
        ref = self._last_command if self._last_command is not None else self.desc.clip(self._state.positions)
        if not all_finite(q):
            q = ref.copy()
        q = np.minimum(np.maximum(q, ref - self._step), ref + self._step)
        if self._stream_ref is not None:
            prev, t_prev = self._stream_ref
            step = self.desc.velocity * min(self.dt, max(0.0, now - t_prev))
            q = np.minimum(np.maximum(q, prev - step), prev + step)
        return np.minimum(np.maximum(q, self.desc.lower), self.desc.upper)

    # -- recomputing a tick --------------------------------------------------------------------------
    def _capture(self) -> _Rewind:
        return _Rewind(
            self.tick_count,
            self.phase,
            self._resume_phase,
            _Pending(self._pending.target, self._pending.grasp),
            self._applied_early,
            copy.copy(self.controller),  # its steps and perturbations rebind its fields, never write into them
            self._last_command,
            self._carry_goal,
            self._carry_hold,
            self._target_world,
            self._last_ik,
            self._alpha_beta,
            self._stream_ref,
            self._command_time,
            self._applied_seqs,
        )

    def _restore(self, r: _Rewind) -> None:
        self.tick_count, self.phase, self._resume_phase = r.tick_count, r.phase, r.resume_phase
        self._pending, self._applied_early = _Pending(r.pending.target, r.pending.grasp), r.applied_early
        self.controller = copy.copy(r.controller)
        self._last_command, self._carry_goal, self._carry_hold = r.last_command, r.carry_goal, r.carry_hold
        self._target_world, self._last_ik, self._alpha_beta = r.target_world, r.last_ik, r.alpha_beta
        self._stream_ref, self._command_time, self._applied_seqs = r.stream_ref, r.command_time, r.applied_seqs

    @property
    def can_recompute(self) -> bool:
        """True when a target or grasp was accepted since a tick that :meth:`recompute` can redo.

        Never in lockstep or with ``recompute_on_message`` off (see :attr:`recomputable`).
        """
        return self._rewind is not None and bool(self._since_tick)

    def _fresh_state(self, now: float) -> bool:
        return self._state is not None and now - self._state_arrival <= self.config.service.watchdog_timeout_s

    def recompute(self, now: float) -> TickOutput | None:
        """Redo the last tick at time ``now`` with the targets and grasps accepted since it (real time).

        What the last tick changed is put back, the messages are applied as if they had
        arrived before it, and the tick runs again on the latest measured state, as
        tick number ``tick_count`` again. The returned command replaces the last one:
        within v_max dt of the command before it (as any tick), and within v_max x
        (``now`` - that tick's time) of the replaced command. None (and nothing
        changed) when there is nothing to recompute, or the joint state has gone stale
        (the next tick holds the posture).
        """
        if not (self.can_recompute and self._fresh_state(now)):
            return None
        t0 = time.perf_counter()
        rewind, replay = self._rewind, self._since_tick
        replaced = (self._last_command, self._command_time)
        after = self._capture()
        self._restore(rewind)
        try:
            for kind, value in replay:
                if kind == "target":
                    self._pending.target = value
                else:
                    self._pending.grasp = value
                self._apply_now()
        except Exception:  # noqa: BLE001 - refused now though accepted before (should not happen): keep the last tick
            self._restore(after)
            return None
        if replaced[0] is not None:
            self._stream_ref = replaced
        out = self._tick_or_fault(now, recomputed=True)
        if out.command is not None:  # the next tick, on time, is less than dt after this command
            self._stream_ref = (out.command, now)
        self._compute_ms = (time.perf_counter() - t0) * 1e3
        return out

    # -- the tick ------------------------------------------------------------------------------------
    def tick(self, now: float, advanced: bool = False) -> TickOutput:
        """One control tick at time ``now`` [s] (monotonic clock); never raises on bad input.

        ``advanced``: the tick runs before its time (real time: a target or grasp came
        and there was no time to recompute the last tick); its command stays within
        v_max x (``now`` - the last command's time) of the last command, not v_max x dt.
        """
        t0 = time.perf_counter()
        if advanced and self._last_command is not None:
            self._stream_ref = (self._last_command, self._command_time)
        out = self._tick_or_fault(now, advanced=advanced)
        self._compute_ms = (time.perf_counter() - t0) * 1e3
        return out

    def _tick_or_fault(self, now: float, **flags) -> TickOutput:
        try:
            return self._tick(now, **flags)
        except Exception as exc:  # noqa: BLE001 - whatever fails in a tick, the robot gets a safe command
            return self._fault(now, exc)

    def _held(self) -> np.ndarray:
        """The posture to hold: the last command, or the measured one inside the limits."""
        if self._last_command is not None:
            return self._last_command
        return self.desc.clip(self._state.positions)

    def _fault(self, now: float, exc: BaseException) -> TickOutput:
        """A tick that failed: hold the posture, drop the reach, report it; the loop goes on."""
        self.faults += 1
        hold = None
        if self._state is not None:
            held = self._held()
            hold = held if all_finite(held) else self.desc.clip(self._state.positions)
        self._drop_reach()
        if hold is not None:  # the next tick keeps to the velocity limits from the held posture
            self._last_command, self._command_time = hold, now
        error = self._record(
            self.keys.joint_command,
            f"tick {self.tick_count} failed ({type(exc).__name__}: {excerpt(str(exc), 120)}): holding the posture;"
            " the reach is dropped (send a target to start again)",
            fault=True,
        )
        state_seq = self._state.seq if self._state is not None else -1
        return TickOutput(None if hold is None else hold.copy(), state_seq, self._status_later(now), error=error)

    def _tick(self, now: float, recomputed: bool = False, advanced: bool = False) -> TickOutput:
        self._rewind, self._since_tick = None, []
        if self._state is None:
            self.tick_count += 1
            self.phase = "waiting"
            return TickOutput(None, -1, self._status_later(now))
        if not self._fresh_state(now):
            self.tick_count += 1
            if self.phase != "holding":
                self._resume_phase = self.phase
            self.phase = "holding"
            hold = self._held()
            self._last_command, self._stream_ref, self._command_time = hold, None, now
            return TickOutput(hold.copy(), self._state.seq, self._status_later(now))
        if self.recomputable:
            self._rewind = self._capture()
        self.tick_count += 1
        if self.phase == "holding":
            self.phase = self._resume_phase
        if self.phase == "waiting":
            self.phase = "idle"
        q_start = self._measured_start()
        self.ik.reset(q_start)
        applied = True
        try:
            applied = self._apply_pending(q_start)
        except CDSError as exc:  # a perturbation the controller refused (should not happen after validation)
            self._reject(self.keys.target, f"could not apply: {exc}", now)
        ctrl = self.controller
        frame = self._frame_kind(ctrl.grasp)
        if self.phase in ("reaching", "converged"):
            cmd = ctrl.tick(self._hand_position(frame))
            self._alpha_beta = (cmd.alpha, cmd.beta)
            self.phase = "converged" if cmd.converged else "reaching"
            q, self._last_ik = self.ik.tick(
                self.R_task.dot(cmd.hand_pos), self.R_task.dot(cmd.hand_rotation), cmd.fingers, frame
            )
        elif self.phase == "carrying":
            hand_p = self._hand_position(frame)
            # Carrying is not a CDS reach: a straight move at a gentle capped speed, so that
            # the grasp is not shaken loose (the learned reach peaks near 0.5 m/s).
            to_goal = self._carry_goal - hand_p
            dist = float(np.linalg.norm(to_goal))
            v = to_goal * min(4.0, self.config.service.carry_speed_m_s / max(dist, 1e-9))
            R_hold, fingers_q = self._carry_hold
            q, self._last_ik = self.ik.tick(self.R_task @ (hand_p + v * self.dt), self.R_task @ R_hold, None, frame)
            q[self._fingers_idx] = fingers_q
        else:  # idle: hold the posture
            q = self._held()
        q = self._safe(q, now)
        self._last_command, self._stream_ref, self._command_time = q, None, now
        status = self._status_later(now, recomputed, advanced)
        return TickOutput(q.copy(), self._state.seq, status, applied, recomputed, advanced)

    def _status_later(self, now: float, recomputed: bool = False, advanced: bool = False) -> Callable[[], dict]:
        # The status reports the previous tick's compute time, as documented.
        compute_ms = self._compute_ms
        return lambda: self._status(now, compute_ms, recomputed, advanced)

    def _status(self, now: float, compute_ms: float, recomputed: bool, advanced: bool = False) -> dict:
        ctrl = self.controller
        status = {
            "tick": self.tick_count,
            "time": self._state.time if self._state else None,
            "phase": self.phase,
            "grasp": ctrl.grasp,
            "coupled": ctrl.mode == "coupled",
            "mode": ctrl.mode,
            "alpha": self._alpha_beta[0],
            "beta": self._alpha_beta[1],
            "explicit_step": ctrl.explicit if ctrl.mode == "coupled" else None,
            "perturbations": ctrl.n_perturbations,
            "watchdog": self.phase == "holding",
            "rejected": self.rejected,
            "compute_ms": compute_ms,
            "recomputed": recomputed,
            "advanced": advanced,
            "target": self._target_world,
            "target_seq": self._applied_seqs[0],
            "grasp_seq": self._applied_seqs[1],
            "state_seq": self._state.seq if self._state else None,
            "state_epoch": self._state.epoch if self._state else None,
            "restarts": self.restarts,
            "faults": self.faults,
        }
        if ctrl.started:
            s = ctrl.state
            status.update(
                xi_m=s.xi_m,
                xi_s={"fingers": s.xi_s[0], "orientation": s.xi_s[1]},
                converged=s.converged,
                hand_speed=ctrl.mean_hand_speed,
            )
        if self._last_ik is not None:
            ik = self._last_ik
            status["ik"] = {
                "ok": ik.ok,
                "position_error_m": ik.position_error,
                "orientation_error_rad": ik.orientation_error,
                "message": ik.message,
            }
        return status
