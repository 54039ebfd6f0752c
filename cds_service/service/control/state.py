"""The control core's values: what the configuration fixes, the loop's state, its inputs and outputs.

All of them are immutable: a message taken (:mod:`.intake`) or a tick run (:mod:`.tick`)
makes a new state and leaves the old one as it was, so a tick can be run again on the
state it started from.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ...cds.grasp_set import CDSController, GraspSet
from ...cds.model import Rise
from ...config import Config
from ...kinematics.body import Body, Reach, below_table
from ...kinematics.profile import HandMap, Scene
from ...kinematics.robot_model import RobotDescription
from ..protocol import JointState, Keys

__all__ = [
    "PHASES",
    "MAX_SENDERS",
    "KeepOut",
    "LoopSetup",
    "LoopState",
    "TargetIn",
    "GraspIn",
    "TeleopIn",
    "Teleop",
    "Input",
    "Intake",
    "TickOutput",
    "IKReport",
    "without_reach",
]

#: Senders whose last ``seq`` is remembered per key (the least recently heard is forgotten first).
MAX_SENDERS = 64

#: idle (no target yet), reaching (CDS running), converged (CDS at rest on the target),
#: carrying (moving with the grasp held), holding (watchdog: joint state too old), waiting (no joint state yet),
#: blocked (a reach held back), teleop (the hand on the operator's pose and closure, no CDS).
PHASES = ("waiting", "idle", "reaching", "converged", "carrying", "holding", "blocked", "teleop")


class IKReport(Protocol):
    """What a tick keeps of the IK's status (:class:`~cds_service.kinematics.ik.IKStatus` is one)."""

    ok: bool
    position_error: float
    orientation_error: float
    message: str


def _mm(v: np.ndarray) -> list[float]:
    """A point [m] to a tenth of a millimetre, as the models query publishes it."""
    return [round(float(x), 4) for x in v]


@dataclass(frozen=True, eq=False)
class KeepOut:
    """The places a target is refused in: inside the robot's body, or over the table below its top.

    Attributes:
        body: The profile's body parts (None: the profile describes none).
        arm: The reaching arm, whose own parts are left out.
        body_margin: How far outside a part a target must be [m].
        scene: The scene whose table is kept out of (None: no table).
        table_margin: How far above the table's top a target must be [m].
        reach: The hand frames' reach from the arm's base (none: not checked); a target every
            one of them surely stops more than ``reach_tolerance`` [m] short of is refused.
    """

    body: Body | None
    arm: str
    body_margin: float
    scene: Scene | None
    table_margin: float
    reach: tuple[Reach, ...] = ()
    reach_tolerance: float = 0.02

    def describe(self) -> dict:
        """What the models query says of it: the parts at the home posture (but the arm's own), the table.

        :func:`~cds_service.kinematics.body.clear_of` reads it back.
        """
        parts = [] if self.body is None else [c for c in self.body.capsules() if c.arm != self.arm]
        table = None
        if self.scene is not None:
            table = {
                "centre": list(self.scene.table_centre),
                "half": list(self.scene.table_half[:2]),
                "top_z": self.scene.table_top_z,
                "margin_m": self.table_margin,
            }
        reach = None
        if self.reach:
            reach = {
                "tolerance_m": self.reach_tolerance,
                "frames": [
                    {"frame": r.frame, "centre": _mm(r.centre()), "radius": round(r.radius, 4)} for r in self.reach
                ],
            }
        return {
            "body": {
                "margin_m": self.body_margin,
                "parts": [{"name": c.name, "a": _mm(c.a), "b": _mm(c.b), "radius": c.radius} for c in parts],
            },
            "table": table,
            "reach": reach,
        }

    def reason(self, p: np.ndarray, q: np.ndarray | None) -> str | None:
        """Why target ``p`` [m] cannot be taken with the robot at ``q`` (None: home), or None: it can."""
        where = f"target {np.round(p, 4).tolist()}"
        if self.body is not None:
            part = self.body.part_at(p, q, self.body_margin, self.arm)
            if part is not None:
                inside = part[1] - self.body_margin  # below the part's surface [m]; <= 0: in the margin only
                how = (
                    f"{1e3 * inside:.0f} mm inside it"
                    if inside > 0.0
                    else f"{-1e3 * inside:.0f} mm from it, within the {1e3 * self.body_margin:.0f} mm margin"
                )
                return f"{where} is inside the robot's body ({part[0]}): {how}"
        if self.scene is not None and below_table(self.scene, p, self.table_margin):
            return (
                f"{where} is below the table top (z {self.scene.table_top_z:g} m, margin"
                f" {1e3 * self.table_margin:.0f} mm)"
            )
        if self.reach:
            short, nearest = min(((r.short(p, q), r) for r in self.reach), key=lambda t: t[0])
            if short > self.reach_tolerance:
                return (
                    f"{where} is out of reach: the hand stops at least {1e3 * short:.0f} mm short of it (the arm"
                    f" reaches {nearest.radius:.3f} m from its base at {_mm(nearest.centre(q))})"
                )
        return None


