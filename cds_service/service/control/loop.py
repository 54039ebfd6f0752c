"""The control loop of the service, without transport: messages in, one tick, command and status out.

:class:`ControlLoop` is driven by the Zenoh node (:mod:`cds_service.service.transport.node`)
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

The loop's state is one immutable value (:class:`LoopState`): a message or a tick
makes a new one, and :meth:`ControlLoop.step` is the tick as a function of a state.
In real time a target or grasp accepted between two ticks need not wait for the
next one: :meth:`ControlLoop.recompute` takes the state the last tick started
from, applies the message to it as if it had come before that tick, and runs the
tick again on the latest measured state. The new command replaces the last one for
the rest of the period; it stays within velocity limit x dt of the command before
the replaced one, and within velocity limit x (time since) of the replaced one,
so the published stream never asks for more than the velocity limits. When there
is no time left for that before the next tick, the service can run the next tick
early instead (``tick(now, advanced=True)``), with its command within velocity
limit x (time since) of the last one.

The grasp models live in a *task frame* (the frame the demonstrations were
recorded in), rotated by ``task_frame_yaw_deg`` about the world's z axis; targets
and commands are in the world frame and converted here (names as in the package
docstring: ``p_world_target``, ``R_world_task``). The IK is any :class:`HandIK`;
placo is imported only to build the default one.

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
from typing import Any, Protocol

import numpy as np

from ..._numeric import all_finite
from ...cds.coupling import norm_with_tolerance
from ...cds.grasp_set import CDSController, GraspSet
from ...cds.rotations import quat_to_matrix
from ...config import Config
from ...errors import CDSError, ProtocolError
from ...kinematics.hand_coupling import MOTOR_RANGES_RAD, joints_to_motors
from ...kinematics.icub import finger_joints
from ...kinematics.robot_model import RobotDescription
from ..protocol import (
    GraspMsg,
    JointState,
    Keys,
    ResetMsg,
    TargetMsg,
    decode_grasp,
    decode_joint_state,
    decode_reset,
    decode_target,
    excerpt,
    seq_after,
)

__all__ = ["ControlLoop", "LoopState", "TickOutput", "HandIK", "PHASES", "MAX_SENDERS"]

#: Senders whose last ``seq`` is remembered per key (the least recently heard is forgotten first).
MAX_SENDERS = 64

#: idle (no target yet), reaching (CDS running), converged (CDS at rest on the target),
#: carrying (moving with the grasp held), holding (watchdog: joint state too old), waiting (no joint state yet).
PHASES = ("waiting", "idle", "reaching", "converged", "carrying", "holding")


class HandIK(Protocol):
    """What the loop needs of an IK (:class:`~cds_service.kinematics.ik.WholeBodyIK` is one).

    ``reset`` sets the posture the next ``frame_pose``/``frame_position`` (forward
    kinematics) and ``tick`` start from; ``tick`` returns the joint positions and a status
    with ``ok``, ``position_error``, ``orientation_error`` and ``message``.
    """

    description: RobotDescription

    def frame_name(self, kind: str) -> str:
        """The frame a hand of ``kind`` ("power" or "pinch") is controlled by."""
        ...

    def reset(self, q) -> None:
        """Start from joint positions ``q`` [rad] (canonical order)."""
        ...

    def frame_pose(self, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """World position [m] and rotation of ``frame`` at the posture last reset to."""
        ...

    def frame_position(self, frame: str) -> np.ndarray:
        """World position [m] of ``frame`` at the posture last reset to."""
        ...

    def tick(self, position, rotation=None, fingers=None, frame: str = "palm") -> tuple[np.ndarray, Any]:
        """One step towards the hand ``position`` and ``rotation`` (world) and the finger motors; (q, status)."""
        ...


@dataclass(frozen=True)
class TickOutput:
    """One tick's outputs: the command to publish (None: publish nothing) and the status record.

    ``applied`` is True on a tick that applied a target or grasp message (its status is
    worth publishing at once); ``recomputed`` on a tick computed again by
    :meth:`ControlLoop.recompute` (its command replaces the last one); ``advanced`` on a
    tick run before its time (``ControlLoop.tick(now, advanced=True)``); ``error`` is the
    error record of a tick that failed (a fault: the command holds the posture).
    """

    command: np.ndarray | None
    state_seq: int
    status: dict
    applied: bool = False
    recomputed: bool = False
    advanced: bool = False
    error: dict | None = None


@dataclass(frozen=True, eq=False)
class LoopState:
    """Everything a tick reads and changes. Immutable: each tick and each message makes a new one.

    The controller is held as a value: whoever changes it changes a copy
    (``copy.copy``; its steps rebind its fields and never write into them, which
    ``tests/test_loop_state.py`` checks), so an earlier state is never altered and
    recomputing a tick is a tick on the state before it.

    Attributes:
        controller: The CDS of the reach.
        phase: One of :data:`PHASES`; ``resume_phase`` is the phase the watchdog interrupted.
        tick_count: Ticks so far.
        robot: The latest accepted joint state (None: none yet), arrived at ``robot_arrival`` [s].
        pending_target, pending_grasp: Accepted messages the next tick applies (position world,
            R world, hold, object position world or None, seq), (name, seq).
        applied_early: A message was applied since the last tick (see :meth:`ControlLoop.apply_early`).
        last_command: The last command (read-only), computed at ``command_time``; ``stream_ref``
            the (command, time) the next command must also keep to (see :meth:`ControlLoop.recompute`).
        carry: While carrying: (p_task_goal, R_task_hand to hold, finger joints).
        target_world: The last applied target position (world) and ``applied_seqs`` the seqs
            of the last applied target and grasp.
        last_ik: The last IK status; ``alpha_beta`` the last tick's gains.
        faults, restarts: Ticks that failed, and joint-state senders seen to restart.
    """

    controller: CDSController
    phase: str = "waiting"
    resume_phase: str = "idle"
    tick_count: int = 0
    robot: JointState | None = None
    robot_arrival: float = -math.inf
    pending_target: tuple | None = None
    pending_grasp: tuple | None = None
    applied_early: bool = False
    last_command: np.ndarray | None = None
    command_time: float = -math.inf
    stream_ref: tuple | None = None
    carry: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    target_world: np.ndarray | None = None
    applied_seqs: tuple = (None, None)
    last_ik: Any = None
    alpha_beta: tuple = (1.0, 1.0)
    faults: int = 0
    restarts: int = 0

    def replace(self, **changes) -> LoopState:
        """This state with ``changes`` (field: value); :func:`dataclasses.replace` without re-running ``__init__``."""
        unknown = changes.keys() - _LOOP_STATE_FIELDS
        if unknown:
            raise TypeError(f"LoopState has no field(s) {sorted(unknown)}")
        new = object.__new__(LoopState)
        new.__dict__.update(self.__dict__, **changes)
        return new

    def with_command(self, q: np.ndarray, now: float) -> LoopState:
        """This state with ``q`` as the last command (made read-only), at ``now``, and no stream reference."""
        q = np.array(q, dtype=float)
        q.flags.writeable = False
        return self.replace(last_command=q, command_time=now, stream_ref=None)


_LOOP_STATE_FIELDS = frozenset(f.name for f in dataclasses.fields(LoopState))


@dataclass(frozen=True)
class _Setup:
    """What the configuration and the robot fix once: indices, limits, frames."""

    dt: float
    fingers_idx: np.ndarray
    step: np.ndarray  # velocity limit x dt
    R_world_task: np.ndarray
    hand_frames: dict
    ws_min: np.ndarray
    ws_max: np.ndarray


@dataclass
class _Inbox:
    """The messages side: per-sender order, what was accepted since the last tick, the last records."""

    seqs: OrderedDict = field(default_factory=OrderedDict)  # (key, sender) -> last seq
    since_tick: list = field(default_factory=list)  # ("target" | "grasp", value) accepted since the last tick
    rejected: int = 0
    last_error: dict | None = None
    last_accepted: dict | None = None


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


def _default_ik(config: Config, dt: float) -> HandIK:
    from ...kinematics.ik import IKSettings, WholeBodyIK  # placo: only when no IK is given

    ik = config.ik
    return WholeBodyIK(
        IKSettings(
            dt=dt,
            position_weight=ik.position_weight,
            orientation_weight=ik.orientation_weight,
            posture_weight=ik.posture_weight,
            side=config.service.side,
        )
    )


def _joints(s: LoopState) -> JointState:
    """The state's latest joint state (a tick that has none raises: a fault, never a crash)."""
    if s.robot is None:
        raise CDSError("no joint state yet")
    return s.robot


