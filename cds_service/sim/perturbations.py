"""The scenarios, one class each: what a trial starts with, what it draws, its perturbation and its own measures.

:class:`~cds_service.sim.scenarios.ScenarioRunner` runs the part every trial shares (the
fresh world, the reach ticked in lockstep, the judged end, the lift and hold); a
:class:`Scenario` is the rest. A new scenario is a subclass here, registered in
:data:`SCENARIO_TYPES`. What each one follows in the paper is in
:mod:`cds_service.sim.scenarios`' docstring.

Every random draw of a trial is taken on a stream of its own, named after what it draws
(:class:`Draws`): adding a draw, or a scenario drawing less, changes no other draw of
any trial.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np

from ..errors import CDSError
from .interception import GRAVITY_M_S2, BallisticPredictor, toss_velocity
from .world import OBJECTS

__all__ = [
    "ScenarioParams",
    "PARAMETERS",
    "Draws",
    "Scenario",
    "Reach",
    "TargetJump",
    "FallingObject",
    "PinchToPower",
    "HeldHand",
    "SCENARIO_TYPES",
    "APPROACH_M_S",
    "CATCH_BEHIND_AXIS_M",
    "JUMP_CLEARANCE_WATCH_M",
]

#: The ball is tossed from this far in front of where it lands (along the fingers of the hand palm down: the
#: profile's ``scene.palm_down``; the iCub's -x, the G1's +x) [m], released this far above the catch height [m].
_TOSS_FROM_M = 0.30
_TOSS_ABOVE_M = 0.05
#: The ball lands within this of where it rested along x [m].
_LAND_X_M = 0.02
#: The ball is caught this far above the centre it rested at [m].
_CATCH_ABOVE_M = 0.03
#: The interception point is sent again when its prediction moves by more than this [m].
_REAIM_M = 0.005
#: A thrown ball is handed to the coupling by its time to arrival: the target message's
#: ``object`` is put this many metres per second of flight left above the interception
#: point [m/s], the demonstrations' mean approach speed (a 0.25 m reach in about 1 s). The
#: ball's own distance would not do: at 5 m/s it crosses the demonstrated range (the last
#: 0.3 m) in 60 ms, too late for the palm's 0.8 s half turn (``cds bench turn``).
APPROACH_M_S = 0.25
#: How far from the object's new place a jump looks for the robot's nearest link [m] (``jump_clearance_m``).
JUMP_CLEARANCE_WATCH_M = 0.05
#: A target jump's default clearance [m]: the object is put only where no link of the robot is within this
#: (the jump is a perturbation of the target, not a collision with it; docs/decisions.md, "The late jump").
JUMP_CLEARANCE_M = 0.01
#: The palm counts as turned up within this angle of facing up [deg].
_PALM_UP_DEG = 30.0
#: The catch receives the ball this far behind the power-grasp axis, towards the wrist [m].
CATCH_BEHIND_AXIS_M = 0.015


def _fingers_axis(scene) -> np.ndarray:
    """The direction the fingers point in the world, palm down or up (half a turn about it): the grasp frame's x."""
    return np.asarray(scene.palm_down, dtype=float)[:, 0]


