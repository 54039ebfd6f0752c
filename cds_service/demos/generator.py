"""A seeded generator of SYNTHETIC, human-like reach-and-grasp demonstrations.

We have no motion-capture recordings, so this module makes data that follows
the human motor-control models the CDS paper builds on. Nothing it writes is a
human recording; every file says ``synthetic = True``.

Models followed:

- Hand transport: the minimum-jerk model (Flash & Hogan, J. Neurosci. 1985):
  bell-shaped speed profile, s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5; the grasps
  here are from above, so the vertical component lags the horizontal one and the
  hand ends with a descent onto the object, perpendicular to the grasped surface
  (Smeets & Brenner, Motor Control 1999). A person's reach, about 25 cm in 0.9-1.2 s;
  a robot profile's ``scene.demo_scale`` scales its path and its target jumps to a
  smaller robot's workspace (the SO-101's: 0.6), its timing left a person's.
- Grip aperture: opens to a peak at 60-75 % of movement time, the peak scaled with
  object size, then closes on the object (Jeannerod, J. Mot. Behav. 1984;
  Marteniuk et al., Can. J. Psychol. 1990; Smeets & Brenner, Motor Control 1999).
  After the peak the grip closes with the hand's remaining path, so it is shut on
  the object as the hand arrives.
- Palm orientation: converges to the grasp's with a minimum-jerk profile over the
  reach (Desmurget & Prablanc, J. Neurophysiol. 1997: orientation is planned with
  the transport), from 0.4-0.8 rad away, except for the palm-up grasp, which starts
  palm down (2.5-2.9 rad about the forearm): a catch begins on the way to something
  else, and the palm turns over during the reach, by 55-70 % of the movement
  time (a catch has the palm ready before the ball arrives).
- Target jumps: in the closing phase, after the aperture peak and before the hand
  arrives (as in the CDS paper's own data, Fig. 8: "just before the completion of the
  task"); the target moves 8-14 cm sideways, away from the hand; the correction is a
  second minimum-jerk displacement superimposed on the first after a ~100 ms reaction
  delay (Flash & Henis, J. Cogn. Neurosci. 1991; Paulignan et al., Exp. Brain Res.
  1991, who saw the grip re-open after a jump).
- The re-opening follows Hoff & Arbib's model of reach-grasp coordination (J. Mot.
  Behav. 25(3), 1993): after the reaction delay the grasp is re-planned for the new
  transport time. The hand opens again, minimum jerk, to the peak aperture the object
  calls for, and then closes, ending as the hand arrives. The re-opening's amplitude is
  how far the hand had closed at the onset.
- The re-opening's pace depends on the hand's speed before the jump, as the CDS paper
  found in its subjects (Fig. 9: beta falls with the hand's speed and alpha rises with
  beta, so the gain c = alpha beta falls with the speed): the re-opening lasts
  ``REOPEN_S_AT_REF * (v / SPEED_REF_M_S) ** REOPEN_SPEED_EXPONENT`` (0.30 s at 0.25 m/s,
  exponent 0.75, times a jitter of +-10 %; at least 0.15 s and never past the hand's
  arrival), v the mean hand speed from the start to the jump. A hand that was moving
  faster re-opens more slowly, so a fit of c against v finds a falling line. This is a
  property of this synthetic demonstrator, with these parameters, not a measured fact.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..cds.rotations import exp_so3, log_so3, matrix_to_quat
from ..errors import ParameterError
from ..kinematics.profile import GraspPosture, HandMap, load_profile
from .format import DEFAULT_GRASPS, DEFAULT_PERTURBED, DEFAULT_UNPERTURBED, Trial, save_trial
from .profiles import minimum_jerk

__all__ = ["grasp_specs", "generate_trial", "generate_demonstrations"]


def grasp_specs(profile=None) -> dict[str, GraspPosture]:
    """What each grasp label looks like at the end of the reach: the robot profile's grasp postures."""
    return load_profile(profile).grasps


