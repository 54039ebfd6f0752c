"""The control loop's driver: the state it holds, the messages it takes, the ticks it runs.

The work is done by pure functions of the state (:mod:`.state`): :mod:`.intake` turns
each message into a typed input or a rejection, :func:`.tick.step` runs a tick on a
state with the inputs accepted since the tick before, and :mod:`.status` reports it.
:class:`ControlLoop` holds what they return: the state after the last message or tick,
the inputs not yet applied, and (in real time) the last tick's start, so that a tick can
be run again with a message that came after it (:meth:`ControlLoop.recompute`: the same
``step`` on the state the tick started from, with the late inputs added).

It is driven by the Zenoh node (:mod:`cds_service.service.transport.node`) and, in
tests, directly. Every bad input is rejected with a reason (an error record for the
errors key) and changes nothing but the rejection count; the loop never raises on input.
"""

from __future__ import annotations

import dataclasses
import difflib
import logging
import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from ...cds.coupling import norm_with_tolerance
from ...cds.grasp_set import GraspSet
from ...config import Config
from ...errors import CDSError, ConfigError
from ...kinematics.body import Body, Reach
from ...kinematics.profile import ArmProfile, RobotProfile, load_profile
from ..protocol import Keys, excerpt
from . import intake
from .state import MAX_SENDERS, PHASES, Input, Intake, KeepOut, LoopSetup, LoopState, TickOutput
from .tick import HandIK, is_fresh
from .tick import step as tick_step

log = logging.getLogger("cds_service.service")

__all__ = ["ControlLoop", "LoopState", "TickOutput", "HandIK", "PHASES", "MAX_SENDERS"]

_TAKE: dict[str, Callable[..., tuple[LoopState, Intake]]] = {
    "joint_state": intake.joint_state,
    "target": intake.target,
    "grasp": intake.grasp,
    "reset": intake.reset,
    "teleop": intake.teleop,
}


def _on(kind: str) -> Callable[[ControlLoop, object, float], dict | None]:
    def on(loop: ControlLoop, message, now: float) -> dict | None:
        return loop.take(kind, message, now).error

    on.__doc__ = f":meth:`take` a {kind} message; its error record, or None."
    return on


#: An IK, or a function of no arguments that makes one (made anew at every reset).
IKLike = HandIK | Callable[[], HandIK]