def _span(name: str, value, lo: float, hi: float) -> tuple[float, float]:
    """A (low, high) range from a number or a pair, inside [lo, hi]; CDSError naming ``name`` otherwise."""
    pair = (value, value) if isinstance(value, int | float) and not isinstance(value, bool) else value
    try:
        a, b = (float(v) for v in pair)
    except (TypeError, ValueError):
        raise CDSError(f"{name} must be a number or a (low, high) pair, got {value!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)) or a > b or a < lo or b > hi:
        raise CDSError(f"{name} must lie in [{lo:g}, {hi:g}] with low <= high, got {value!r}")
    return a, b


@dataclass(frozen=True)
class ScenarioParams:
    """When a perturbation comes and how large it is; each range is drawn uniformly per trial.

    A field given as one number is that value in every trial. :func:`~cds_service.sim.scenarios.scenario_params`
    gives each scenario's defaults (the module docstring's values).

    Attributes:
        onset_m: The hand's distance from the object at the perturbation [m] (the
            instant: the reach starts about 0.24 m out).
        jump_m: The target's jump (``target_jump``, along the scene's ``jump_direction``), the ball's landing point
            aside of where it rested (``falling_object``) [m].
        flight_s: The tossed ball's flight, from its release to the catch height [s].
        hold_s: How long the held hand is held (``held_hand``) [s].
        grasp: The grasp the reach starts with (the first grasp of ``pinch_to_power``
            is always ``pinch``).
        clearance_m: A target jump is made only where no link of the robot is within this
            of the object at its new place (the physics' closest points at the instant of the
            jump) [m]; a jump that cannot be made is refused, and the trial says so
            (:attr:`~cds_service.sim.scenarios.TrialResult.refused`). Default
            :data:`JUMP_CLEARANCE_M`; 0 makes every jump asked for. One number, not a range.
        jump_angle_deg: A target jump's direction turned by this in the table's plane (counter-clockwise
            seen from above) from the scene's ``jump_direction`` [deg]; one number, not a range.
    """

    onset_m: tuple[float, float] = (0.08, 0.12)
    jump_m: tuple[float, float] = (0.04, 0.07)
    flight_s: tuple[float, float] = (1.2, 1.2)
    hold_s: tuple[float, float] = (0.6, 1.0)
    grasp: str = "power_palm_down"
    clearance_m: float = JUMP_CLEARANCE_M
    jump_angle_deg: float = 0.0

    def __post_init__(self) -> None:
        for name, lo, hi in (("clearance_m", 0.0, JUMP_CLEARANCE_WATCH_M), ("jump_angle_deg", -180.0, 180.0)):
            c = getattr(self, name)
            if isinstance(c, bool) or not isinstance(c, int | float) or not lo <= c <= hi:
                raise CDSError(f"{name} must be one number in [{lo:g}, {hi:g}], got {c!r}")
            object.__setattr__(self, name, float(c))
        for name, lo, hi in (
            ("onset_m", 0.005, 0.5),
            ("jump_m", 0.0, 0.25),
            ("flight_s", 0.2, 3.0),
            ("hold_s", 0.0, 3.0),
        ):
            object.__setattr__(self, name, _span(name, getattr(self, name), lo, hi))
        if self.grasp not in ("power_palm_down", "power_palm_up", "pinch"):
            raise CDSError(f"grasp must be one of ['power_palm_down', 'power_palm_up', 'pinch'], got {self.grasp!r}")


PARAMETERS = tuple(f.name for f in fields(ScenarioParams))


class Draws:
    """A trial's random draws, each on a stream of its own named after what it draws.

    The stream named ``name`` is seeded by the trial's seed and a checksum of ``name``
    (``numpy.random.SeedSequence([seed, crc32(name)])``), so a draw depends on the seed and
    its name only: not on which draws come before it, or how many.

    Args:
        seed: The trial's seed.
    """

    def __init__(self, seed: int):
        self.seed = int(seed)
        self._streams: dict[str, np.random.Generator] = {}

    def stream(self, name: str) -> np.random.Generator:
        """The generator of the draws named ``name`` (made at its first use, then reused)."""
        if name not in self._streams:
            entropy = [self.seed, zlib.crc32(name.encode())]
            self._streams[name] = np.random.default_rng(np.random.SeedSequence(entropy))
        return self._streams[name]

    def uniform(self, name: str, low: float, high: float, size=None):
        """A uniform draw in [low, high) on the stream ``name`` (``size`` as numpy's)."""
        return self.stream(name).uniform(low, high, size)

    def sign(self, name: str) -> float:
        """-1.0 or 1.0, evenly, on the stream ``name``."""
        return float(self.stream(name).choice([-1.0, 1.0]))


class Scenario:
    """One scenario of one trial: its start, what it draws, its perturbation, what it follows and measures.

    Made per trial from the trial's parameters and draws (the constructor draws what the
    scenario uses). The runner calls :meth:`perturb` once, when the hand first comes
    within :attr:`onset_dist` of the object, and :meth:`follow` every tick after the
    perturbation; :meth:`release` at the end of the reach; :meth:`measure` on the result.

    Args:
        params: The perturbation's instant and size (ranges, drawn here).
        draws: The trial's named random streams.
        jump_sign: The scene's side away from the hand's approach (+1 or -1 along y).
    """

    #: The scenario's name (:data:`~cds_service.sim.scenarios.SCENARIOS`).
    name: ClassVar[str] = ""
    #: Its defaults over :class:`~cds_service.sim.scenarios.ScenarioParams`' own.
    defaults: ClassVar[dict[str, Any]] = {}
    #: Whether a perturbation comes at all (the trial's onset).
    perturbed: ClassVar[bool] = True
    #: Premature closure is watched from the start of the reach, not only from the onset.
    watched_from_start: ClassVar[bool] = False
    #: The hand waits for the object on purpose (the stall rule does not apply).
    waits: ClassVar[bool] = False
    #: The palm's angle from facing up is logged every tick (for :meth:`measure`).
    watches_palm: ClassVar[bool] = False

    def __init__(self, params: ScenarioParams, draws: Draws, jump_sign: float = 1.0):
        self.params = params
        self.onset_dist = float(draws.uniform("onset_m", *params.onset_m))

    # -- what the trial starts with ---------------------------------------------------------------
    def first_grasp(self) -> str:
        """The grasp the reach starts with."""
        return self.params.grasp

    def final_grasp(self) -> str:
        """The grasp the trial ends with: its aperture is measured across this grasp all trial."""
        return self.first_grasp()

    def object_name(self) -> str:
        """The object the trial starts on: the small cube for a pinch, the cylinder for a power grasp."""
        return "cube" if self.first_grasp() == "pinch" else "cylinder"

    def recorded(self) -> dict[str, float | None]:
        """The drawn perturbation as the trial's result records it (``onset_m``, ``jump_m``, ``flight_s``, ``hold_s``)."""
        return {
            "onset_m": self.onset_dist if self.perturbed else None,
            "jump_m": None,
            "flight_s": None,
            "hold_s": None,
        }

    # -- the trial ----------------------------------------------------------------------------------
    def perturb(self, run, tr) -> None:
        """The perturbation, at the onset (``run``: the runner; ``tr``: the trial in progress)."""

    def follow(self, run, tr, t: float, obj_now) -> None:
        """Every tick from the onset on [``t`` s into the trial; the object at ``obj_now``]."""

    @property
    def holding(self) -> bool:
        """True while the hand is held in place (the reach is not judged meanwhile)."""
        return False

    @property
    def free_since(self) -> float:
        """Since when the hand has been free to move [s into the trial] (the stall rule's start)."""
        return 0.0

    def release(self, run) -> None:
        """The end of the reach: let go of whatever the scenario holds."""

    def measure(self, res, log: dict) -> None:
        """The scenario's own measures, on the result ``res`` from the trial's ``log``."""


class Reach(Scenario):
    """The same reach with no perturbation: what a perturbation costs each mode."""

    name = "reach"
    perturbed = False
    watched_from_start = True


class TargetJump(Scenario):
    """Figs. 10-11: the target jumps late in the reach, along the scene's ``jump_direction``, if the robot is clear there."""

    name = "target_jump"
    defaults = {"onset_m": (0.02, 0.035), "jump_m": (0.07, 0.09)}

    def __init__(self, params: ScenarioParams, draws: Draws, jump_sign: float = 1.0):
        super().__init__(params, draws, jump_sign)
        self.jump = jump_sign * float(draws.uniform("jump_m", *params.jump_m))

    def recorded(self) -> dict[str, float | None]:
        """The drawn perturbation as the result records it."""
        return super().recorded() | {"jump_m": self.jump}

    def perturb(self, run, tr) -> None:
        """The perturbation, at the onset: the object to its new place, unless the robot is within the clearance there."""
        w = run.world
        along = abs(self.jump) * np.asarray(run.scene.jump_direction, dtype=float)
        if self.params.jump_angle_deg:
            a = math.radians(self.params.jump_angle_deg)
            along = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) @ along
        place = tr.rest + np.array([along[0], along[1], 0.0])
        w.set_stands(tr.name, place)
        w.place(tr.name, place)
        near, link = w.nearest_link(w.objects[tr.name], w.robot, JUMP_CLEARANCE_WATCH_M)
        tr.res.jump_clearance_m, tr.res.jump_clearance_link = (None, None) if link is None else (near, link)
        clearance = self.params.clearance_m
        if (
            clearance > 0.0 and link is not None and near < clearance
        ):  # not a perturbation but a collision: put it back, refuse
            w.set_stands(tr.name, tr.rest)
            w.place(tr.name, tr.rest)
            tr.res.refused = True
            tr.res.note = (
                f"the jump was refused: {link} within {1e3 * near:.1f} mm of the new place"
                f" (clearance {1e3 * clearance:.0f} mm)"
            )
            return
        tr.target = place
        run.client.send_target(tr.target.tolist())