@dataclass(frozen=True, eq=False)
class LoopSetup:
    """What the configuration, the grasp set and the robot fix once: models, indices, limits, frames.

    Attributes:
        config: The service configuration.
        grasp_set: The learned grasps (with the configured arrival tolerance).
        keys: The robot's Zenoh keys (the error records name them).
        desc: The robot description (joint order, limits, velocity limits).
        dt: The control period [s].
        hand: The controlled hand's motors and how they drive its finger joints (the robot profile's).
        fingers_idx: The controlled hand's finger joints in ``desc``'s order (``hand.joints``).
        step: Velocity limit x dt per joint [rad].
        R_world_task: The task frame's axes in the world.
        hand_frames: The IK frame of each hand kind ("power", "pinch").
        ws_min, ws_max: The workspace's corners (world) [m].
        keep_out: What a target must keep out of, besides the workspace's outside: the robot's body
            and the scene's table (:class:`KeepOut`).
        postures: The robot profile's grasp postures by name (teleoperation's closure runs along them).
    """

    config: Config
    grasp_set: GraspSet
    keys: Keys
    desc: RobotDescription
    dt: float
    hand: HandMap
    fingers_idx: np.ndarray
    step: np.ndarray
    R_world_task: np.ndarray
    hand_frames: dict[str, str]
    ws_min: np.ndarray
    ws_max: np.ndarray
    keep_out: KeepOut | None = None
    postures: dict = field(default_factory=dict)

    def frame_kind(self, grasp: str) -> str:
        """The hand kind a grasp is controlled by."""
        return "pinch" if grasp in self.config.service.pinch_grasps else "power"

    def new_controller(self, grasp: str) -> CDSController:
        """A CDS controller of ``grasp``, configured as the service is, with no reach yet."""
        svc = self.config.service
        return CDSController(
            self.grasp_set,
            grasp,
            dt=self.dt,
            epsilon=svc.epsilon,
            coupled=svc.coupled,
            explicit_step=svc.explicit_step,
            clocked=svc.clocked,
            speed_scale=svc.speed_scale,
            gains=tuple(svc.gains) if svc.gains else None,
            rise=Rise(0.0 if grasp in svc.rise_skip_grasps else svc.rise_gain, svc.rise_below_m, svc.rise_beyond_m),
        )


@dataclass(frozen=True, eq=False)
class TargetIn:
    """An accepted target, in the world frame: where the hand goes, how it is turned, and the object."""

    position: np.ndarray
    rotation: np.ndarray
    hold: bool = False
    object: np.ndarray | None = None
    seq: int | None = None


@dataclass(frozen=True)
class GraspIn:
    """An accepted grasp selection."""

    grasp: str
    seq: int | None = None


@dataclass(frozen=True)
class TeleopIn:
    """An accepted teleoperation message.

    The grasp frame's pose (world; rotation None: keep the hand's), the finger motors its
    closure gives, the grasp; ``active`` False leaves teleoperation.
    """

    position: np.ndarray | None
    rotation: np.ndarray | None
    motors: np.ndarray | None
    grasp: str
    closure: float = 0.0
    active: bool = True
    seq: int | None = None


@dataclass(frozen=True)
class Teleop:
    """Teleoperation in progress: the goal the IK follows, since when [s, the robot's clock], and whether it went stale."""

    position: np.ndarray
    rotation: np.ndarray
    motors: np.ndarray
    kind: str
    closure: float
    since: float
    stale: bool = False


#: What a tick applies: the targets, grasps and teleoperation messages accepted since the tick before.
Input = TargetIn | GraspIn | TeleopIn


