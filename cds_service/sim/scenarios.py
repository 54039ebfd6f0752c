"""The paper's perturbation experiments, run in simulation against the service.

Each trial: place the object (randomised) on its stand, put the robot at a home
posture behind and above it (as the demonstrations start), start a new episode
on the service, select the grasp, send the target, and step in lockstep until
the CDS converges; then lift the object 10 cm with the grasp held and hold it.

Scenarios (Shukla & Billard 2011, Sec. V), each with the sentence of the paper it follows:

- ``reach``: the same reach with no perturbation, the control that shows what a
  perturbation costs each mode ("The robot starts moving towards a fixed target").
- ``target_jump`` (Figs. 10-11): "a fixed target which is suddenly shifted to the
  right just before the completion of the task". The jump comes in the closing
  phase, with the hand 2-3.5 cm from the object (after the demonstrations'
  aperture peak, about 5 cm out), and moves the object 7-9 cm in the table's plane
  along the robot profile's ``scene.jump_direction`` (the iCub's: across the cylinder's
  axis, towards the robot), so that the hand's new distance lies beyond the peak: the
  coupled fingers must re-open. The object goes only where no link of the robot is
  within ``clearance_m`` (10 mm) of it; a jump that cannot be made so is refused.
- ``falling_object`` (Fig. 12): "the object is made to reappear at another
  location, however not supported against gravity so that it starts falling.
  This requires a fast adaptation from palm-down to palm-up grasp". Just before
  the hand arrives (hand within 10-14 cm), the ball is tossed from 30 cm in front,
  at full gravity (no scaling anywhere), on an arc that brings it down 4-7 cm aside
  of where it rested after ``flight_s`` (1.2 s by default, an arc 1.7 m high that
  lands at about 6 m/s: the palm's half turn alone takes 0.72-0.86 s at the joint
  velocity limits, ``cds bench turn``); the grasp switches to ``power_palm_up``.
  The ball is a foam ball (:data:`~cds_service.sim.world.OBJECTS`). As in Kim et
  al.'s catching, the arm goes to where it will intercept the ball, predicted from
  the ball's observed flight (:class:`~cds_service.sim.interception.BallisticPredictor`,
  refined every tick; the target is sent again when the prediction moves by more than
  5 mm), and the fingers and the palm follow the ball's time to arrival (the target
  message's ``object`` field, :data:`APPROACH_M_S`). The interception point puts the
  grasp axis ``CATCH_BEHIND_AXIS_M`` (1.5 cm) beyond the ball's line of fall, so the
  ball lands in the cup of the palm.
- ``pinch_to_power`` (Fig. 13): "change the target object while the robot goes
  for the pinch grasp". The reach starts as a pinch on the small cube; when the
  hand is within 8-12 cm the object is changed, in place, for the larger cylinder
  and the grasp switches to ``power_palm_down``. The power grasp needs the larger
  aperture (the smaller index proximal joint), so the coupled fingers re-open.
- ``held_hand``: a temporal perturbation ("this order needs to be maintained under
  spatial, temporal and grasp-type perturbations", Sec. III-B). When the hand is
  within 8-12 cm, the hand is held in place for 0.6-1.0 s (a fixed constraint,
  stronger than the arm: the profile's ``held_force_n``, 5 kN by default; at 500 N
  the iCub's arm dragged its held hand 5-6 cm on towards the object and the Panda's
  11 cm), then released; the fingers have to wait for it.

Every perturbation's instant and size are parameters (:class:`ScenarioParams`),
with the values above as defaults. Each scenario is a class of
:mod:`cds_service.sim.perturbations` (its start, draws, perturbation and own measures);
:class:`ScenarioRunner` runs what every trial shares.

Recorded every tick: the hand's aperture (from the fingers alone, across the grasp
the trial ends with and by that one formula all trial, so a switch of grasp cannot
move it: the thumb-index tip distance for a pinch, the opening across the grasp axis
for a power grasp; see ``_kind``), the profile's re-opening joint (the iCub's index proximal), the
palm's angle from facing up, and whether the service's last slave step was Algorithm
1's explicit one. After an onset: the re-opening (the largest rise of the aperture
[mm] and the largest drop of the index proximal joint [rad] within 0.5 s, and the
delay to the start of the rise, the first tick 1 mm above the aperture at the
onset): fingers that do not move re-open by zero. For the ball: the time the palm
came within 30 deg of facing up, against the ball's first contact with the hand.

Success: the object ends up raised >= 5 cm above where it rested and stays so
for 1 s, touching neither table nor stand. Premature closure: the
aperture drops below the object's size while the hand is still more than 2 cm
from it, before it first reaches it (watched from the onset on, from the start
in ``reach`` and ``falling_object``). Time to grasp: from the start of the reach
to the CDS's convergence. A trial ends early, as a failure, when the object
falls off its stand (or, for the ball, past the hand onto the table) without
touching the hand: where the hand is going there is then nothing to grasp; and
when the hand stalls short of the object (it moved less than 2 mm in 0.5 s,
outside a held-hand hold, and not for the ball, which the hand waits for: closed
fingers pushing on the object). The lift is
tried after either, as after a convergence, when the object is within 5 cm of
the hand. A trial whose object ends off the table (knocked off, or dropped; it comes
to rest on the floor, the scene's ``floor_z``) says so in its note.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import CDSError
from ..kinematics.ik import IKSettings, WholeBodyIK
from ..kinematics.profile import Scene
from ..service.protocol import decode_reply
from .client import SimClient
from .perturbations import (
    APPROACH_M_S,
    CATCH_BEHIND_AXIS_M,
    PARAMETERS,
    SCENARIO_TYPES,
    Draws,
    Scenario,
    ScenarioParams,
)
from .world import OBJECTS

__all__ = [
    "SCENARIOS",
    "MODES",
    "as_mode",
    "ScenarioParams",
    "scenario_params",
    "PARAMETERS",
    "reopening",
    "APPROACH_M_S",
    "CATCH_BEHIND_AXIS_M",
    "Draws",
    "TrialResult",
    "ScenarioRunner",
]

#: The service's modes: the CDS, and the two baselines it is measured against.
MODES = ("coupled", "uncoupled", "clocked")


def as_mode(mode: str | bool) -> str:
    """One of :data:`MODES` (a bool says coupled or uncoupled); CDSError for anything else."""
    if isinstance(mode, bool):
        return "coupled" if mode else "uncoupled"
    if mode not in MODES:
        raise CDSError(f"unknown mode {mode!r}; choose one of {list(MODES)}")
    return mode


#: The scenarios' names (each one a class of :mod:`cds_service.sim.perturbations`).
SCENARIOS = tuple(SCENARIO_TYPES)


def scenario_params(scenario: str, scene: Scene | None = None, /, **overrides) -> ScenarioParams:
    """``scenario``'s parameters: its defaults, the robot's own, then ``overrides``.

    The robot's own are ``scene``'s (its profile's ``[scene.scenarios.NAME]``); ``overrides`` are
    names of :class:`ScenarioParams`' fields.
    """
    if scenario not in SCENARIO_TYPES:
        raise CDSError(f"unknown scenario {scenario!r}; choose one of {list(SCENARIO_TYPES)}")
    unknown = sorted(set(overrides) - set(PARAMETERS))
    if unknown:
        raise CDSError(f"unknown scenario parameter(s) {unknown}; choose from {list(PARAMETERS)}")
    params = replace(ScenarioParams(), **SCENARIO_TYPES[scenario].defaults)
    own = scene.scenarios.get(scenario, {}) if scene is not None else {}
    if own:
        where = f"the robot profile's scene.scenarios.{scenario}"
        bad = sorted(set(own) - set(PARAMETERS))
        if bad:
            raise CDSError(f"{where}: unknown parameter(s) {bad}; choose from {list(PARAMETERS)}")
        try:
            params = replace(params, **own)
        except CDSError as exc:
            raise CDSError(f"{where}: {exc}") from None
    return replace(params, **overrides)


_REOPEN_WINDOW_S = 0.5
_REOPEN_START_M = 0.001
#: Animation frames: their size [px] and the time between them [s] (``ScenarioRunner.run(frames=...)``).
FRAME_SIZE = (480, 360)
FRAME_EVERY_S = 0.1
#: The animation's camera: its distance from the hand and object [m], and how far it follows them a frame.
FRAME_DISTANCE_M = 0.3
FRAME_FOLLOW = 0.4
#: The aperture is kept from this long before the onset to this long after it [s] (the Fig. 11 plot).
APERTURE_WINDOW_S = (0.3, 0.8)
_REACH_TIMEOUT_S = 5.0
#: A reach whose hand moved less than _STALL_M in _STALL_S, short of the object, has stalled (it ends there).
_STALL_S = 0.5
_STALL_M = 0.002
_LIFT_S = 0.9  # then the hold: the hand goes on rising towards the 10 cm goal
_HOLD_S = 1.0
_ARRIVED_M = 0.02
_FELL_M = 0.02  # an object this far below where it rested has fallen off its stand


@dataclass
class TrialResult:
    """One trial's outcome and, when recorded, its time series."""

    scenario: str
    coupled: bool
    seed: int
    mode: str = "coupled"
    success: bool = False
    premature_closure: bool = False
    converged: bool = False
    #: When the hand took the object for good [s from the start]: the first tick from which the hand
    #: held it (:meth:`~cds_service.sim.world.SimWorld.gripped`: touched by both sides of the hand, or
    #: carried by the hand alone) to the end of the hold, gaps under :data:`GRIP_GAP_S` bridged; only
    #: for a trial that lifted and held its object (None otherwise). The same physical event in every mode.
    time_to_grasp_s: float | None = None
    #: When the service said the judged reach converged [s from the start] (None: it did not).
    converged_s: float | None = None
    onset_s: float | None = None
    #: The drawn perturbation: the hand's distance at the onset [m], the jump [m], the ball's flight [s],
    #: how long the held hand was held [s].
    onset_m: float | None = None
    jump_m: float | None = None
    flight_s: float | None = None
    hold_s: float | None = None
    #: The gain c = alpha beta the service used after the perturbation (its status, 3 ticks on).
    c_predicted: float | None = None
    #: The hand's measured mean speed from the start of the reach to the onset [m/s] (what c is predicted from).
    speed_before_m_s: float | None = None
    lifted_m: float = 0.0
    note: str = ""
    reopen_mm: float | None = None
    reopen_rad: float | None = None
    reopen_delay_s: float | None = None
    #: The profile's threshold on ``reopen_rad`` for a re-opening, in the joint's units (the iCub: 0.05 rad).
    reopen_at_least: float | None = None
    #: The aperture's largest rise [mm] in the same window, but only until the hand first touches the
    #: object after the onset: what the fingers did before the object could push them open.
    reopen_free_mm: float | None = None
    ticks_after_onset: int = 0
    explicit_ticks: int = 0
    palm_up_s: float | None = None
    first_contact_s: float | None = None
    #: The robot's link that touched the object first after the onset (the one pressing hardest, if several
    #: touched in that step), and the summed normal force of that step's contacts [N].
    first_contact_link: str | None = None
    first_contact_force_n: float | None = None
    #: At a jump of the object: how close the robot came to the object at its new place [m], and which link
    #: (None beyond :data:`~cds_service.sim.perturbations.JUMP_CLEARANCE_WATCH_M`).
    jump_clearance_m: float | None = None
    jump_clearance_link: str | None = None
    #: The perturbation asked for could not be made without the robot within ``clearance_m`` of the object:
    #: the trial ended at the onset, not a test of the hand (the reports count it apart, not as a failure).
    refused: bool = False
    palm_up_before_contact: bool | None = None
    #: The largest angle [rad] between the hand's orientation and the commanded one, as the IK left it, after the onset.
    ik_orientation_error_peak_rad: float | None = None
    #: The aperture [mm] every tick from ``APERTURE_WINDOW_S[0]`` before the onset to ``[1]`` after it.
    aperture_around_onset: list | None = None
    log: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """The trial without its time series."""
        return {k: v for k, v in self.__dict__.items() if k != "log"}


def reopening(t, aperture, closure, onset_s: float, window_s: float = _REOPEN_WINDOW_S):
    """The fingers' re-opening after a perturbation at ``onset_s`` [s], from the fingers' own records.

    Args:
        t: Times [s], shape (n,), increasing.
        aperture: The hand's aperture [m] at each time (one formula for the whole trial).
        closure: The profile's re-opening joint at each time, signed to grow as the hand closes
            (the iCub's index proximal joint [rad]).
        onset_s: The perturbation's instant [s].
        window_s: How long after the onset the re-opening is looked for [s].

    Returns:
        (the aperture's largest rise [mm], the index joint's largest drop [rad], the delay [s]
        to the first tick 1 mm above the aperture at the onset, or None): both figures are 0
        for fingers that do not move.
    """
    t, aperture, closure = (np.asarray(v, dtype=float) for v in (t, aperture, closure))
    after = t >= onset_s
    if not after.any():
        return 0.0, 0.0, None
    i0 = int(np.argmax(after))
    window = after & (t <= onset_s + window_s)
    rise = aperture[window] - aperture[i0]
    started = np.flatnonzero(rise > _REOPEN_START_M)
    delay = float(t[window][started[0]] - onset_s) if started.size else None
    return float(1000.0 * max(0.0, rise.max())), float(max(0.0, closure[i0] - closure[window].min())), delay


#: A break in the hand's contact shorter than this [s] does not end a grip (contacts flicker between steps).
GRIP_GAP_S = 0.1


def grip_start(t: np.ndarray, gripped: np.ndarray) -> float | None:
    """The first time [s] of the run of ``gripped`` ticks that lasts to the end (gaps < GRIP_GAP_S bridged)."""
    on = np.flatnonzero(gripped)
    if on.size == 0 or t[-1] - t[on[-1]] >= GRIP_GAP_S:
        return None  # not gripped at the end
    gaps = np.flatnonzero(np.diff(t[on]) >= GRIP_GAP_S)
    return float(t[on[gaps[-1] + 1]] if gaps.size else t[on[0]])


def _stalled(log: dict, t: float, free_since: float) -> bool:
    """True when the logged hand moved less than _STALL_M over the last _STALL_S, all of it free to move."""
    if t - free_since < _STALL_S or len(log["t"]) < 2:
        return False
    dt = log["t"][-1] - log["t"][-2]
    ticks = round(_STALL_S / dt)
    return len(log["hand"]) > ticks and float(np.linalg.norm(log["hand"][-1] - log["hand"][-ticks - 1])) < _STALL_M


def _arrays(log: dict) -> dict:
    return {k: np.array(v) if k not in ("phase", "explicit", "ik_ori") else v for k, v in log.items()}


def _kind(grasp: str) -> str:
    """The hand's frame kind, and its aperture's, for a grasp: ``pinch`` for the pinch, else ``power``.

    The aperture is the profile's measure (:class:`~cds_service.kinematics.profile.Aperture`):
    for the iCub, the thumb-index tip distance for a pinch, and for a power grasp twice the
    distance, across the finger plane, from the grasp axis to the index tip, each less a
    phalanx thickness. Open, it is many centimetres; wrapped on the object, about the object's
    size. Both are fixed in the hand, so they change only when the fingers move; a trial
    measures with one of them throughout: across the grasp it ends with (the power grasp,
    after a switch to it), the one premature closure is judged against.
    """
    return "pinch" if grasp == "pinch" else "power"


@dataclass
class _Trial:
    """One trial in progress: what it drew at the start and where it has got to."""

    res: TrialResult
    scenario: Scenario  # the scenario's own start, perturbation and measures, with what it drew
    name: str  # the object
    grasp: str  # the grasp last sent (the hand's frame follows what was sent, not a status that may lag)
    size: float  # the object's width [m]
    rest: np.ndarray  # where the object rested on its stand [m]
    t0: float  # the client's clock at the start [s]
    target: np.ndarray  # the target last sent [m]
    aperture_kind: str  # "pinch" or "power": measured across the final grasp all trial (see _aperture)
    record: bool
    snapshot: str | Path | None
    frames: list | None
    log: dict = field(
        default_factory=lambda: {
            k: []
            for k in (
                "t",
                "aperture",
                "closure",
                "hand",
                "object",
                "phase",
                "palm_deg",
                "explicit",
                "ik_ori",
                "gripped",
            )
        }
    )
    onset: float | None = None
    arrived: bool = False  # the hand has reached the object since the onset: closing later is not premature
    camera: np.ndarray | None = None  # where the animation's camera looks (see ScenarioRunner._frame_if_due)
    grips: list = field(default_factory=list)  # (t, the hand holds the object) every tick, reach, lift and hold


class ScenarioRunner:
    """Runs trials on a :class:`SimClient` connected to a service in lockstep."""

    def __init__(self, client: SimClient, coupled: bool | str):
        self.client = client
        self.world = client.world
        self.mode = as_mode(coupled)
        self.coupled = self.mode == "coupled"
        self._status: dict = {}
        self._bind_world()

    def _bind_world(self) -> None:
        """The robot facts of the world's profile: the arm, the scene, the recorded finger joint."""
        w = self.world
        self.arm, self.scene = w.arm, w.scene
        self._reopen_idx = w.description.index([self.arm.reopen_joint])[0]

    # -- helpers -------------------------------------------------------------------------------------
    def _home(self, obj_pos: np.ndarray, draws: Draws, frame: str) -> np.ndarray:
        """A posture with the grasp's frame behind, beside and above the object (as the demos start), the hand open."""
        scene = self.scene
        goal = obj_pos + scene.start_offset + draws.uniform("start", -scene.start_jitter, scene.start_jitter, 3)
        # A fresh IK per trial: no warm start from the last trial's home.
        ik = WholeBodyIK(IKSettings(dt=0.01, side=self.arm.name), profile=self.world.profile)
        ik.reset(ik.nominal)
        for _ in range(400):
            q, _ = ik.tick(goal, scene.palm_down, frame)
        hand = self.arm.hand
        q[self.world.description.index(hand.joints)] = hand.to_joints(hand.start)
        return self.world.description.clip(q)

    def _latest_status(self) -> dict:
        for raw in self.client.drain(self.client.statuses, decode=False):
            self._status = decode_reply(raw)
        return self._status

    def _frame(self, grasp: str) -> str:
        return self.arm.frame(_kind(grasp))

    def _held(self, name: str) -> bool:
        body = self.world.objects[name]
        return not self.world.in_contact(body, self.world.table) and not any(
            self.world.in_contact(body, s) for s in self.world.stands
        )

    # -- one trial -----------------------------------------------------------------------------------
    def run(
        self,
        scenario: str,
        seed: int,
        record: bool = False,
        snapshot=None,
        frames: list | None = None,
        params: ScenarioParams | None = None,
    ) -> TrialResult:
        """Run one trial of ``scenario`` with randomisation ``seed``.

        The trial starts in a fresh world (:meth:`~cds_service.sim.client.SimClient.fresh_world`) with the robot
        restarted (its clock from 0) and fresh IKs: its outcome depends on ``scenario``,
        ``seed`` and ``params`` alone, not on the trials run before it.

        ``params`` sets the perturbation's instant and size (default: ``scenario_params(scenario,
        scene)``: the scenario's and the robot profile's defaults). With ``record``, the result carries
        its time series; with ``snapshot`` (a path), an offscreen image is taken 0.35 s after the perturbation
        onset; with ``frames`` (a list), an offscreen image (:data:`FRAME_SIZE`) is appended
        every :data:`FRAME_EVERY_S`, to the end of the hold, for an animation.
        """
        params = scenario_params(scenario, self.scene) if params is None else params
        tr = self._start(scenario, seed, record, snapshot, frames, params)
        self._reach(tr)
        tr.scenario.release(self)
        res = tr.res
        if res.refused:  # nothing was tested: no measures, no lift
            if record:
                res.log = _arrays(tr.log)
            return res
        if tr.onset is None and not res.note and tr.scenario.perturbed:
            res.note = "the hand never came close enough for the perturbation"
        self._measure(res, tr.log)
        if res.onset_s is not None:
            tr.scenario.measure(res, tr.log)
        self._lift_and_hold(tr)
        if res.success:  # the grasp that held: from when the hand closed on the object for good
            t, held = zip(*tr.grips, strict=True)
            res.time_to_grasp_s = grip_start(np.array(t), np.array(held, dtype=bool))
        if not self.scene.on_table(self.world.object_position(tr.name)):  # knocked off, or dropped
            res.note = f"{res.note}; it left the table" if res.note else "the object left the table"
        if record:
            res.log = _arrays(tr.log)
        return res

    # -- the phases of a trial -----------------------------------------------------------------------
    def _start(self, scenario: str, seed: int, record: bool, snapshot, frames, params: ScenarioParams) -> _Trial:
        """Place the object on its stand and the hand behind it; start the service's reach; draw the perturbation."""
        if scenario not in SCENARIO_TYPES:
            raise CDSError(f"unknown scenario {scenario!r}; choose one of {list(SCENARIO_TYPES)}")
        draws = Draws(seed)
        unit = SCENARIO_TYPES[scenario](params, draws, self.scene.jump_sign)
        grasp = unit.first_grasp()
        name = unit.object_name()
        spec = OBJECTS[name]
        c = self.client
        # A trial's outcome is a function of its seed, not of the trials before: a fresh world,
        # and the robot's clock from 0 as a restarted robot's (a new epoch the service answers).
        self.world = w = c.fresh_world()
        self._bind_world()
        c.restart()
        w.park_all()
        x, y = draws.uniform("object_x", *self.scene.object_x), draws.uniform("object_y", *self.scene.object_y)
        obj = np.array([x, y, w.resting_height(spec.size)])
        w.set_stands(name, obj)
        w.place(name, obj)
        w.reset_robot(self._home(obj, draws, self._frame(grasp)))
        for _ in range(5):  # let the object settle on its stand
            w.step()
        rest = w.object_position(name)
        if not (c.send_reset() and c.send_grasp(grasp) and c.send_target(rest.tolist())):
            raise CDSError("the service did not acknowledge the start of the trial")
        self._status = {}  # the last trial's last status says nothing about this one
        drawn = unit.recorded()
        return _Trial(
            res=TrialResult(
                scenario,
                self.coupled,
                seed,
                self.mode,
                onset_m=drawn["onset_m"],
                jump_m=drawn["jump_m"],
                flight_s=drawn["flight_s"],
                hold_s=drawn["hold_s"],
            ),
            scenario=unit,
            name=name,
            grasp=grasp,
            size=spec.size,
            rest=rest,
            t0=c.t,
            target=rest.copy(),
            aperture_kind=_kind(unit.final_grasp()),
            record=record,
            snapshot=snapshot,
            frames=frames,
        )

    def _log_tick(self, tr: _Trial, t: float, status: dict, hand, obj_now, aperture: float) -> None:
        q, _ = self.world.joint_state()
        for k, v in (
            ("t", t),
            ("aperture", aperture),
            ("closure", self.arm.reopen_sign * q[self._reopen_idx]),  # grows as the hand closes
            ("hand", hand),
            ("object", obj_now),
            ("phase", status.get("phase", "")),
            ("palm_deg", self._palm_from_up_deg() if tr.scenario.watches_palm or tr.record else None),
            ("explicit", status.get("explicit_step")),
            ("ik_ori", (status.get("ik") or {}).get("orientation_error_rad")),
            ("gripped", self._grip(tr, t)),
        ):
            tr.log[k].append(v)

    @staticmethod
    def _first_contact(res: TrialResult, t: float, touching: dict[str, float]) -> None:
        if touching:
            res.first_contact_s = t
            res.first_contact_link = max(touching, key=lambda link: touching[link])
            res.first_contact_force_n = float(sum(touching.values()))

    def _reach(self, tr: _Trial) -> None:
        """Tick until the judged reach converges, stalls or loses its object (or times out)."""
        w, c, res = self.world, self.client, tr.res
        arrived_m = _ARRIVED_M + tr.size / 2
        for _ in range(int(_REACH_TIMEOUT_S / c.dt)):
            c.exchange()
            t = c.t - tr.t0
            status = self._latest_status()
            frame = self._frame(tr.grasp)
            hand, obj_now = w.link_position(frame), w.object_position(tr.name)
            dist = float(np.linalg.norm(hand - obj_now))
            aperture = self.world.aperture(tr.aperture_kind)
            self._log_tick(tr, t, status, hand, obj_now, aperture)
            if res.first_contact_s is None and tr.onset is not None:
                self._first_contact(res, t, w.contacts(w.objects[tr.name], w.robot))
            unit = tr.scenario
            if unit.perturbed and tr.onset is None and dist < unit.onset_dist:
                tr.onset = res.onset_s = t
                unit.perturb(self, tr)
                if res.refused:
                    return
            if tr.onset is not None:
                unit.follow(self, tr, t, obj_now)
            self._snapshots(tr, t, obj_now)
            if tr.onset is not None and res.c_predicted is None and t - tr.onset >= 3 * c.dt - 1e-9:
                if status.get("alpha") is not None and status.get("beta") is not None:
                    res.c_predicted = float(status["alpha"]) * float(status["beta"])
            watched = tr.onset is not None or unit.watched_from_start  # closing too early counts
            if dist <= arrived_m:
                tr.arrived = tr.arrived or watched
            elif watched and not tr.arrived:
                if aperture < tr.size and (tr.onset is None or t - tr.onset > 0.05):
                    res.premature_closure = True
            if self._ended(tr, t, status, dist > arrived_m, obj_now):
                return

    def _snapshots(self, tr: _Trial, t: float, obj_now) -> None:
        """The snapshot 0.35 s after the onset, and the animation's frames."""
        if tr.snapshot is not None and tr.onset is not None and abs(t - tr.onset - 0.35) < self.client.dt / 2:
            self.world.snapshot(tr.snapshot, target=tuple(obj_now))
        self._frame_if_due(tr, t)

    def _ended(self, tr: _Trial, t: float, status: dict, short: bool, obj_now) -> bool:
        """True when the reach is over: the object fell, the hand stalled, or the judged reach converged."""
        w, res = self.world, tr.res
        if obj_now[2] < tr.rest[2] - _FELL_M and not w.in_contact(w.objects[tr.name], w.robot):
            # Off its stand and out of the hand: where the hand is going, there is nothing left to grasp.
            res.note = "the object fell off its stand"
            return True
        # The reach that is judged: after the onset (all of it without a perturbation), with the hand free to move.
        unit = tr.scenario
        judged = not unit.holding and (tr.onset is not None or not unit.perturbed)
        converged = status.get("phase") == "converged"
        # A hand that waits for its object on purpose (the ball) does not stall.
        if judged and short and not converged and not unit.waits and _stalled(tr.log, t, unit.free_since):
            res.note = "the hand stalled short of the object"  # pushing on it: nothing more will happen
            return True
        if judged and converged:
            res.converged = True
            res.converged_s = t
            return True
        return False

    def _lift_and_hold(self, tr: _Trial) -> None:
        """Lift with the grasp held, then hold (unless the object is already out of the hand's reach)."""
        w, c, res = self.world, self.client, tr.res
        obj_now = w.object_position(tr.name)
        fell = res.note == "the object fell off its stand"
        hand = w.link_position(self._frame(tr.grasp))
        if fell or float(np.linalg.norm(obj_now - hand)) > 0.05:
            res.note = res.note or "the object was not in the hand when the lift began"
            res.lifted_m = float(obj_now[2] - tr.rest[2])
            return
        c.send_target((obj_now + np.array([0.0, 0.0, 0.10])).tolist(), hold=True)
        t_lift = c.t - tr.t0
        for tick in range(int(_LIFT_S / c.dt)):
            c.exchange()
            self._grip(tr, t_lift + (tick + 1) * c.dt)
            self._frame_if_due(tr, t_lift + (tick + 1) * c.dt)
        held, low = True, np.inf
        for tick in range(int(_HOLD_S / c.dt)):
            c.exchange()
            self._grip(tr, t_lift + _LIFT_S + (tick + 1) * c.dt)
            self._frame_if_due(tr, t_lift + _LIFT_S + (tick + 1) * c.dt)
            low = min(low, w.object_position(tr.name)[2] - tr.rest[2])
            held = held and self._held(tr.name)
        res.lifted_m = float(low)
        res.success = bool(held and low >= 0.05)

    def _grip(self, tr: _Trial, t: float) -> bool:
        """Whether the hand holds the trial's object now (:meth:`SimWorld.gripped`), kept in ``tr.grips``."""
        held = self.world.gripped(tr.name)
        tr.grips.append((t, held))
        return held

    def _frame_if_due(self, tr: _Trial, t: float) -> None:
        """The animation's next frame, when one is due: the camera on the hand and its object.

        It looks at the midpoint of the grasp frame and the object from :data:`FRAME_DISTANCE_M`,
        smoothed from frame to frame (a jumping object moves the view over a few frames, not at once).
        """
        if tr.frames is None or round(t / self.client.dt) % round(FRAME_EVERY_S / self.client.dt) != 0:
            return
        w = self.world
        middle = 0.5 * (w.link_position(self._frame(tr.grasp)) + w.object_position(tr.name))
        tr.camera = middle if tr.camera is None else tr.camera + FRAME_FOLLOW * (middle - tr.camera)
        tr.frames.append(w.render(FRAME_SIZE, target=tuple(tr.camera), distance=FRAME_DISTANCE_M))

    def _palm_from_up_deg(self) -> float:
        """Angle [deg] between the direction the palm faces (the power-grasp frame's -z) and straight up."""
        normal = -self.world.link_pose(self.arm.frame("power"))[1][:, 2]
        return float(np.degrees(np.arccos(np.clip(normal[2], -1.0, 1.0))))

    def _measure(self, res: TrialResult, log: dict) -> None:
        """The re-opening, the explicit-step share and the palm's turn after the onset (see the module docstring)."""
        if res.onset_s is None:
            return
        t = np.array(log["t"])
        after = t >= res.onset_s
        i0 = int(np.argmax(after))
        aperture = np.array(log["aperture"])
        res.reopen_mm, res.reopen_rad, res.reopen_delay_s = reopening(t, aperture, log["closure"], res.onset_s)
        res.reopen_at_least = self.arm.reopened_at_least
        touched = res.first_contact_s if res.first_contact_s is not None else math.inf
        free = min(_REOPEN_WINDOW_S, touched - res.onset_s)
        res.reopen_free_mm = reopening(t, aperture, log["closure"], res.onset_s, free)[0] if free > 0 else 0.0
        if i0 > 0:  # the grasp frame's path before the onset (one frame until then)
            path = float(np.linalg.norm(np.diff(np.array(log["hand"][: i0 + 1]), axis=0), axis=1).sum())
            res.speed_before_m_s = path / max(float(t[i0] - t[0]), 1e-9)
        flags = [e for e, a in zip(log["explicit"], after, strict=True) if a and e is not None]
        res.ticks_after_onset, res.explicit_ticks = len(flags), int(sum(flags))
        ori = [e for e, a in zip(log["ik_ori"], after, strict=True) if a and e is not None]
        res.ik_orientation_error_peak_rad = float(max(ori)) if ori else None
        dt = float(t[1] - t[0]) if len(t) > 1 else 0.01
        before, behind = (round(s / dt) for s in APERTURE_WINDOW_S)
        window_mm = (1000.0 * aperture[max(0, i0 - before) : i0 + behind + 1]).round(2).tolist()
        res.aperture_around_onset = [None] * max(0, before - i0) + window_mm  # aligned: the onset at index `before`
