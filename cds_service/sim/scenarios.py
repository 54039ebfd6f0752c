"""The paper's perturbation experiments, run in simulation against the service.

Each trial: place the object (randomised) on its stand, put the robot at a home
posture behind and above it (as the demonstrations start), start a new episode
on the service, select the grasp, send the target, and step in lockstep until
the CDS converges; then lift the object 10 cm with the grasp held and hold it.

Scenarios (Shukla & Billard 2011, Sec. V):

- ``target_jump`` (Figs. 10-11): just before the hand arrives (hand within 8-12
  cm), the object moves 4-7 cm sideways; the new target is sent.
- ``falling_object`` (Fig. 12): just before the hand arrives, the object (a ball)
  reappears 4-7 cm aside and 25 cm up and falls; the grasp switches to
  ``power_palm_up``. As in the paper, the arm goes to where it will intercept
  the ball (the target: under the ball, at the catch height) while the fingers
  follow the hand's distance from the ball: a tracker sends the ball's position
  every tick in the target message's ``object`` field. The interception point
  puts the grasp axis ``CATCH_BEHIND_AXIS_M`` (1.5 cm) beyond the ball's line of
  fall, so the ball lands in the cup of the palm: aimed at the grasp axis itself
  (the finger roots), 8 of 20 balls were swept out over the heel of the palm by
  the closing fingers in a full demo run; 1.5 cm back, those 8 seeds were caught
  8/8 and the other 12 12/12 (0.55 cm, the palm's centre: 5/8). A real fall (0.23 s for
  25 cm) is faster than this arm can turn its palm, so gravity on the ball is
  scaled down by ``FALL_SLOWDOWN`` while it falls (a documented factor; the ball
  then takes about 1.1 s). The catch is not slowed: from the ball's first touch of
  the hand on, it has its full weight (a nearly weightless ball is pushed out of
  the palm by the closing fingers).
- ``pinch_to_power`` (Fig. 13): the reach starts as a pinch on the cylinder; when
  the hand is within 8-12 cm the grasp switches to ``power_palm_down``.
- ``held_hand``: a temporal perturbation. When the hand is within 8-12 cm, the
  hand is held in place for 0.6-1.0 s (a fixed constraint), then released; the
  fingers have to wait for it.

Success: the object ends up raised >= 5 cm above where it rested and stays so
for 1 s, touching neither table nor stand. Premature closure: the thumb-index
aperture drops below the object's size while the hand is still more than 2 cm
from it, before it first reaches it. Time to grasp: from the start of the reach
to the CDS's convergence. A trial ends early, as a failure, when the object
falls off its stand (or, for the ball, past the hand onto the table) without
touching the hand: where the hand is going there is then nothing to grasp.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import CDSError
from ..kinematics.ik import IKSettings, WholeBodyIK
from ..service.protocol import decode_json
from .client import SimClient
from .world import OBJECTS, STAND_HEIGHT, TABLE_TOP_Z

try:
    import pybullet as pb
except ImportError as exc:  # pragma: no cover
    raise ImportError("the simulation needs pybullet: pip install 'cds_service[robot]'") from exc

__all__ = ["SCENARIOS", "FALL_SLOWDOWN", "CATCH_BEHIND_AXIS_M", "TrialResult", "ScenarioRunner"]

SCENARIOS = ("target_jump", "falling_object", "pinch_to_power", "held_hand")
#: Gravity on the falling ball is divided by this (see the module docstring).
FALL_SLOWDOWN = 25.0
_PALM_DOWN = np.diag([-1.0, -1.0, 1.0])  # palm frame in the world: fingers forward (-x), palm facing down
_REACH_TIMEOUT_S = 5.0
_LIFT_S = 0.9  # then the hold: the hand goes on rising towards the 10 cm goal
_HOLD_S = 1.0
_ARRIVED_M = 0.02
_FELL_M = 0.02  # an object this far below where it rested has fallen off its stand
#: The catch receives the ball this far behind the power-grasp axis, towards the wrist [m].
CATCH_BEHIND_AXIS_M = 0.015
_FINGERS_AXIS = np.array([-1.0, 0.0, 0.0])  # the palm frame's x axis (along the fingers), palm down or up


@dataclass
class TrialResult:
    """One trial's outcome and, when recorded, its time series."""

    scenario: str
    coupled: bool
    seed: int
    success: bool = False
    premature_closure: bool = False
    converged: bool = False
    time_to_grasp_s: float | None = None
    onset_s: float | None = None
    lifted_m: float = 0.0
    note: str = ""
    log: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """The trial without its time series."""
        return {k: v for k, v in self.__dict__.items() if k != "log"}