@dataclass(frozen=True, eq=False)
class LoopState:
    """Everything a tick reads and changes. Immutable: each tick and each message makes a new one.

    The controller is held as a value: whoever changes it changes a copy
    (``copy.copy``; its steps rebind its fields and never write into them, which
    ``tests/test_loop_state.py`` checks), so an earlier state is never altered.

    Attributes:
        controller: The CDS of the reach.
        phase: One of :data:`PHASES`; ``resume_phase`` is the phase the watchdog interrupted.
        tick_count: Ticks so far.
        robot: The latest accepted joint state (None: none yet), arrived at ``robot_arrival`` [s].
        last_command: The last command (read-only), computed at ``command_time`` [s];
            ``stream_ref`` the (command, time) the next command must also keep to (a tick
            run again or early: see :func:`~cds_service.service.control.tick.step`).
        carry: While carrying: (p_task_goal, R_task_hand to hold, finger joints).
        target_world: The last applied target position (world); ``applied_seqs`` the seqs
            of the last applied target and grasp.
        last_ik: The last IK status; ``alpha_beta`` the last tick's gains.
        blocked_watch: While the IK holds a reach back (the body, the table, the joints' limits):
            (the robot's time it began [s], the hand's distance to the target then [m]);
            ``blocked`` why the reach ended in phase ``blocked`` (None: it did not).
        stall_watch: While reaching: (the robot's time the window began [s], the hand's distance
            to the target then [m], how far the master asked the hand to move since [m]);
            ``stalled`` what the last full window found when the hand did not follow (None: it did).
        teleop: In phase ``teleop``, the operator's goal (:class:`Teleop`; None otherwise).
        faults, restarts, rejected: Ticks that failed, joint-state senders seen to restart,
            messages rejected.
        seqs: The last ``seq`` of each (key, sender), least recently heard first (at most
            :data:`MAX_SENDERS`): the per-sender order.
        pending: Inputs a tick could not apply yet (no joint state, or a stale one): the
            next tick with a fresh joint state applies them before its own.
    """

    controller: CDSController
    phase: str = "waiting"
    resume_phase: str = "idle"
    tick_count: int = 0
    robot: JointState | None = None
    robot_arrival: float = -math.inf
    last_command: np.ndarray | None = None
    command_time: float = -math.inf
    stream_ref: tuple[np.ndarray, float] | None = None
    carry: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    target_world: np.ndarray | None = None
    applied_seqs: tuple[int | None, int | None] = (None, None)
    last_ik: IKReport | None = None
    blocked_watch: tuple[float, float] | None = None
    blocked: str | None = None
    stall_watch: tuple[float, float, float] | None = None
    stalled: str | None = None
    teleop: Teleop | None = None
    alpha_beta: tuple[float, float] = (1.0, 1.0)
    faults: int = 0
    restarts: int = 0
    rejected: int = 0
    seqs: tuple[tuple[tuple[str, str], int], ...] = ()
    pending: tuple[Input, ...] = ()

    @classmethod
    def fresh(cls, controller: CDSController, **kept) -> LoopState:
        """The state of a loop with ``controller`` and no reach; ``kept``: fields carried over."""
        return cls(controller, alpha_beta=(controller.alpha, controller.beta), **kept)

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

    @property
    def time(self) -> float:
        """Time [s] of the latest accepted joint state (0 before the first)."""
        return self.robot.time if self.robot is not None else 0.0


_LOOP_STATE_FIELDS = frozenset(f.name for f in dataclasses.fields(LoopState))


@dataclass(frozen=True)
class Intake:
    """What taking one message gives besides the new state.

    Attributes:
        input: A target or grasp for the next tick (None: nothing to apply).
        accepted: Its acknowledgement, to publish (None: not accepted, or nothing to acknowledge).
        error: The error record of a rejected message (None: accepted).
        dropped: The reach was dropped (a restarted robot, a reset): nothing before it can be run again.
    """

    input: Input | None = None
    accepted: dict | None = None
    error: dict | None = None
    dropped: bool = False


@dataclass(frozen=True)
class TickOutput:
    """One tick's outputs: the command to publish (None: publish nothing) and the status record.

    ``applied`` is True on a tick that applied a target or grasp message (its status is
    worth publishing at once); ``recomputed`` on a tick run again with messages that came
    after it (its command replaces the last one); ``advanced`` on a tick run before its
    time; ``error`` is the error record of a tick that failed (a fault: the command holds
    the posture) or of a message it could not apply.
    """

    command: np.ndarray | None
    state_seq: int
    status: dict
    applied: bool = False
    recomputed: bool = False
    advanced: bool = False
    error: dict | None = None


def without_reach(setup: LoopSetup, s: LoopState) -> LoopState:
    """``s`` without its reach and command stream (the next tick holds the measured posture)."""
    phase = s.phase if s.phase in ("waiting", "idle") else "idle"
    kept = {f: getattr(s, f) for f in ("tick_count", "robot", "robot_arrival", "target_world", "applied_seqs")}
    counters = {f: getattr(s, f) for f in ("faults", "restarts", "rejected", "seqs")}
    return LoopState.fresh(setup.new_controller(s.controller.grasp), phase=phase, **kept, **counters)