class ControlLoop:
    """CDS + IK + safety filter for one robot (see the module docstring).

    ``grasp_set`` is the learned grasp set, ``config`` the service's configuration (its
    ``[robot] profile`` names the robot), ``ik`` any :class:`~.tick.HandIK`, or a function of
    no arguments that makes one (default: the ``[ik] solver`` built from ``config``). An IK
    made by a function, the default's included, is made anew at a reset (a solver may keep a
    warm start); an IK given as itself is kept. :attr:`state` is the state after the last
    message or tick, :attr:`setup` what the configuration and the robot fix,
    :attr:`unix_clock` the clock stamps are judged against in real time, and
    :attr:`last_error` the last error record (a rejection or a fault).
    """

    def __init__(self, grasp_set: GraspSet, config: Config | None = None, ik: IKLike | None = None):
        self.config = Config() if config is None else config
        svc = self.config.service
        self.keys = Keys(svc.robot_id)
        dt = 1.0 / svc.rate_hz
        self.profile, self.arm = _robot(self.config, grasp_set)
        self._ik_factory = _ik_factory(ik, self.config, dt)
        self.ik: HandIK = ik if self._ik_factory is None else self._ik_factory()  # type: ignore[assignment]
        if svc.arrival_tolerance_m > 0:
            grasp_set = _with_arrival_tolerance(grasp_set, svc.arrival_tolerance_m)
        self.grasp_set = grasp_set
        self.setup = _setup(self.config, grasp_set, self.keys, self.ik, dt, self.profile, self.arm)
        grasp = svc.initial_grasp or grasp_set.names[0]  # known: _robot checked it
        self.state = LoopState.fresh(self.setup.new_controller(grasp))
        self.unix_clock: Callable[[], float] = time.time
        self.last_error: dict | None = None
        self._inbox: list[Input] = []  # accepted since the last tick, for the next
        self._last: tuple[LoopState, tuple[Input, ...]] | None = None  # the last tick's start and inputs
        self._compute_ms = 0.0
        #: Real time with ``recompute_on_message``: a tick can be run again with a message that came after it.
        self.recomputable = svc.clock == "realtime" and svc.recompute_on_message

    # -- read-only views -----------------------------------------------------------------------------
    dt = property(lambda self: self.setup.dt, doc="Control period [s].")
    desc = property(lambda self: self.setup.desc, doc="The robot description.")
    ws_min = property(lambda self: self.setup.ws_min, doc="Workspace lower corner (world) [m].")
    ws_max = property(lambda self: self.setup.ws_max, doc="Workspace upper corner (world) [m].")
    R_world_task = property(lambda self: self.setup.R_world_task, doc="The task frame's axes in the world.")
    phase = property(lambda self: self.state.phase, doc="The phase, one of :data:`PHASES`.")
    tick_count = property(lambda self: self.state.tick_count, doc="Ticks so far.")
    controller = property(lambda self: self.state.controller, doc="The CDS controller of the reach.")
    faults = property(lambda self: self.state.faults, doc="Ticks that failed and held the posture.")
    restarts = property(lambda self: self.state.restarts, doc="Joint-state senders seen to restart.")
    rejected = property(lambda self: self.state.rejected, doc="Messages rejected.")
    state_time = property(lambda self: self.state.time, doc="Time [s] of the latest joint state (0 before).")
    last_compute_s = property(lambda self: self._compute_ms * 1e-3, doc="Compute time [s] of the last tick.")

    @property
    def last_command(self) -> np.ndarray | None:
        """The last command (joint positions [rad], canonical order), or None."""
        return None if self.state.last_command is None else self.state.last_command.copy()

    # -- inputs --------------------------------------------------------------------------------------
    def take(self, kind: str, message, now: float) -> Intake:
        """Take a message of ``kind`` ("joint_state", "target", "grasp", "reset", "teleop"), decoded or as wire bytes.

        ``now`` is its arrival [s, monotonic]. A target or grasp waits for the next tick;
        the returned :class:`~.state.Intake` holds its acknowledgement or its error record.
        """
        self.state, got = _TAKE[kind](self.setup, self.state, message, now, self.unix_clock())
        if got.error is not None:
            self.last_error = got.error
        if got.input is not None:
            self._inbox.append(got.input)
        if got.dropped:  # a restarted robot or a reset: nothing before it is applied or run again
            self._inbox, self._last = [], None
        if kind == "reset" and got.error is None and self._ik_factory is not None:
            self.ik = self._ik_factory()
        return got

    def on_joint_state(self, message, now: float) -> dict | None:
        """:meth:`take` a joint state; its error record, or None (``on_target``, ``on_grasp``, ``on_reset``: alike)."""
        return self.take("joint_state", message, now).error

    on_target = _on("target")
    on_grasp = _on("grasp")
    on_reset = _on("reset")

    def reject_invalid(self, key: str, reason: str, seq: int | None = None) -> dict:
        """The error record for a message refused before it reached the loop (a ROS message that is not one)."""
        self.state, got = intake.rejection(self.state, key, reason, seq, self.unix_clock())
        assert got.error is not None
        self.last_error = got.error
        return got.error

    def reject_unhandled(self, key: str, exc: BaseException) -> dict:
        """The error record for a message whose handling failed unexpectedly (counted as a rejection)."""
        reason = f"could not handle the message ({type(exc).__name__}: {excerpt(str(exc), 120)})"
        return self.reject_invalid(key, reason)

    # -- ticks ---------------------------------------------------------------------------------------
    @property
    def can_recompute(self) -> bool:
        """True when a target or grasp was accepted since a tick that :meth:`recompute` can run again."""
        return self._last is not None and bool(self._inbox)

    def recompute(self, now: float) -> TickOutput | None:
        """Run the last tick again at ``now`` with the inputs accepted since it added to its own (real time).

        :func:`~.tick.step` on the state the tick started from, with the latest joint state;
        the command replaces the last one. None (nothing changed) when there is nothing to
        run again or the joint state has gone stale.
        """
        if self._last is None or not self._inbox or not is_fresh(self.setup, self.state, now):
            return None
        t0 = time.perf_counter()
        (before, applied), cur = self._last, self.state
        kept = ("robot", "robot_arrival", "faults", "restarts", "rejected", "seqs")
        s = before.replace(**{f: getattr(cur, f) for f in kept})
        if cur.last_command is not None:
            s = s.replace(stream_ref=(cur.last_command, cur.command_time))
        out = self._run(s, (*applied, *self._inbox), now, recomputed=True)
        if out.command is not None:  # the next tick, on time, is less than dt after this command
            self.state = self.state.replace(stream_ref=(self.state.last_command, now))
        self._compute_ms = (time.perf_counter() - t0) * 1e3
        return out

    def tick(self, now: float, advanced: bool = False) -> TickOutput:
        """One control tick at ``now`` [s, monotonic] with the inputs accepted since the last; never raises.

        ``advanced``: the tick runs before its time (real time: a target or grasp came and
        there was no time to run the last tick again); its command stays within v_max x
        (``now`` - the last command's time) of the last command, not v_max x dt.
        """
        t0 = time.perf_counter()
        s = self.state
        if advanced and s.last_command is not None:
            s = s.replace(stream_ref=(s.last_command, s.command_time))
        out = self._run(s, tuple(self._inbox), now, advanced=advanced)
        self._compute_ms = (time.perf_counter() - t0) * 1e3
        return out

    def step(self, s: LoopState, inputs: Sequence[Input] = (), now: float = 0.0, **flags):
        """:func:`.tick.step` with this loop's setup and IK, the Unix clock and the last compute time."""
        unix_now = self.unix_clock()
        return tick_step(self.setup, self.ik, s, inputs, now, unix_now=unix_now, compute_ms=self._compute_ms, **flags)

    def _run(self, s: LoopState, inputs: tuple[Input, ...], now: float, **flags) -> TickOutput:
        self._inbox = []
        self._last = (s, inputs) if self.recomputable and is_fresh(self.setup, s, now) else None
        self.state, out = self.step(s, inputs, now, **flags)
        _log_watchdog(s, self.state, now, self.config.service.watchdog_timeout_s)
        if out.error is not None:
            self.last_error = out.error
            self._last = None if out.error.get("fault") else self._last
        return out