class FallingObject(Scenario):
    """Fig. 12: the ball is tossed to come down aside of where it rested; the palm turns up to catch it."""

    name = "falling_object"
    defaults = {"onset_m": (0.10, 0.14)}
    watched_from_start = True
    waits = True
    watches_palm = True

    def __init__(self, params: ScenarioParams, draws: Draws, jump_sign: float = 1.0):
        super().__init__(params, draws, jump_sign)
        self.jump = draws.sign("jump_side") * float(draws.uniform("jump_m", *params.jump_m))
        self.flight_s = float(draws.uniform("flight_s", *params.flight_s))
        self.land_dx = float(draws.uniform("land_x", -_LAND_X_M, _LAND_X_M))
        self.tracker: BallisticPredictor | None = None
        self.catch_z = 0.0
        self.aimed = False

    def final_grasp(self) -> str:
        """The grasp the trial ends with."""
        return "power_palm_up"

    def object_name(self) -> str:
        """The object the trial starts on."""
        return "ball"

    def recorded(self) -> dict[str, float | None]:
        """The drawn perturbation as the result records it."""
        return super().recorded() | {"jump_m": self.jump, "flight_s": self.flight_s}

    def perturb(self, run, tr) -> None:
        """The perturbation, at the onset."""
        w = run.world
        w.set_stands(
            tr.name, np.array([0.0, 0.0, run.scene.table_top_z])
        )  # no stand: it falls onto the table if missed
        # Tossed from in front of the robot to come down aside of where it rested, at full gravity.
        self.catch_z = float(tr.rest[2]) + _CATCH_ABOVE_M
        land = np.array([tr.rest[0] + self.land_dx, tr.rest[1] + self.jump, self.catch_z])
        release = land + _TOSS_FROM_M * _fingers_axis(run.scene) + np.array([0.0, 0.0, _TOSS_ABOVE_M])
        w.place(tr.name, release)
        w.throw(tr.name, toss_velocity(release, land, self.flight_s, GRAVITY_M_S2))
        self.tracker = BallisticPredictor(GRAVITY_M_S2)
        self.tracker.observe(0.0, release)
        tr.grasp = "power_palm_up"
        run.client.send_grasp(tr.grasp)  # the target follows with the first prediction (see follow)

    def follow(self, run, tr, t: float, obj_now) -> None:
        """Every tick from the onset on."""
        # The ball's flight as observed, refined every tick: the hand goes to where it will
        # cross the catch height, the fingers follow its time to arrival.
        if self.tracker is None or t <= tr.onset:
            return
        self.tracker.observe(t - tr.onset, obj_now)
        crossing = self.tracker.crossing(self.catch_z)
        if crossing is None:
            return
        # The grasp axis beyond the ball's line of fall, along the fingers.
        aim = crossing[1] + CATCH_BEHIND_AXIS_M * _fingers_axis(run.scene)
        if not self.aimed or float(np.linalg.norm(aim - tr.target)) > _REAIM_M:
            tr.target, self.aimed = aim, True  # a new interception point: the target moves
        ahead = tr.target + np.array([0.0, 0.0, APPROACH_M_S * max(0.0, crossing[0] - self.tracker.elapsed)])
        run.client.send_target(tr.target.tolist(), object=ahead.tolist())  # else only the object moved

    def measure(self, res, log: dict) -> None:
        """When the palm came within 30 deg of facing up, against the ball's first contact with the hand."""
        t = np.array(log["t"])
        after = t >= res.onset_s
        up = np.flatnonzero(after & (np.array(log["palm_deg"]) <= _PALM_UP_DEG))
        res.palm_up_s = float(t[up[0]] - res.onset_s) if up.size else None
        contact = res.first_contact_s
        res.palm_up_before_contact = bool(up.size and (contact is None or t[up[0]] <= contact))