_REACTION_S = 0.10
_MIN_REOPEN_S = 0.15  # the shortest re-opening
#: The re-opening's duration at the reference speed [s], the reference [m/s] and the power of the speed.
REOPEN_S_AT_REF = 0.30
SPEED_REF_M_S = 0.25
REOPEN_SPEED_EXPONENT = 0.75


def _aperture_profile(t, t_peak, t_close, a0, a_peak):
    """Aperture in [0, 1] (1 = fully open): opens to a_peak at t_peak, closes to 0 at t_close."""
    up = a0 + (a_peak - a0) * minimum_jerk(t / t_peak)
    down = a_peak * (1.0 - minimum_jerk((t - t_peak) / (t_close - t_peak)))
    return np.where(t < t_peak, up, down)


def generate_trial(
    grasp: str, *, perturbed: bool = False, rate_hz: float = 50.0, random_state=None, name: str = "", profile=None
) -> Trial:
    """One synthetic trial of ``grasp`` in the motor space of ``profile``'s hand (default: the iCub's).

    The grasp's postures (open, closed, the palm) are the profile's (``[grasps.*]``); see
    the module docstring for the models.
    """
    prof = load_profile(profile)
    if grasp not in prof.grasps:
        raise ParameterError(f"unknown grasp {grasp!r} for robot {prof.name!r}; choose one of {list(prof.grasps)}")
    rng = np.random.default_rng(random_state)
    spec = prof.grasps[grasp]
    size = spec.object_size_m * rng.uniform(0.85, 1.15)
    start = np.array([0.08, -0.18, 0.09]) + rng.uniform(-0.03, 0.03, 3)
    target = np.array([0.30, -0.10, 0.00]) + rng.uniform([-0.04, -0.06, -0.02], [0.04, 0.06, 0.02])
    scale = prof.scene.demo_scale  # a person's reach, scaled to the robot's workspace (1: as a person's)
    if scale != 1.0:
        start = target + scale * (start - target)
    mt = rng.uniform(0.9, 1.2)  # movement time [s]
    t_peak = mt * rng.uniform(0.60, 0.75)
    t_close = mt * rng.uniform(1.05, 1.15)
    a0 = rng.uniform(0.45, 0.6)
    a_peak = float(np.clip(0.55 + 6.0 * size + rng.normal(0, 0.02), a0 + 0.1, 1.0))

    onset, new_target, mt2 = math.nan, target, math.nan
    t_end = t_close + 0.3
    if perturbed:
        onset, new_target, mt2 = _jump(rng, start, target, mt, t_peak, scale)
        t_end = onset + _REACTION_S + mt2 * 1.15 + 0.3
    t = np.arange(0.0, t_end, 1.0 / rate_hz)
    hand = _reach(t, start, target, mt)
    target_track = np.repeat(target[None], len(t), axis=0)
    aperture = _aperture(t, hand, start, target, t_peak, t_close, a0, a_peak)
    if perturbed:
        hand, aperture = _replanned(rng, t, hand, aperture, onset, mt2, a_peak, new_target - target)
        target_track[t >= onset] = new_target
    fingers = _finger_motors(rng, t, aperture, spec, prof.arm().hand)
    hand_R = _palm(rng, t, grasp, spec, mt)
    hand += rng.normal(0.0, 0.0005, hand.shape)

    return Trial(
        name=name or f"{grasp}_{'perturbed' if perturbed else 'unperturbed'}",
        t=t,
        hand_pos=hand,
        hand_quat=matrix_to_quat(hand_R),
        fingers=fingers,
        target_pos=target_track,
        target_quat=np.tile([0.0, 0.0, 0.0, 1.0], (len(t), 1)),
        grasp=grasp,
        object_size=size,
        perturbed=perturbed,
        onset_time=onset,
        new_grasp="",
        synthetic=True,
    )