def _robot(config: Config, grasp_set: GraspSet) -> tuple[RobotProfile, ArmProfile]:
    """The configured robot profile and arm (:func:`check_model` first)."""
    check_model(config, grasp_set)
    profile = load_profile(config.robot.profile)
    return profile, profile.arm(config.service.side)


def check_model(config: Config, grasp_set: GraspSet) -> None:
    """Raise ConfigError with every problem :func:`model_problems` finds, in one message."""
    problems = model_problems(config, grasp_set)
    if len(problems) == 1:
        raise ConfigError(problems[0])
    if problems:
        head = f"{len(problems)} problems with the configuration and the grasp set:"
        raise ConfigError("\n  ".join([head, *problems]))


def model_problems(config: Config, grasp_set: GraspSet) -> list[str]:
    """What keeps ``config`` from running ``grasp_set`` on its robot, one line a problem (empty: nothing).

    The robot's profile and arm (``[service] side``), the grasp set's hand against the
    arm's (its finger motors), and every grasp the configuration names
    (``initial_grasp``, ``rise_skip_grasps``, ``pinch_grasps``) against the grasp set
    (and, for the lift's and the frame's lists, the profile's grasps: a list may name a
    grasp of the robot that this grasp set lacks). ``cds config --check F --model M`` and
    the service's start report the same lines.
    """
    try:
        profile = load_profile(config.robot.profile)
        arm = profile.arm(config.service.side)
    except CDSError as exc:
        return [f"[robot] profile = {config.robot.profile!r}, [service] side = {config.service.side!r}: {exc}"]
    robot, names, problems = profile.name, grasp_set.names, []
    defaults = type(config.service)()
    wrong = [n for n in names if len(grasp_set[n].final_fingers) != arm.hand.n_motors]
    if wrong:
        n = len(grasp_set[wrong[0]].final_fingers)
        problems.append(
            f"the grasp set's grasps {wrong} have {n} finger motors; robot {robot!r} (arm {arm.name!r}) has"
            f" {arm.hand.n_motors} ({', '.join(arm.hand.motors)}): learn the grasp set from its demonstrations"
        )
    if config.service.initial_grasp and config.service.initial_grasp not in names:
        problems.append(
            f"[service] initial_grasp = {config.service.initial_grasp!r}: no such grasp in the grasp set"
            + _nearest(config.service.initial_grasp, names)
        )
    for key in ("rise_skip_grasps", "pinch_grasps"):
        listed = getattr(config.service, key)
        if listed == getattr(defaults, key):
            continue  # the default names a grasp a robot may not have: it is no one's mistake
        for name in listed:
            if name not in names and name not in profile.grasps:
                problems.append(
                    f"[service] {key} = {listed}: no grasp {name!r} in the grasp set ({', '.join(names)})"
                    f" or in the profile of robot {robot!r} ({', '.join(profile.grasps)})"
                    + _nearest(name, [*names, *profile.grasps])
                )
    return problems