class PinchToPower(Scenario):
    """Fig. 13: the pinch's small cube gives way, in place, to the larger cylinder and a power grasp."""

    name = "pinch_to_power"
    defaults = {"grasp": "pinch"}

    def first_grasp(self) -> str:
        """The grasp the reach starts with."""
        return "pinch"

    def final_grasp(self) -> str:
        """The grasp the trial ends with."""
        return "power_palm_down"

    def perturb(self, run, tr) -> None:
        """The perturbation, at the onset."""
        w = run.world
        w.park(tr.name)
        tr.name, tr.size = "cylinder", OBJECTS["cylinder"].size
        centre = np.array([tr.rest[0], tr.rest[1], w.resting_height(tr.size)])
        w.set_stands(tr.name, centre)
        w.place(tr.name, centre)
        tr.rest = tr.target = centre
        tr.grasp = "power_palm_down"
        run.client.send_grasp(tr.grasp)
        run.client.send_target(tr.target.tolist())


class HeldHand(Scenario):
    """A temporal perturbation: the hand is held in place for a while, then let go; the fingers wait for it."""

    name = "held_hand"

    def __init__(self, params: ScenarioParams, draws: Draws, jump_sign: float = 1.0):
        super().__init__(params, draws, jump_sign)
        self.hold_s = float(draws.uniform("hold_s", *params.hold_s))
        self._constraint: int | None = None
        self._free_since = 0.0

    def recorded(self) -> dict[str, float | None]:
        """The drawn perturbation as the result records it."""
        return super().recorded() | {"hold_s": self.hold_s}

    def perturb(self, run, tr) -> None:
        """The perturbation, at the onset."""
        self._constraint = run.world.hold(run.arm.held_link)

    def follow(self, run, tr, t: float, obj_now) -> None:
        """Every tick from the onset on."""
        if self._constraint is not None and t - tr.onset >= self.hold_s:
            self.release(run)
            self._free_since = t  # the stall rule looks at the hand's motion from here on

    @property
    def holding(self) -> bool:
        """True while the hand is held in place."""
        return self._constraint is not None

    @property
    def free_since(self) -> float:
        """Since when the hand has been free to move [s into the trial]."""
        return self._free_since

    def release(self, run) -> None:
        """Let go of the hand, if it is still held."""
        if self._constraint is not None:
            run.world.release(self._constraint)
            self._constraint = None


#: Every scenario by name, in the order the docs and the reports list them.
SCENARIO_TYPES: dict[str, type[Scenario]] = {
    cls.name: cls for cls in (Reach, TargetJump, FallingObject, PinchToPower, HeldHand)
}