def _needed(q_start: np.ndarray | None) -> np.ndarray:
    """The measured start, which applying a target outside a reach needs."""
    if q_start is None:
        raise CDSError("applying a target outside a reach needs the measured start")
    return q_start


class ControlLoop:
    """CDS + IK + safety filter for one robot (see the module docstring).

    The loop's state is one immutable :class:`LoopState` (:attr:`state`); messages and
    ticks replace it. :meth:`step` is the tick as a function of a state.

    Args:
        grasp_set: The learned grasp set.
        config: Service configuration (rate, side, workspace, ...).
        ik: The IK to use (any :class:`HandIK`; default: a placo
            :class:`~cds_service.kinematics.ik.WholeBodyIK` built from ``config``).
    """

    def __init__(self, grasp_set: GraspSet, config: Config | None = None, ik: HandIK | None = None):
        self.config = Config() if config is None else config
        svc = self.config.service
        self.keys = Keys(svc.robot_id)
        dt = 1.0 / svc.rate_hz
        self.ik = ik or _default_ik(self.config, dt)
        # The default IK is built again at a reset: its solver keeps a warm start (task
        # weights, the free joints' targets) that would carry one episode into the next.
        self._ik_factory = None if ik is not None else (lambda: _default_ik(self.config, dt))
        if svc.arrival_tolerance_m > 0:
            grasp_set = _with_arrival_tolerance(grasp_set, svc.arrival_tolerance_m)
        self.grasp_set = grasp_set
        desc = self.ik.description
        self._c = _Setup(
            dt=dt,
            fingers_idx=desc.index(finger_joints(svc.side)),
            step=desc.velocity * dt,
            R_world_task=_rot_z(svc.task_frame_yaw_deg),
            hand_frames={kind: self.ik.frame_name(kind) for kind in ("power", "pinch")},
            ws_min=np.array(svc.workspace_min),
            ws_max=np.array(svc.workspace_max),
        )
        grasp = svc.initial_grasp or grasp_set.names[0]
        grasp_set[grasp]  # raises on an unknown grasp
        self.state = self._fresh(self._new_controller(grasp))
        #: The clock ``stamp`` is judged against in real time: Unix time [s].
        self.unix_clock: Callable[[], float] = time.time
        self._inbox = _Inbox()
        self._before_tick: LoopState | None = None  # the state the last tick started from, while it can be redone
        self._compute_ms = 0.0

    def _new_controller(self, grasp: str) -> CDSController:
        svc = self.config.service
        return CDSController(
            self.grasp_set,
            grasp,
            dt=self._c.dt,
            epsilon=svc.epsilon,
            coupled=svc.coupled,
            explicit_step=svc.explicit_step,
            clocked=svc.clocked,
            speed_scale=svc.speed_scale,
            gains=tuple(svc.gains) if svc.gains else None,
        )

    @staticmethod
    def _fresh(controller: CDSController, **kept) -> LoopState:
        return LoopState(controller, alpha_beta=(controller.alpha, controller.beta), **kept)

    # -- read-only views -----------------------------------------------------------------------------
    dt = property(lambda self: self._c.dt, doc="Control period [s].")
    desc = property(lambda self: self.ik.description, doc="The robot description.")
    ws_min = property(lambda self: self._c.ws_min, doc="Workspace lower corner (world) [m].")
    ws_max = property(lambda self: self._c.ws_max, doc="Workspace upper corner (world) [m].")
    R_world_task = property(lambda self: self._c.R_world_task, doc="The task frame's axes in the world.")
    phase = property(lambda self: self.state.phase, doc="The phase, one of :data:`PHASES`.")
    tick_count = property(lambda self: self.state.tick_count, doc="Ticks so far.")
    controller = property(lambda self: self.state.controller, doc="The CDS controller of the reach.")
    faults = property(lambda self: self.state.faults, doc="Ticks that failed and held the posture.")
    restarts = property(lambda self: self.state.restarts, doc="Joint-state senders seen to restart.")
    rejected = property(lambda self: self._inbox.rejected, doc="Messages rejected.")
    last_error = property(lambda self: self._inbox.last_error, doc="The last error record, or None.")
    last_accepted = property(lambda self: self._inbox.last_accepted, doc="The last acknowledgement, or None.")

    @property
    def recomputable(self) -> bool:
        """Real time with ``recompute_on_message``: a tick can be redone with a message that came after it."""
        svc = self.config.service
        return svc.clock == "realtime" and svc.recompute_on_message

    @property
    def state_time(self) -> float:
        """Time [s] of the latest accepted joint state (0 before the first)."""
        return self.state.robot.time if self.state.robot is not None else 0.0

    @property
    def last_compute_s(self) -> float:
        """Compute time [s] of the last tick (or recomputation)."""
        return self._compute_ms * 1e-3

    @property
    def last_command(self) -> np.ndarray | None:
        """The last command (joint positions [rad], canonical order), or None."""
        return None if self.state.last_command is None else self.state.last_command.copy()

    # -- inputs --------------------------------------------------------------------------------------
    def _error_record(self, key: str, reason: str, seq: int | None, t: float, **extra) -> dict:
        """An error record for the errors key: ``t`` is the robot's time [s] it refers to."""
        return {"key": key, "reason": excerpt(reason), "seq": seq, "time": t, **extra, "unix_time": self.unix_clock()}

    def _reject(self, key: str, reason: str, seq: int | None = None) -> dict:
        self._inbox.rejected += 1
        self._inbox.last_error = self._error_record(key, reason, seq, self.state_time)
        return self._inbox.last_error

    def _rejection(self, exc: ProtocolError, key: str) -> dict:
        return self._reject(exc.key or key, str(exc), exc.seq)

    def reject_invalid(self, key: str, reason: str, seq: int | None = None) -> dict:
        """The error record for a message refused before it reached the loop (a ROS message that is not one)."""
        return self._reject(key, reason, seq)

    def reject_unhandled(self, key: str, exc: BaseException) -> dict:
        """The error record for a message whose handling failed unexpectedly (counted as a rejection)."""
        return self._reject(key, f"could not handle the message ({type(exc).__name__}: {excerpt(str(exc), 120)})")

    def _check_seq(self, key: str, seq: int | None, sender: str | None) -> None:
        """Order the messages of one named sender; a message without ``sender`` or ``seq`` is not ordered."""
        if seq is None or sender is None:
            return
        last = self._inbox.seqs.get((key, sender))
        if last is not None and seq <= last:
            raise ProtocolError(f"out of order: seq {seq} after {last} from sender {sender!r}", key, seq)

    def _remember_seq(self, key: str, seq: int | None, sender: str | None) -> None:
        if seq is None or sender is None:
            return
        seqs = self._inbox.seqs
        seqs[(key, sender)] = seq
        seqs.move_to_end((key, sender))
        while len(seqs) > MAX_SENDERS:
            seqs.popitem(last=False)

    def _check_stamp(self, key: str, stamp: float | None, seq: int | None) -> None:
        """Refuse a stamp older (or further ahead) than ``target_max_age_s``.

        The reference is Unix time in real time, the latest joint state's time in lockstep
        (before the first joint state a lockstep stamp cannot be judged and passes).
        """
        max_age = self.config.service.target_max_age_s
        if stamp is None or max_age <= 0:
            return
        if self.config.service.clock == "lockstep":
            if self.state.robot is None:
                return
            reference, clock = self.state.robot.time, "the simulation time"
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

    def on_joint_state(self, message: JointState | bytes, now: float) -> dict | None:
        """Take a joint-state message (arrival time ``now`` [s], monotonic); returns an error record or None.

        The message comes decoded (the node decodes at the edge) or as its wire bytes.

        A state from a new sender session (``epoch``), or one that breaks the sequence after
        the sequence in use has been silent for ``watchdog_timeout_s``, is a restarted robot:
        it is taken at once, the command stream starts again from its measured posture and
        the reach is dropped.
        """
        key = self.keys.joint_state
        try:
            robot = message if isinstance(message, JointState) else decode_joint_state(message, self.desc.n_joints, key)
            if robot.positions.shape != (self.desc.n_joints,):
                raise ProtocolError(
                    f"joint state has {robot.positions.size} joints, the robot has {self.desc.n_joints}", key, robot.seq
                )
            restart = self._is_restart(robot, now)
        except ProtocolError as exc:
            return self._rejection(exc, key)
        s = self.state
        if restart:
            s = self._dropped(s.replace(restarts=s.restarts + 1))
            self._forget_tick()
        self.state = s.replace(robot=robot, robot_arrival=now)
        return None

    def _is_restart(self, robot: JointState, now: float) -> bool:
        """True for a restarted sender; raises ProtocolError for a state out of sequence."""
        last, key = self.state.robot, self.keys.joint_state
        if last is None:
            return False
        if robot.epoch != last.epoch:
            return True
        if seq_after(robot.seq, last.seq) and robot.time >= last.time:
            return False
        if now - self.state.robot_arrival >= self.config.service.watchdog_timeout_s:
            return True  # the sequence it breaks has gone silent: a sender that restarted without a new epoch
        if not seq_after(robot.seq, last.seq):
            raise ProtocolError(f"out of order: seq {robot.seq} after {last.seq} (epoch {robot.epoch})", key, robot.seq)
        raise ProtocolError(f"out of order: time {robot.time:.6f} s before {last.time:.6f} s", key, robot.seq)

    def _dropped(self, s: LoopState) -> LoopState:
        """``s`` without its reach and command stream (the next tick holds the measured posture)."""
        phase = s.phase if s.phase in ("waiting", "idle") else "idle"
        kept = {f: getattr(s, f) for f in ("tick_count", "robot", "robot_arrival", "target_world", "applied_seqs")}
        return self._fresh(
            self._new_controller(s.controller.grasp), phase=phase, faults=s.faults, restarts=s.restarts, **kept
        )

    def _forget_tick(self) -> None:
        """Nothing to redo: the last tick's start and the messages since it are forgotten."""
        self._before_tick, self._inbox.since_tick = None, []

    def on_target(self, message: TargetMsg | bytes, now: float, early: bool = True) -> dict | None:
        """Take a target message (decoded, or its wire bytes); returns an error record or None.

        Mid-reach it is applied at once (see :meth:`apply_early`), otherwise on the next
        tick. ``early=False`` leaves it pending for the caller's :meth:`recompute` or
        :meth:`apply_early` (the next tick applies it if neither comes).
        """
        key = self.keys.target
        try:
            msg = message if isinstance(message, TargetMsg) else decode_target(message, key)
            p = msg.position
            if not bool(np.all((self._c.ws_min <= p) & (p <= self._c.ws_max))):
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
        target = (p, R, msg.hold, msg.object, msg.seq)
        self.state = self.state.replace(pending_target=target)
        self._inbox.since_tick.append(("target", target))
        self._inbox.last_accepted = self._acknowledgement(key, msg.seq, msg.sender)
        return self.apply_early() if early else None

    def _acknowledgement(self, key: str, seq: int | None, sender: str | None) -> dict:
        ack = {"key": key, "seq": seq, "time": self.state_time}
        return ack if sender is None else ack | {"sender": sender}

    def on_grasp(self, message: GraspMsg | bytes, now: float, early: bool = True) -> dict | None:
        """Take a grasp selection (decoded, or its wire bytes); returns an error record or None.

        Mid-reach it is applied at once (see :meth:`apply_early`), otherwise on the next
        tick; ``early`` as in :meth:`on_target`.
        """
        key = self.keys.grasp
        try:
            msg = message if isinstance(message, GraspMsg) else decode_grasp(message, key)
            if msg.grasp not in self.grasp_set.names:
                raise ProtocolError(
                    f"unknown grasp {msg.grasp!r}; the model has {list(self.grasp_set.names)}", key, msg.seq
                )
            self._check_stamp(key, msg.stamp, msg.seq)
            self._check_seq(key, msg.seq, msg.sender)
        except ProtocolError as exc:
            return self._rejection(exc, key)
        self._remember_seq(key, msg.seq, msg.sender)
        grasp = (msg.grasp, msg.seq)
        self.state = self.state.replace(pending_grasp=grasp)
        self._inbox.since_tick.append(("grasp", grasp))
        self._inbox.last_accepted = self._acknowledgement(key, msg.seq, msg.sender)
        return self.apply_early() if early else None

    def on_reset(self, message: ResetMsg | bytes, now: float) -> dict | None:
        """Start over (a new episode): the state a new loop starts with, bar the counters and the grasp.

        The default IK is built anew (a given one is reset from the next joint state, as
        every tick resets it).

        The next joint state is taken as it is (the robot may have been moved by hand or
        teleported in simulation); the next target starts a new reach. Every sender's
        sequence is forgotten (the reset's own sender keeps its order).
        """
        key = self.keys.reset
        try:
            msg = message if isinstance(message, ResetMsg) else decode_reset(message, key)
            self._check_seq(key, msg.seq, msg.sender)
        except ProtocolError as exc:
            return self._rejection(exc, key)
        s = self.state
        self._forget_tick()
        if self._ik_factory is not None:
            self.ik = self._ik_factory()
        self.state = self._fresh(
            self._new_controller(s.controller.grasp), tick_count=s.tick_count, faults=s.faults, restarts=s.restarts
        )
        self._inbox.seqs.clear()
        self._remember_seq(key, msg.seq, msg.sender)
        self._inbox.last_accepted = self._acknowledgement(key, msg.seq, msg.sender)
        return None

    # -- helpers -------------------------------------------------------------------------------------
    def _frame_kind(self, grasp: str) -> str:
        return "pinch" if grasp in self.config.service.pinch_grasps else "power"

    def _measured_start(self, s: LoopState) -> np.ndarray:
        """Measured joints, with the fingers taken from the last command (so a grip keeps squeezing)."""
        q = _joints(s).positions.copy()
        if s.last_command is not None:
            q[self._c.fingers_idx] = s.last_command[self._c.fingers_idx]
        return q

    def _hand_task(self, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """(p_task_hand, R_task_hand) of the IK's posture."""
        p_world_hand, R_world_hand = self.ik.frame_pose(self._c.hand_frames[frame])
        R_task_world = self._c.R_world_task.T
        return R_task_world @ p_world_hand, R_task_world @ R_world_hand

    def _hand_position(self, frame: str) -> np.ndarray:
        """p_task_hand of the IK's posture."""
        return self._c.R_world_task.T @ self.ik.frame_position(self._c.hand_frames[frame])

    def _fingers_motors(self, q: np.ndarray) -> np.ndarray:
        m = joints_to_motors(q[self._c.fingers_idx])
        return np.clip(m, MOTOR_RANGES_RAD[:, 0], MOTOR_RANGES_RAD[:, 1])

    def apply_early(self) -> dict | None:
        """Mid-reach, apply a new target or grasp as it arrives instead of at the next tick's start.

        Between two ticks the CDS state, the hand speed and the phase do not change, so
        the perturbation computed now is the one the next tick would compute; doing it
        now takes its cost off the reaction time. A target with ``hold``, or one that
        starts a reach, needs the measured state of the next tick and waits for it.
        """
        key = self.keys.target if self.state.pending_target is not None else self.keys.grasp
        try:
            self.state = self._apply_now(self.state)
        except CDSError as exc:  # a perturbation the controller refused (should not happen after validation)
            return self._reject(key, f"could not apply: {exc}")
        except Exception as exc:  # noqa: BLE001 - a failure no check foresaw: the reach is dropped
            self.state = self._dropped(self.state)
            self._forget_tick()
            return self.reject_unhandled(key, exc)
        return None

    def _apply_now(self, s: LoopState) -> LoopState:
        """Mid-reach, ``s`` with its pending message applied (raises CDSError); otherwise ``s``."""
        target, grasp = s.pending_target, s.pending_grasp
        if (target is None and grasp is None) or s.phase != "reaching" or (target is not None and target[2]):
            return s
        s, applied = self._apply(s.replace(pending_target=None, pending_grasp=None), target, grasp, None)
        return s.replace(applied_early=s.applied_early or applied)

    def _apply(self, s: LoopState, target, grasp, q_start: np.ndarray | None) -> tuple[LoopState, bool]:
        """``s`` with a grasp and/or target applied (``q_start``: the measured start, needed unless reaching).

        Also returns True when something changed (False: the same target again, with only the object moved).
        """
        ctrl = copy.copy(s.controller)
        target_seq, grasp_seq = s.applied_seqs
        if grasp is not None:
            name, grasp_seq = grasp
            if s.phase == "reaching":
                ctrl.set_grasp(name)
            else:
                ctrl.grasp = name
        if target is None:
            return s.replace(controller=ctrl, applied_seqs=(target_seq, grasp_seq)), True
        p_world_target, R_world_target, hold, p_world_object, target_seq = target
        s = s.replace(controller=ctrl, applied_seqs=(target_seq, grasp_seq), target_world=p_world_target)
        R_world_task = self._c.R_world_task
        R_task_world = R_world_task.T
        if hold:
            _, R_task_hand = self._hand_task(self._frame_kind(ctrl.grasp))
            held = s.last_command if s.last_command is not None else _needed(q_start)
            fingers = np.array(held[self._c.fingers_idx])
            carry = (R_task_world @ p_world_target, R_task_hand, fingers)
            return s.replace(phase="carrying", carry=carry), True
        # The object's orientation relative to its canonical pose (identity in the world), in the task frame.
        goal = (R_task_world @ p_world_target, R_task_world @ R_world_target @ R_world_task)
        p_task_object = None if p_world_object is None else R_task_world @ p_world_object
        started = s.phase != "reaching"
        if started:
            p_task_hand, R_task_hand = self._hand_task(self._frame_kind(ctrl.grasp))
            ctrl.reset(p_task_hand, R_task_hand, self._fingers_motors(_needed(q_start)), *goal)
            s = s.replace(phase="reaching")
        moved = ctrl.set_target(*goal, object_pos=p_task_object)  # after a reset: the same target, only the object
        return s, started or moved or grasp is not None

    def _safe(self, s: LoopState, q: np.ndarray, now: float) -> np.ndarray:
        """Finite, inside the position limits, within v_max dt of the previous command.

        Next to a recomputed or advanced tick (see :meth:`recompute`) also within v_max x the
        time since the command published less than dt before it, so that two commands close
        in time stay close in space.
        """
        desc = self.desc
        ref = s.last_command if s.last_command is not None else desc.clip(_joints(s).positions)
        if not all_finite(q):
            q = ref.copy()
        q = np.minimum(np.maximum(q, ref - self._c.step), ref + self._c.step)
        if s.stream_ref is not None:
            prev, t_prev = s.stream_ref
            step = desc.velocity * min(self._c.dt, max(0.0, now - t_prev))
            q = np.minimum(np.maximum(q, prev - step), prev + step)
        return np.minimum(np.maximum(q, desc.lower), desc.upper)

    # -- recomputing a tick --------------------------------------------------------------------------
    @property
    def can_recompute(self) -> bool:
        """True when a target or grasp was accepted since a tick that :meth:`recompute` can redo.

        Never in lockstep or with ``recompute_on_message`` off (see :attr:`recomputable`).
        """
        return self._before_tick is not None and bool(self._inbox.since_tick)

    def _fresh_state(self, s: LoopState, now: float) -> bool:
        return s.robot is not None and now - s.robot_arrival <= self.config.service.watchdog_timeout_s

    def recompute(self, now: float) -> TickOutput | None:
        """Redo the last tick at time ``now`` with the targets and grasps accepted since it (real time).

        The tick runs again, as tick number ``tick_count`` again, on the state it started
        from with the latest measured joint state and the messages applied as if they had
        arrived before it. The returned command replaces the last one: within v_max dt of
        the command before it (as any tick), and within v_max x (``now`` - that tick's
        time) of the replaced command. None (and nothing changed) when there is nothing to
        recompute, or the joint state has gone stale (the next tick holds the posture).
        """
        if not (self.can_recompute and self._fresh_state(self.state, now)):
            return None
        t0 = time.perf_counter()
        cur, replay, base = self.state, self._inbox.since_tick, self._before_tick
        assert base is not None  # can_recompute
        s = base.replace(robot=cur.robot, robot_arrival=cur.robot_arrival, faults=cur.faults, restarts=cur.restarts)
        try:
            for kind, value in replay:
                s = s.replace(**{f"pending_{kind}": value})
                s = self._apply_now(s)
        except Exception:  # noqa: BLE001 - refused now though accepted before (should not happen): keep the last tick
            return None
        if cur.last_command is not None:
            s = s.replace(stream_ref=(cur.last_command, cur.command_time))
        out = self._run(s, now, recomputed=True)
        if out.command is not None:  # the next tick, on time, is less than dt after this command
            self.state = self.state.replace(stream_ref=(self.state.last_command, now))
        self._compute_ms = (time.perf_counter() - t0) * 1e3
        return out

    # -- the tick ------------------------------------------------------------------------------------
    def tick(self, now: float, advanced: bool = False) -> TickOutput:
        """One control tick at time ``now`` [s] (monotonic clock) on :attr:`state`; never raises on bad input.

        ``advanced``: the tick runs before its time (real time: a target or grasp came
        and there was no time to recompute the last tick); its command stays within
        v_max x (``now`` - the last command's time) of the last command, not v_max x dt.
        """
        t0 = time.perf_counter()
        s = self.state
        if advanced and s.last_command is not None:
            s = s.replace(stream_ref=(s.last_command, s.command_time))
        out = self._run(s, now, advanced=advanced)
        self._compute_ms = (time.perf_counter() - t0) * 1e3
        return out

    def _run(self, s: LoopState, now: float, **flags) -> TickOutput:
        """:meth:`step` on ``s``: the new state is kept, with ``s`` to redo it from (in real time)."""
        self._inbox.since_tick = []
        self._before_tick = s if self.recomputable and self._fresh_state(s, now) else None
        self.state, out = self.step(s, now, **flags)
        if out.error is not None:
            self._forget_tick()
            self._inbox.last_error = out.error
        return out

    def step(self, s: LoopState, now: float, recomputed: bool = False, advanced: bool = False):
        """The tick as a function: ``(state after, output)`` for state ``s`` at ``now`` [s]; never raises.

        Pure but for the IK, which it uses as a tool (reset from the measured state each tick).
        A failure inside the tick is a fault: the posture is held and the reach dropped.
        """
        try:
            return self._tick(s, now, recomputed, advanced)
        except Exception as exc:  # noqa: BLE001 - whatever fails in a tick, the robot gets a safe command
            return self._fault(s, now, exc)

    def _held(self, s: LoopState) -> np.ndarray:
        """The posture to hold: the last command, or the measured one inside the limits."""
        if s.last_command is not None:
            return s.last_command
        return self.desc.clip(_joints(s).positions)

    def _fault(self, s: LoopState, now: float, exc: BaseException) -> tuple[LoopState, TickOutput]:
        """A tick that failed: hold the posture, drop the reach, report it; the loop goes on."""
        hold = None
        if s.robot is not None:
            held = self._held(s)
            hold = held if all_finite(held) else self.desc.clip(_joints(s).positions)
        after = self._dropped(s.replace(faults=s.faults + 1))
        if hold is not None:  # the next tick keeps to the velocity limits from the held posture
            after = after.with_command(hold, now)
        error = self._error_record(
            self.keys.joint_command,
            f"tick {s.tick_count} failed ({type(exc).__name__}: {excerpt(str(exc), 120)}): holding the posture;"
            " the reach is dropped (send a target to start again)",
            None,
            s.robot.time if s.robot is not None else 0.0,
            fault=True,
        )
        state_seq = s.robot.seq if s.robot is not None else -1
        command = None if hold is None else np.array(hold)
        return after, TickOutput(command, state_seq, self._status(after, now), error=error)

    def _tick(self, s: LoopState, now: float, recomputed: bool, advanced: bool) -> tuple[LoopState, TickOutput]:
        if s.robot is None:
            s = s.replace(tick_count=s.tick_count + 1, phase="waiting")
            return s, TickOutput(None, -1, self._status(s, now))
        if not self._fresh_state(s, now):
            resume = s.phase if s.phase != "holding" else s.resume_phase
            hold = self._held(s)
            s = s.replace(tick_count=s.tick_count + 1, resume_phase=resume, phase="holding")
            s = s.with_command(hold, now)
            return s, TickOutput(np.array(hold), _joints(s).seq, self._status(s, now))
        phase = s.resume_phase if s.phase == "holding" else s.phase
        s = s.replace(tick_count=s.tick_count + 1, phase="idle" if phase == "waiting" else phase)
        q_start = self._measured_start(s)
        self.ik.reset(q_start)
        s, applied = self._apply_pending(s, q_start)
        q, s = self._command(s)
        q = self._safe(s, q, now)
        s = s.with_command(q, now)
        status = self._status(s, now, recomputed, advanced)
        return s, TickOutput(np.array(q), _joints(s).seq, status, applied, recomputed, advanced)

    def _apply_pending(self, s: LoopState, q_start: np.ndarray) -> tuple[LoopState, bool]:
        """``s`` with the target and grasp received since the last tick applied; True when there was one."""
        target, grasp, applied = s.pending_target, s.pending_grasp, s.applied_early
        s = s.replace(pending_target=None, pending_grasp=None, applied_early=False)
        if grasp is None and target is None:
            return s, applied
        try:
            s, changed = self._apply(s, target, grasp, q_start)
        except CDSError as exc:  # a perturbation the controller refused (should not happen after validation)
            self._reject(self.keys.target, f"could not apply: {exc}")
            return s, True
        return s, changed or applied

    def _command(self, s: LoopState) -> tuple[np.ndarray, LoopState]:
        """The phase's joint positions before the safety filter, and the state with the CDS stepped."""
        frame = self._frame_kind(s.controller.grasp)
        if s.phase in ("reaching", "converged"):
            ctrl = copy.copy(s.controller)
            cmd = ctrl.tick(self._hand_position(frame))  # the CDS runs in the task frame
            R_world_task = self._c.R_world_task
            q, ik = self.ik.tick(R_world_task @ cmd.hand_pos, R_world_task @ cmd.hand_rotation, cmd.fingers, frame)
            phase = "converged" if cmd.converged else "reaching"
            return q, s.replace(controller=ctrl, phase=phase, last_ik=ik, alpha_beta=(cmd.alpha, cmd.beta))
        if s.phase == "carrying":
            p_task_hand = self._hand_position(frame)
            # Carrying is not a CDS reach: a straight move at a gentle capped speed, so that
            # the grasp is not shaken loose (the learned reach peaks near 0.5 m/s).
            if s.carry is None:
                raise CDSError("carrying without a carry goal")
            p_task_goal, R_task_hold, fingers_q = s.carry
            to_goal = p_task_goal - p_task_hand
            dist = float(np.linalg.norm(to_goal))
            v = to_goal * min(4.0, self.config.service.carry_speed_m_s / max(dist, 1e-9))
            R_world_task = self._c.R_world_task
            p_world_next = R_world_task @ (p_task_hand + v * self._c.dt)
            q, ik = self.ik.tick(p_world_next, R_world_task @ R_task_hold, None, frame)
            q[self._c.fingers_idx] = fingers_q
            return q, s.replace(last_ik=ik)
        return self._held(s), s  # idle: hold the posture

    def _status(self, s: LoopState, now: float, recomputed: bool = False, advanced: bool = False) -> dict:
        """The status record of state ``s`` (it reports the previous tick's compute time, as documented)."""
        ctrl = s.controller
        robot = s.robot
        status = {
            "tick": s.tick_count,
            "time": robot.time if robot else None,
            "phase": s.phase,
            "grasp": ctrl.grasp,
            "coupled": ctrl.mode == "coupled",
            "mode": ctrl.mode,
            "alpha": s.alpha_beta[0],
            "beta": s.alpha_beta[1],
            "explicit_step": ctrl.explicit if ctrl.mode == "coupled" else None,
            "perturbations": ctrl.n_perturbations,
            "watchdog": s.phase == "holding",
            "rejected": self._inbox.rejected,
            "compute_ms": self._compute_ms,
            "recomputed": recomputed,
            "advanced": advanced,
            "target": s.target_world,
            "target_seq": s.applied_seqs[0],
            "grasp_seq": s.applied_seqs[1],
            "state_seq": robot.seq if robot else None,
            "state_epoch": robot.epoch if robot else None,
            "restarts": s.restarts,
            "faults": s.faults,
        }
        if ctrl.started:
            cds = ctrl.state
            status.update(
                xi_m=cds.xi_m,
                xi_s={"fingers": cds.xi_s[0], "orientation": cds.xi_s[1]},
                converged=cds.converged,
                hand_speed=ctrl.mean_hand_speed,
            )
        if s.last_ik is not None:
            ik = s.last_ik
            status["ik"] = {
                "ok": ik.ok,
                "position_error_m": ik.position_error,
                "orientation_error_rad": ik.orientation_error,
                "message": ik.message,
            }
        return status