def _nearest(name: str, known) -> str:
    """``: did you mean ...?`` for the grasps nearest ``name`` (whole, or its start: "powr" is "power_..."), else the list."""
    known = list(dict.fromkeys(known))

    def score(k: str) -> float:
        whole = difflib.SequenceMatcher(None, name, k).ratio()
        return max(whole, difflib.SequenceMatcher(None, name, k[: len(name) + 1]).ratio())

    best = max(map(score, known), default=0.0)
    near = [k for k in known if score(k) == best]
    if best < 0.75:
        return f"; its grasps: {', '.join(known)}"
    return f": did you mean {near[0]!r}?" if len(near) == 1 else f": did you mean one of {', '.join(map(repr, near))}?"


def _setup(
    config: Config, grasp_set: GraspSet, keys: Keys, ik: HandIK, dt: float, profile: RobotProfile, arm: ArmProfile
) -> LoopSetup:
    svc = config.service
    desc = ik.description
    body = Body(profile, desc)  # the body's parts (when the profile has them) and the arm's reach
    qp = desc.groups(arm)["qp"].tolist()
    hand_frames = {kind: ik.frame_name(kind) for kind in ("power", "pinch")}
    return LoopSetup(
        config=config,
        grasp_set=grasp_set,
        keys=keys,
        desc=desc,
        dt=dt,
        hand=arm.hand,
        fingers_idx=desc.index(arm.hand.joints),
        step=desc.velocity * dt,
        R_world_task=_rot_z(svc.task_frame_yaw_deg),
        hand_frames=hand_frames,
        ws_min=np.array(svc.workspace_min),
        ws_max=np.array(svc.workspace_max),
        keep_out=KeepOut(
            body if profile.body else None,
            arm.name,
            svc.body_margin_m,
            profile.scene if svc.scene_table else None,
            svc.table_margin_m,
            tuple(Reach(body, f, qp) for f in hand_frames.values() if body.has_frame(f)),  # a test IK's frames: none
            svc.reach_tolerance_m,
        ),
        postures=dict(profile.grasps),
    )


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


def _ik_factory(ik, config: Config, dt: float) -> Callable[[], HandIK] | None:
    """What makes the loop's IK (at the start and at a reset); None for an IK given as itself."""
    if ik is None:
        return lambda: _default_ik(config, dt)
    if callable(ik) and not hasattr(ik, "solve"):
        return ik
    return None


def _default_ik(config: Config, dt: float) -> HandIK:
    """The configured ``[ik] solver`` for the configured robot and arm."""
    from ...kinematics.goal import IKSettings

    ik = config.ik
    settings = IKSettings(
        dt=dt,
        position_weight=ik.position_weight,
        orientation_weight=ik.orientation_weight,
        posture_weight=ik.posture_weight,
        side=config.service.side,
        avoid=ik.avoid,
        body_margin=ik.body_margin_m,
        table_margin=ik.table_margin_m,
        table=config.service.scene_table,
    )
    if ik.solver == "dls":
        from ...kinematics.dls import DLSIK  # pinocchio: only when it is chosen

        return DLSIK(settings, profile=config.robot.profile)
    from ...kinematics.ik import WholeBodyIK  # placo: only when it is chosen

    return WholeBodyIK(settings, profile=config.robot.profile)


def _log_watchdog(before: LoopState, after: LoopState, now: float, timeout_s: float) -> None:
    """Log the watchdog's hold once as it starts, with its reason, and once as it ends."""
    if after.phase == "holding" and before.phase != "holding":
        age = now - after.robot_arrival
        log.warning(
            "watchdog: no joint state for %.2f s (timeout %g s): holding the last command until the robot streams again",
            age,
            timeout_s,
        )
    elif before.phase == "holding" and after.phase != "holding":
        log.info("watchdog: joint states again; %s", after.phase)