def _jump(rng, start, target, mt: float, t_peak: float, scale: float = 1.0) -> tuple[float, np.ndarray, float]:
    """A perturbed trial's target jump: (onset [s], the new target, the second movement's time [s]).

    ``scale``: the jump's size, as the reach's, scaled to the robot's workspace (the profile's ``scene.demo_scale``).
    """
    # The closing phase: after the aperture peak, before the hand arrives.
    onset = rng.uniform(t_peak + 0.03 * mt, 0.85 * mt)
    # The target jumps sideways, perpendicular to the hand-target line in the
    # horizontal plane (as the targets of Paulignan et al. 1991 do for a hand on
    # its way): it always ends farther from the hand than before.
    hand_at_onset = start + (target - start) * float(minimum_jerk(np.asarray(onset / mt)))
    to_target = target - hand_at_onset
    side = np.array([-to_target[1], to_target[0], 0.0])
    side /= np.linalg.norm(side)
    jump = scale * (rng.choice([-1.0, 1.0]) * rng.uniform(0.08, 0.14))  # 1.0 * x is x: a person's jump unchanged
    new_target = target + jump * side
    return onset, new_target, rng.uniform(0.75, 0.95)


def _reach(t: np.ndarray, start: np.ndarray, target: np.ndarray, mt: float) -> np.ndarray:
    """The hand's path: it comes over the object first and descends onto it last.

    The final approach is perpendicular to the grasped surface (Smeets & Brenner 1999):
    horizontal transport over [0, 0.8 mt], vertical over [0.25 mt, mt].
    """
    s = np.stack([minimum_jerk(t / (0.8 * mt))] * 2 + [minimum_jerk((t - 0.25 * mt) / (0.75 * mt))], axis=1)
    return start + (target - start) * s


def _aperture(t, hand, start, target, t_peak: float, t_close: float, a0: float, a_peak: float) -> np.ndarray:
    """The aperture in [0, 1]: it opens with time, and after the peak closes with the hand's remaining path.

    So it is closed on the object when the hand arrives; the fingers' closure then maps to
    the hand's distance smoothly over the last part of the reach (what the coupling infers).
    """
    aperture = _aperture_profile(t, t_peak, t_close, a0, a_peak)
    progress = 1.0 - np.linalg.norm(hand - target, axis=1) / np.linalg.norm(start - target)
    p_peak = float(np.interp(t_peak, t, progress))
    closing = a_peak * (1.0 - np.clip((progress - p_peak) / (1.0 - p_peak), 0.0, 1.0))
    return np.where(t < t_peak, aperture, closing)


def _replanned(rng, t, hand, aperture, onset: float, mt2: float, a_peak: float, jump: np.ndarray):
    """The hand and the aperture after a jump of ``jump`` [m] at ``onset``: (hand, aperture).

    Hoff & Arbib (1993): the grasp is re-planned for the new transport. It opens again
    to the object's peak aperture, then closes, ending as the hand arrives; the
    re-opening's pace comes from the hand's speed before the jump (the module docstring).
    """
    t2 = onset + _REACTION_S
    hand = hand + jump * minimum_jerk((t - t2) / mt2)[:, None]
    a_on = float(np.interp(t2, t, aperture))
    a_top = float(np.clip(a_peak + rng.normal(0, 0.02), a_on, 1.0))
    t_arrive = t2 + mt2 * 1.1
    before = t < onset
    speed = float(np.linalg.norm(np.diff(hand[before], axis=0), axis=1).sum() / max(t[before][-1], 1e-9))
    reopen_s = REOPEN_S_AT_REF * (speed / SPEED_REF_M_S) ** REOPEN_SPEED_EXPONENT * rng.uniform(0.9, 1.1)
    t_top = t2 + min(max(reopen_s, _MIN_REOPEN_S), t_arrive - t2 - _MIN_REOPEN_S)
    after = np.where(
        t < t_top,
        a_on + (a_top - a_on) * minimum_jerk((t - t2) / (t_top - t2)),
        a_top * (1.0 - minimum_jerk((t - t_top) / max(t_arrive - t_top, 1e-3))),
    )
    return hand, np.where(t < t2, aperture, after)