class ScenarioRunner:
    """Runs trials on a :class:`SimClient` connected to a service in lockstep."""

    def __init__(self, client: SimClient, coupled: bool):
        self.client = client
        self.world = client.world
        self.coupled = coupled
        self.ik = WholeBodyIK(IKSettings(dt=0.01))
        self._status: dict = {}

    # -- helpers -------------------------------------------------------------------------------------
    def _home(self, obj_pos: np.ndarray, rng) -> np.ndarray:
        """A posture with the power-grasp frame behind, beside and above the object (as the demos start)."""
        goal = obj_pos + np.array([0.20, 0.08, 0.09]) + rng.uniform(-0.02, 0.02, 3)
        self.ik.reset(self.ik.nominal)
        for _ in range(400):
            q, _ = self.ik.tick(goal, _PALM_DOWN, np.zeros(9), "power")
        return q

    def _latest_status(self) -> dict:
        for raw in self.client.drain(self.client.statuses, decode=False):
            self._status = decode_json(raw)
        return self._status

    def _aperture(self, frame: str) -> float:
        """The hand's opening [m] for the object at the grasp frame.

        Pinch: thumb-index tip distance less a phalanx thickness. Power: twice the distance,
        across the finger plane, from the grasp axis to the index tip, less a phalanx
        thickness (the thumb lies along the palm until it closes). Open, it is many
        centimetres; wrapped on the object, about the object's size.
        """
        w = self.world
        if frame.endswith("pinch"):
            return float(np.linalg.norm(w.fingertip("r", "thumb") - w.fingertip("r", "index")) - 0.012)
        pos, orn = pb.getLinkState(w.robot, w.links[frame], computeForwardKinematics=True, physicsClientId=w.client)[
            4:6
        ]
        axis = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)[:, 1]  # the grasp axis (across the palm)
        d = w.fingertip("r", "index") - np.array(pos)
        return 2.0 * float(np.linalg.norm(d - (d @ axis) * axis)) - 0.012

    def _frame(self, grasp: str) -> str:
        return "r_pinch" if grasp == "pinch" else "r_power_grasp"

    def _held(self, name: str) -> bool:
        body = self.world.objects[name]
        return not self.world.in_contact(body, self.world.table) and not any(
            self.world.in_contact(body, s) for s in self.world.stands
        )

    # -- one trial -----------------------------------------------------------------------------------
    def run(self, scenario: str, seed: int, record: bool = False, snapshot=None) -> TrialResult:
        """Run one trial of ``scenario`` with randomisation ``seed``.

        With ``record``, the result carries its time series; with ``snapshot`` (a path), an
        offscreen image is taken 0.35 s after the perturbation onset.
        """
        if scenario not in SCENARIOS:
            raise CDSError(f"unknown scenario {scenario!r}; choose one of {list(SCENARIOS)}")
        rng = np.random.default_rng(seed)
        res = TrialResult(scenario, self.coupled, seed)
        name = {
            "target_jump": "cylinder",
            "falling_object": "ball",
            "pinch_to_power": "cylinder",
            "held_hand": "cylinder",
        }[scenario]
        grasp = "pinch" if scenario == "pinch_to_power" else "power_palm_down"
        spec = OBJECTS[name]
        w, c = self.world, self.client
        w.park_all()
        obj = np.array(
            [rng.uniform(-0.40, -0.34), rng.uniform(0.06, 0.14), TABLE_TOP_Z + STAND_HEIGHT + spec.size / 2 + 5e-4]
        )
        w.set_stands(name, obj)
        w.place(name, obj)
        w.reset_robot(self._home(obj, rng))
        for _ in range(5):  # let the object settle on its stand
            w.step()
        rest = w.object_position(name)
        if not (c.send_reset() and c.send_grasp(grasp) and c.send_target(rest.tolist())):
            raise CDSError("the service did not acknowledge the start of the trial")
        onset_dist = rng.uniform(0.08, 0.12)
        jump = rng.uniform(0.04, 0.07) * rng.choice([-1.0, 1.0])
        hold_s = rng.uniform(0.6, 1.0)
        log = {k: [] for k in ("t", "aperture", "index_1", "hand", "object", "phase")}
        idx_index1 = w.description.index(["r_index_1"])[0]
        t0 = c.t
        onset = None
        constraint = None
        tracking = False
        arrived = False  # the hand has reached the object since the onset: closing later is not premature
        target = rest.copy()
        steps = int(_REACH_TIMEOUT_S / c.dt)
        for _ in range(steps):
            c.exchange()
            t = c.t - t0
            status = self._latest_status()
            active = status.get("grasp", grasp)
            hand = w.link_position(self._frame(active))
            obj_now = w.object_position(name)
            dist = float(np.linalg.norm(hand - obj_now))
            aperture = self._aperture(self._frame(active))
            if record:
                q, _ = w.joint_state()
                for k, v in (
                    ("t", t),
                    ("aperture", aperture),
                    ("index_1", q[idx_index1]),
                    ("hand", hand),
                    ("object", obj_now),
                    ("phase", status.get("phase", "")),
                ):
                    log[k].append(v)
            if onset is None and dist < onset_dist + (0.0 if scenario != "falling_object" else 0.01):
                onset = t
                res.onset_s = t
                if scenario == "target_jump":
                    target = rest + np.array([0.0, jump, 0.0])
                    w.set_stands(name, target)
                    w.place(name, target)
                    c.send_target(target.tolist())
                elif scenario == "falling_object":
                    w.set_stands(name, np.array([0.0, 0.0, TABLE_TOP_Z]))  # no stand: it falls onto the table if missed
                    drop = rest + np.array([rng.uniform(-0.02, 0.02), jump, 0.25])
                    w.place(name, drop)
                    w.lift_assist[name] = FALL_SLOWDOWN
                    # Where the hand intercepts it: the grasp axis 1.5 cm beyond the ball's line of fall,
                    # so the ball drops into the cup of the palm (see CATCH_BEHIND_AXIS_M).
                    target = np.array([drop[0], drop[1], rest[2] + 0.03]) + CATCH_BEHIND_AXIS_M * _FINGERS_AXIS
                    c.send_grasp("power_palm_up")
                    c.send_target(target.tolist(), object=drop.tolist())
                    tracking = True
                elif scenario == "pinch_to_power":
                    c.send_grasp("power_palm_down")
                elif scenario == "held_hand":
                    link = w.links["r_hand"]
                    pos, orn = pb.getLinkState(w.robot, link, physicsClientId=w.client)[4:6]
                    constraint = pb.createConstraint(
                        w.robot,
                        link,
                        -1,
                        -1,
                        pb.JOINT_FIXED,
                        (0, 0, 0),
                        (0, 0, 0),
                        pos,
                        (0, 0, 0, 1),
                        orn,
                        physicsClientId=w.client,
                    )
                    pb.changeConstraint(constraint, maxForce=500.0, physicsClientId=w.client)
            if tracking and name in w.lift_assist and w.in_contact(w.objects[name], w.robot):
                w.lift_assist.pop(name)  # the fall is slowed, not the catch: the ball weighs in the hand
            if tracking and t > onset:
                # The tracker's estimate of the falling ball: the hand still goes to the
                # interception point; the fingers follow its distance from the ball.
                c.send_target(target.tolist(), object=obj_now.tolist())
            if snapshot is not None and onset is not None and abs(t - onset - 0.35) < c.dt / 2:
                w.snapshot(snapshot, target=tuple(obj_now))
            if constraint is not None and onset is not None and t - onset >= hold_s:
                pb.removeConstraint(constraint, physicsClientId=w.client)
                constraint = None
            if dist <= _ARRIVED_M + spec.size / 2:
                arrived = arrived or onset is not None
            elif (onset is not None or scenario == "falling_object") and not arrived:
                if aperture < spec.size and (onset is None or t - onset > 0.05):
                    res.premature_closure = True
            if obj_now[2] < rest[2] - _FELL_M and not w.in_contact(w.objects[name], w.robot):
                # Off its stand and out of the hand: where the hand is going, there is nothing left to grasp.
                res.note = "the object fell off its stand"
                break
            if status.get("phase") == "converged" and (onset is not None) and constraint is None:
                res.converged = True
                res.time_to_grasp_s = t
                break
        if constraint is not None:
            pb.removeConstraint(constraint, physicsClientId=w.client)
        if onset is None and not res.note:
            res.note = "the hand never came close enough for the perturbation"
        # Lift with the grasp held, then hold (unless the object is already out of the hand's reach).
        w.lift_assist.pop(name, None)
        obj_now = w.object_position(name)
        fell = res.note == "the object fell off its stand"
        if (
            fell
            or float(np.linalg.norm(obj_now - w.link_position(self._frame(self._status.get("grasp", grasp))))) > 0.05
        ):
            res.note = res.note or "the object was not in the hand when the lift began"
            if record:
                res.log = {k: np.array(v) if k != "phase" else v for k, v in log.items()}
            res.lifted_m = float(obj_now[2] - rest[2])
            return res
        c.send_target((obj_now + np.array([0.0, 0.0, 0.10])).tolist(), hold=True)
        for _ in range(int(_LIFT_S / c.dt)):
            c.exchange()
        held = True
        low = np.inf
        for _ in range(int(_HOLD_S / c.dt)):
            c.exchange()
            z = w.object_position(name)[2]
            low = min(low, z - rest[2])
            held = held and self._held(name)
        res.lifted_m = float(low)
        res.success = bool(held and low >= 0.05)
        if record:
            res.log = {k: np.array(v) if k != "phase" else v for k, v in log.items()}
        return res