def _finger_motors(rng, t: np.ndarray, aperture: np.ndarray, spec: GraspPosture, hand: HandMap) -> np.ndarray:
    """The hand's motors: each follows the aperture with its own small timing and gain differences."""
    fingers = np.empty((len(t), hand.n_motors))
    for j in range(hand.n_motors):
        lag = rng.uniform(-0.03, 0.03)
        a_j = np.interp(t - lag, t, aperture) * rng.uniform(0.95, 1.05)
        fingers[:, j] = spec.closed[j] + a_j * (spec.open[j] - spec.closed[j])
    # Noise in proportion to the motor's range (4 mrad on the iCub's 1.57 rad proximal motors).
    fingers += rng.normal(0.0, 0.004, fingers.shape) * _noise_scale(hand)
    return hand.clip(fingers)


def _noise_scale(hand: HandMap) -> np.ndarray:
    """1 for motors in radians (ranges above 0.5); a motor's range over pi/2 for a short one (a gripper in metres)."""
    span = hand.ranges[:, 1] - hand.ranges[:, 0]
    return np.where(span > 0.5, 1.0, span / (math.pi / 2))


def _palm(rng, t: np.ndarray, grasp: str, spec: GraspPosture, mt: float) -> np.ndarray:
    """The palm's orientation: from a random start to the grasp's, minimum jerk over the reach."""
    R_goal = spec.palm
    if grasp == "power_palm_up":
        # A catch starts from the hand's way to something else: palm down. The palm turns over
        # about the forearm (the task frame's -x), 2.5-2.9 rad, during the reach.
        axis = np.array([-1.0, 0.0, 0.0]) + rng.normal(0.0, 0.1, 3)
        axis /= np.linalg.norm(axis)
        R_start = R_goal @ exp_so3(axis * rng.uniform(2.5, 2.9))
        turn = rng.uniform(0.55, 0.7)  # done early: a catch has the palm ready before the ball arrives
    else:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R_start = R_goal @ exp_so3(axis * rng.uniform(0.4, 0.8))
        turn = rng.uniform(0.9, 1.0)
    w0 = log_so3(R_goal.T @ R_start)
    so = minimum_jerk(t / (mt * turn))
    return np.array([R_goal @ exp_so3(w0 * (1.0 - si)) for si in so])


def generate_demonstrations(
    out_dir,
    grasps=DEFAULT_GRASPS,
    n_unperturbed: int = DEFAULT_UNPERTURBED,
    n_perturbed: int = DEFAULT_PERTURBED,
    rate_hz: float = 50.0,
    random_state: int = 0,
    profile=None,
) -> list[Path]:
    """Write synthetic trials for each grasp to ``out_dir`` plus a ``session.json``; returns the trial paths.

    The trials are in the motor space of ``profile``'s hand (default: the iCub's).
    """
    prof = load_profile(profile)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(random_state)
    paths = []
    for g in grasps:
        for kind, n in (("unperturbed", n_unperturbed), ("perturbed", n_perturbed)):
            for i in range(n):
                name = f"{g}_{kind}_{i:03d}"
                trial = generate_trial(
                    g,
                    perturbed=kind == "perturbed",
                    rate_hz=rate_hz,
                    random_state=rng.integers(2**63),
                    name=name,
                    profile=prof,
                )
                paths.append(save_trial(out / f"{name}.npz", trial))
    (out / "session.json").write_text(
        json.dumps(
            {
                "synthetic": True,
                "generator": "cds_service.demos.generator (minimum-jerk transport, size-scaled grip aperture, "
                "superimposed corrections after target jumps)",
                "seed": random_state,
                "robot": prof.name,
                "finger_motors": list(prof.arm().hand.motors),
                "rate_hz": rate_hz,
                "grasps": list(grasps),
                "trials_per_grasp": {"unperturbed": n_unperturbed, "perturbed": n_perturbed},
            },
            indent=1,
        )
        + "\n"
    )
    return paths
