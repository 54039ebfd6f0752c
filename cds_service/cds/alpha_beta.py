"""alpha and beta from perturbed demonstrations (paper Sec. IV-B, Fig. 9).

Algorithm 1's slave step is ``xi_s_dot = f_s(beta (xi_s - xi_s~))``, ``xi_s += alpha
xi_s_dot dt``. Where the slave DS is linear over the states a reaction visits,
``f_s(beta z) = beta f_s(z)`` and the fingers depend on the *gain* ``c = alpha beta``
alone: alpha and beta apart are then not identifiable from any recording (the fit
cost is constant along ``alpha beta = c``; :func:`cost_profile` draws it). So each
trial is fitted in ``(c, beta)``:

- ``c`` is found by search; its profile is sharp whenever the fingers react at all.
- ``beta`` is *identified* only when its 95 % profile-likelihood interval (deviance
  ``n ln(cost(beta) / cost_min) < 3.84``, ``c`` re-optimised for each beta) is closed
  inside ``[ALPHA_BETA_MIN, ALPHA_BETA_MAX]``; otherwise the trial says nothing about it.

The analysis is fixed in advance: the error is the mean squared finger error over
the reaction, from :data:`REACTION_DELAY_S` after the onset (the human reaction delay)
for :data:`REACTION_WINDOW_S`, starting from the recorded fingers; the slave is stepped at
the rate the service runs it (``dt``, sub-stepping the recording), with the gain
bounded so that the step is Algorithm 1's explicit one (``c dt L <= 0.5``), as at
run time; one trial in :data:`HOLD_OUT_EVERY` is held out of the relations and
scores them. The relations of Fig. 9 are then fitted:

    c     = c0 + c1 * v     (v: mean hand speed before the onset [m/s])
    beta  = b0 + b1 * v     (on the trials where beta is identified, when at least half of
                             them are: BETA_IDENTIFIED_SHARE; else beta = 1)
    alpha = a0 + a1 * beta  (Fig. 9(b), on the same trials; reported)

At run time ``c`` and ``beta`` are predicted from the speed observed before a
perturbation and ``alpha = c / beta``, clipped to ``[ALPHA_BETA_MIN, ALPHA_BETA_MAX]``.
A relation is used only where the trials support its slope (p < 0.05, and inside the
fitted range); otherwise the trials' mean stands in for it, so that a slope that is
noise (one a change of floating-point rounding can flip) never decides the gains.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.stats import t as student_t

from ..errors import ModelFormatError, ParameterError
from .goal_frame import goal_frame_trial
from .model import EXPLICIT_STEP_LIMIT, Slave

__all__ = [
    "AlphaBetaModel",
    "BETA_IDENTIFIED_SHARE",
    "LinearFit",
    "ReactionData",
    "cost_profile",
    "fit_reaction",
    "fit_trial_alpha_beta",
    "fit_alpha_beta_from_trials",
    "fit_relations",
    "mean_speed_before",
    "reaction_data",
]

ALPHA_BETA_MIN = 0.1
ALPHA_BETA_MAX = 10.0
#: A fitted slope is used for prediction when its p-value is below this (else the mean).
SLOPE_SIGNIFICANCE = 0.05
#: The reaction the fit looks at starts this long after the onset [s]: the human reaction
#: delay to a target jump (about 100 ms, Paulignan et al., Exp. Brain Res. 1991), which the
#: CDS, reacting at the next tick, does not reproduce.
REACTION_DELAY_S = 0.1
#: ... and lasts this long [s].
REACTION_WINDOW_S = 0.5
#: The slave step the fit runs at [s]: the service's default rate (100 Hz).
DEFAULT_FIT_DT = 0.01
#: Every this-many-th perturbed trial (in name order) is held out of the relations.
HOLD_OUT_EVERY = 3
#: A 95 % profile-likelihood interval: deviance below the chi-square(1) quantile.
PROFILE_CHI2 = 3.84
#: beta's profile is evaluated at this many log-spaced points over [ALPHA_BETA_MIN, ALPHA_BETA_MAX], then refined.
_BETA_GRID = 9
#: beta's relation is fitted only when at least this share of the trials identify beta. Fitting
#: a line through a minority of trials selects them on the outcome (on a slave that is linear
#: over most reactions, the few trials that identify beta are the ones whose beta reached the
#: slave's bend) and gives slopes far from the truth (the recovery study, ``cds bench alphabeta``).
BETA_IDENTIFIED_SHARE = 0.5
#: The searches' tolerances in log gain and log beta. The per-trial fits feed the relations'
#: slopes and p-values, so they are solved well past the figures' precision: a looser search
#: stops wherever rounding tips its comparisons (0.005 in log gain moved the demo's slope
#: from -1.809 to -1.823 between two OpenBLAS kernels; ``cds bench kernels``).
_GAIN_XATOL = 1e-6
_BETA_XATOL = 1e-4
#: The betas whose reactions at one gain :meth:`ReactionData.beta_effect` compares.
BETA_EFFECT_RANGE = (0.3, 1.6)
#: The finest finger-angle difference a recording resolves [rad] (the residual floor of the profile test).
FINGER_RESOLUTION_RAD = 0.002


@dataclass(frozen=True)
class LinearFit:
    """y = intercept + slope * x, with its coefficient of determination and the evidence for its slope.

    Attributes:
        slope, intercept: The least-squares line.
        r2: Its coefficient of determination.
        n: Paired samples it was fitted on.
        p_value: Two-sided p-value of the slope (t-test against a zero slope; 0 for files written
            before it was recorded, which keeps their line in use).
        y_mean: Mean of the fitted y (None in such older files).
        x_min, x_max: Range of the fitted x (None in such older files).
    """

    slope: float
    intercept: float
    r2: float
    n: int
    p_value: float = 0.0
    y_mean: float | None = None
    x_min: float | None = None
    x_max: float | None = None

    @classmethod
    def fit(cls, x, y) -> LinearFit:
        """Least squares on paired samples (at least 2)."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        if len(x) < 2 or len(x) != len(y):
            raise ParameterError(f"a linear fit needs at least 2 paired samples, got {len(x)} and {len(y)}")
        if np.ptp(x) == 0:  # no spread in x: the best line is flat
            slope, intercept = 0.0, float(y.mean())
        else:
            slope, intercept = np.polyfit(x, y, 1)
        resid = y - (intercept + slope * x)
        ss_tot = float(((y - y.mean()) ** 2).sum())
        r2 = 1.0 - float((resid**2).sum()) / ss_tot if ss_tot > 0 else 0.0
        return cls(
            float(slope), float(intercept), r2, len(x), _slope_p_value(x, resid, slope), float(y.mean()),
            float(x.min()), float(x.max()),
        )  # fmt: skip

    def __call__(self, x: float) -> float:
        """The fitted line at x."""
        return self.intercept + self.slope * x

    def predict(self, x: float, significance: float = SLOPE_SIGNIFICANCE) -> float:
        """The line at ``x`` where the data support its slope, else the mean of the fitted y.

        The slope is used when its p-value is below ``significance``, and then only inside
        the fitted x range (``x`` is clamped to it: no extrapolation). A slope the data do not
        support is noise that a change of rounding can flip (a fit over a narrow x range
        extrapolates it far), so the mean stands in for it.
        """
        if self.p_value >= significance and self.y_mean is not None:
            return self.y_mean
        if self.x_min is not None and self.x_max is not None:
            x = min(self.x_max, max(self.x_min, x))
        return self(x)


def _slope_p_value(x: np.ndarray, resid: np.ndarray, slope: float) -> float:
    """Two-sided p-value of a least-squares slope (t with n - 2 degrees of freedom); 1 when undefined."""
    n = len(x)
    sxx = float(((x - x.mean()) ** 2).sum())
    if n < 3 or sxx == 0.0:
        return 1.0
    s2 = float((resid**2).sum()) / (n - 2)
    if s2 == 0.0:
        return 0.0 if slope != 0.0 else 1.0
    t = abs(slope) / math.sqrt(s2 / sxx)
    return float(2.0 * student_t.sf(t, n - 2))


@dataclass(frozen=True)
class AlphaBetaModel:
    """Predicts (alpha, beta) from the mean hand speed before a perturbation.

    Attributes:
        gain_vs_speed: c = alpha beta against the speed (every fitted trial).
        beta_vs_speed: beta against the speed, on the trials that identify beta (None: fewer
            than 3 or than :data:`BETA_IDENTIFIED_SHARE` of the trials do, and beta = 1 is used).
        alpha_vs_beta: Fig. 9(b), alpha against beta on the same trials (reported only).
        trials: The per-trial fits.
        held_out: How the relations do on the held-out trials (see :func:`fit_alpha_beta_from_trials`).
        dt: The slave step the gains were fitted at [s] (None: not fitted).
    """

    gain_vs_speed: LinearFit
    beta_vs_speed: LinearFit | None = None
    alpha_vs_beta: LinearFit | None = None
    trials: list = field(default_factory=list, compare=False)
    held_out: dict = field(default_factory=dict, compare=False)
    dt: float | None = None

    @classmethod
    def default(cls) -> AlphaBetaModel:
        """alpha = beta = 1 whatever the speed (no perturbed demonstrations)."""
        return cls(LinearFit(0.0, 1.0, 0.0, 0))

    def predict(self, mean_speed: float) -> tuple[float, float]:
        """(alpha, beta) for a mean hand speed [m/s] observed before the perturbation."""
        if not math.isfinite(mean_speed) or mean_speed < 0:
            raise ParameterError(f"mean hand speed must be finite and >= 0, got {mean_speed}")
        gain = max(ALPHA_BETA_MIN**2, float(self.gain_vs_speed.predict(mean_speed)))
        beta = 1.0 if self.beta_vs_speed is None else float(self.beta_vs_speed.predict(mean_speed))
        beta = min(ALPHA_BETA_MAX, max(ALPHA_BETA_MIN, beta))
        alpha = min(ALPHA_BETA_MAX, max(ALPHA_BETA_MIN, gain / beta))
        return alpha, beta

    def describe(self) -> list[str]:
        """The fit in a few lines of text (for ``cds learn`` and the demo)."""
        rows = self.trials
        if not rows or self.gain_vs_speed.n == 0:
            return [
                "alpha/beta: not fitted, no perturbed trial to fit them on: the default gains alpha = beta = 1"
                " are used (the relation to the hand's speed, Fig. 9, needs perturbed demonstrations)"
            ]
        ident = sum(bool(r.get("beta_identified")) for r in rows)
        at_bound = sum(bool(r.get("gain_at_bound")) for r in rows)
        rate = "" if self.dt is None else f", fitted at {1 / self.dt:g} Hz"
        lines = [
            f"alpha/beta from {len(rows)} perturbed trial(s){rate}: beta identified in {ident},"
            f" gain at a bound in {at_bound}"
        ]
        named = (("c = alpha beta", self.gain_vs_speed, "speed"), ("beta", self.beta_vs_speed, "speed"))
        for name, fit, x in (*named, ("alpha", self.alpha_vs_beta, "beta")):
            if fit is None:
                lines.append(
                    f"  {name}: not fitted (fewer than 3 or than {BETA_IDENTIFIED_SHARE:.0%} of the trials identify beta;"
                    " beta = 1 is used)"
                )
                continue
            if name == "alpha":  # Fig. 9(b): reported; the controller uses alpha = c / beta
                used = "reported only: alpha = c / beta is used"
            elif fit.p_value < SLOPE_SIGNIFICANCE:
                used = "slope used"
            else:
                used = f"slope not significant: the mean {fit.y_mean:.3f} is used"
            lines.append(
                f"  {name} = {fit.intercept:.3f} + ({fit.slope:.3f}) * {x}   R^2 {fit.r2:.2f}, p {fit.p_value:.2g},"
                f" n {fit.n} ({used})"
            )
        by_grasp: dict[str, list[dict]] = {}
        for r in rows:
            if "beta_effect" in r:
                by_grasp.setdefault(r["grasp"], []).append(r)
        if by_grasp:  # beta lives in a slave: where it counts, and where it is identified, grasp by grasp
            lo, hi = BETA_EFFECT_RANGE
            per = ", ".join(
                f"{g} {1000 * float(np.median([r['beta_effect'] for r in v])):.1f} mrad"
                f" (identified in {sum(bool(r.get('beta_identified')) for r in v)}/{len(v)})"
                for g, v in sorted(by_grasp.items())
            )
            lines.append(f"  beta's own effect (beta {lo} against {hi} at each trial's c), median: {per}")
        h = self.held_out
        if h:
            lines.append(
                f"  held out ({h['trials']} trials): finger RMS {h['rms_predicted']:.4f} rad with the predicted gains,"
                f" {h['rms_mean_gain']:.4f} with the mean gain, {h['rms_fitted']:.4f} with each trial's own fit"
            )
        return lines

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {
            "gain_vs_speed": vars(self.gain_vs_speed),
            "beta_vs_speed": None if self.beta_vs_speed is None else vars(self.beta_vs_speed),
            "alpha_vs_beta": None if self.alpha_vs_beta is None else vars(self.alpha_vs_beta),
            "trials": list(self.trials),
            "held_out": dict(self.held_out),
            "dt": self.dt,
        }

    @classmethod
    def from_dict(cls, data) -> AlphaBetaModel:
        """Inverse of :meth:`to_dict` (None gives the default)."""
        if data is None:
            return cls.default()
        if "gain_vs_speed" not in data:
            raise ModelFormatError(
                "alpha_beta: written before the gain parametrisation (no 'gain_vs_speed'); learn the grasp set again"
            )
        try:
            opt = {k: None if data.get(k) is None else LinearFit(**data[k]) for k in ("beta_vs_speed", "alpha_vs_beta")}
            return cls(
                LinearFit(**data["gain_vs_speed"]),
                trials=list(data.get("trials", [])),
                held_out=dict(data.get("held_out", {})),
                dt=data.get("dt"),
                **opt,
            )
        except (KeyError, TypeError) as exc:
            raise ModelFormatError(f"alpha_beta: malformed ({exc})") from None


def mean_speed_before(trial) -> float:
    """Mean hand speed from the start to the perturbation onset [m/s]."""
    i = trial.onset_index
    path = np.linalg.norm(np.diff(trial.hand_pos[: i + 1], axis=0), axis=1).sum()
    return float(path / max(trial.t[i] - trial.t[0], 1e-9))


@dataclass(frozen=True)
class ReactionData:
    """One perturbed trial's reaction, ready to be reproduced at any (alpha, beta).

    Attributes:
        slave: The finger slave.
        dt: The step the slave is run at [s] (the service's).
        substeps: Slave steps per recorded interval.
        tildes: xi_f~ at every slave step, the master closed on the recording, shape (m * substeps, 9).
        recorded: The recorded fingers at the onset and every sample after it, shape (m + 1, 9).
        gain_max: The largest gain whose step is explicit at ``dt`` (c dt L <= 0.5).
    """

    slave: Slave
    dt: float
    substeps: int
    tildes: np.ndarray
    recorded: np.ndarray
    gain_max: float

    def reproduce(self, alpha: float, beta: float) -> np.ndarray:
        """Algorithm 1's fingers at the recorded samples, from the recorded onset, shape (m + 1, 9)."""
        x = self.recorded[0].copy()
        out = [x]
        n = self.substeps
        for i, tilde in enumerate(self.tildes, start=1):
            x, _ = self.slave.increment(x, tilde, alpha, beta, self.dt)
            if i % n == 0:
                out.append(x)
        return np.array(out)

    def cost(self, alpha: float, beta: float) -> float:
        """Mean squared finger error [rad^2] of Algorithm 1's reproduction at the recorded samples."""
        d = self.reproduce(alpha, beta)[1:] - self.recorded[1:]
        return float((d * d).sum()) / max(len(self.recorded) - 1, 1)

    def beta_effect(self, gain: float, betas: tuple[float, float] = BETA_EFFECT_RANGE) -> float:
        """RMS difference [rad] (the 9 motors' vector) between reproductions at one gain and two betas.

        beta's own effect on this reaction: 0 where the slave is linear over the states the
        reaction visits (only alpha beta counts there); a trial can identify beta only where
        it is well above the recording's noise.
        """
        a, b = (self.reproduce(gain / beta, beta) for beta in betas)
        return float(np.sqrt(((a - b) ** 2).sum(axis=1).mean()))

    def error_alignment(self) -> float:
        """Cosine between the reaction's first error and the side of the attractor the slave was taught on.

        The error is ``x - xi_s~`` at the first fitted sample, the taught side the gating
        means' prior-weighted mean. -1: the slave is asked to move from where no
        demonstration was (fingers more closed than xi_s~ asks, when every demonstration
        closed from open), so its field there is the mixture's extrapolation, and beta has
        an effect of its own only where the components' tails meet along the error (about
        half of the recovery study's learned slaves). 0 when either vector is zero.
        """
        ds = self.slave.dynamics
        taught = np.asarray(ds.priors) @ np.asarray(ds.means)
        error = self.recorded[0] - self.tildes[0]
        norm = float(np.linalg.norm(error) * np.linalg.norm(taught))
        return float(error @ taught) / norm if norm > 0 else 0.0


def reaction_data(grasp_model, trial, dt: float = DEFAULT_FIT_DT) -> ReactionData:
    """The reaction of ``trial`` (from :data:`REACTION_DELAY_S` after its onset, for :data:`REACTION_WINDOW_S`) at step ``dt``."""
    if not trial.perturbed:
        raise ParameterError(f"trial {trial.name} is not perturbed")
    if not (math.isfinite(dt) and dt > 0):
        raise ParameterError(f"dt must be finite and > 0, got {dt}")
    t, xi_m, xi_f, _ = goal_frame_trial(trial, grasp_model.final_fingers, grasp_model.palm_rotation)
    dt_rec = float(np.mean(np.diff(t)))
    i0 = min(len(t) - 2, trial.onset_index + round(REACTION_DELAY_S / dt_rec))
    n = max(1, round(dt_rec / dt))
    m = max(1, min(len(t) - 1 - i0, round(REACTION_WINDOW_S / dt_rec)))
    cds = grasp_model.cds
    j = cds.slave_names.index("fingers")
    # Algorithm 1 infers from the master's next state: the recording, interpolated to the step.
    frac = np.arange(1, m * n + 1) / n
    k = np.minimum(np.floor(frac).astype(int), m - 1)
    w = (frac - k)[:, None]
    xm = xi_m[i0 + k] * (1 - w) + xi_m[i0 + k + 1] * w
    tildes = np.array([cds.infer(x)[j] for x in xm])
    slave = cds.slave("fingers")
    gain_max = EXPLICIT_STEP_LIMIT / ((dt_rec / n) * slave.lipschitz) if slave.lipschitz > 0 else math.inf
    return ReactionData(slave, dt_rec / n, n, tildes, xi_f[i0 : i0 + m + 1].copy(), gain_max)


def cost_profile(data: ReactionData, log_alpha, log_beta) -> np.ndarray:
    """The fit cost over a grid of (log alpha, log beta): shape (len(log_alpha), len(log_beta)).

    Gains beyond the explicit limit are NaN (the service never runs them).
    """
    out = np.full((len(log_alpha), len(log_beta)), np.nan)
    for i, la in enumerate(log_alpha):
        for k, lb in enumerate(log_beta):
            a, b = math.exp(la), math.exp(lb)
            if a * b <= data.gain_max * (1 + 1e-9):
                out[i, k] = data.cost(a, b)
    return out


def _best_gain(data: ReactionData, beta: float, lo: float, hi: float) -> tuple[float, float]:
    """The log gain in [lo, hi] with the least cost at this beta, and that cost (bounded Brent)."""
    res = minimize_scalar(
        lambda u: data.cost(math.exp(u) / beta, beta), bounds=(lo, hi), method="bounded", options={"xatol": _GAIN_XATOL}
    )
    return float(res.x), float(res.fun)


def _profile_point(data: ReactionData, lb: float) -> tuple[float, float, float, float, float] | None:
    """beta's profile at log beta ``lb``: (cost, lb, best log gain, its lower and upper bound), or None.

    The gain's range keeps alpha = c / beta inside [ALPHA_BETA_MIN, ALPHA_BETA_MAX] and c
    within the explicit step.
    """
    lo_b, hi_b = math.log(ALPHA_BETA_MIN), math.log(ALPHA_BETA_MAX)
    c_hi = math.log(min(ALPHA_BETA_MAX**2, data.gain_max))
    lo, hi = max(math.log(ALPHA_BETA_MIN**2), lo_b + lb), min(c_hi, hi_b + lb)
    if lo > hi:
        return None
    u, cost = _best_gain(data, math.exp(lb), lo, hi)
    return cost, lb, u, lo, hi


def _profile_cost(data: ReactionData, lb: float) -> float:
    p = _profile_point(data, lb)
    return math.inf if p is None else p[0]


def fit_reaction(data: ReactionData) -> dict:
    """The gain c = alpha beta and, where the reaction identifies it, beta.

    beta's profile is the least cost over the gain at each beta (bounded search in log c),
    on a grid over [ALPHA_BETA_MIN, ALPHA_BETA_MAX] refined around its minimum. Where beta is
    identified, the gain is the profile's minimum (a gain taken at a beta the data do not
    want would be biased); where it is not, beta = 1 runs, and the gain is the best one at
    beta = 1. Returns ``gain``, ``alpha``, ``beta`` (beta = 1 and alpha = c when
    beta is not identified), ``beta_identified``, ``beta_best`` (the profile's minimum,
    identified or not), ``gain_at_bound`` (the gain at the edge of its range: the data
    wanted more, or less), the RMS finger error [rad] at the fitted gain and the samples fitted.
    """
    lo_b, hi_b = math.log(ALPHA_BETA_MIN), math.log(ALPHA_BETA_MAX)
    c_lo, c_hi = math.log(ALPHA_BETA_MIN**2), math.log(min(ALPHA_BETA_MAX**2, data.gain_max))
    points = (_profile_point(data, float(lb)) for lb in np.linspace(lo_b, hi_b, _BETA_GRID))
    profile = [p for p in points if p is not None]
    k_best = profile.index(min(profile))
    left, right = profile[max(k_best - 1, 0)][1], profile[min(k_best + 1, len(profile) - 1)][1]
    refined = minimize_scalar(
        lambda lb: _profile_cost(data, lb),
        bounds=(left, right), method="bounded", options={"xatol": _BETA_XATOL},
    )  # fmt: skip
    best = min(profile[k_best], _profile_point(data, float(refined.x)) or profile[k_best])
    n = len(data.recorded) - 1
    residuals = n * data.recorded.shape[1]  # squared-error terms in the mean
    # The residual variance, floored at a recording's resolution: a fit that is exact (data
    # made without noise) must not make every tiny difference of cost look significant.
    floor = max(best[0], FINGER_RESOLUTION_RAD**2 * data.recorded.shape[1])
    # beta is identified when, on both sides of the best beta, the data exclude some beta
    # (deviance above the chi-square quantile) at which the best gain is free: a rise caused
    # by the bounds on alpha = c / beta says nothing about beta.
    excluded = [
        residuals * math.log(max(p[0], floor) / floor) > PROFILE_CHI2 and p[3] + 0.01 < p[2] < p[4] - 0.01
        for p in profile
    ]
    below = [e for e, p in zip(excluded, profile, strict=True) if p[1] < best[1]]
    above = [e for e, p in zip(excluded, profile, strict=True) if p[1] > best[1]]
    identified = any(below) and any(above)
    cost, lb, u = best[0], best[1], best[2]
    at_one = None if identified else _profile_point(data, 0.0)
    if at_one is not None:
        # beta is not identified, so beta = 1 is what runs: the gain is the best one at beta = 1
        # (the profile's flat minimum lies wherever rounding puts it, and the gain there with it).
        cost, u = at_one[0], at_one[2]
    gain = math.exp(u)
    beta = math.exp(lb) if identified else 1.0
    return {
        "gain": gain,
        "alpha": gain / beta,
        "beta": beta,
        "beta_identified": bool(identified),
        "beta_best": math.exp(lb),
        "gain_at_bound": bool(min(abs(u - c_lo), abs(u - c_hi)) < 0.02),
        "rms_error": math.sqrt(cost),
        "samples": n,
    }


def fit_trial_alpha_beta(grasp_model, trial, dt: float = DEFAULT_FIT_DT) -> dict:
    """:func:`fit_reaction` of one perturbed trial, with its name, grasp and mean speed before the onset.

    Also ``beta_effect`` [rad]: :meth:`ReactionData.beta_effect` at the fitted gain, beta's own
    effect on this reaction; and ``error_alignment``: :meth:`ReactionData.error_alignment`.
    """
    data = reaction_data(grasp_model, trial, dt)
    fit = fit_reaction(data)
    effect = data.beta_effect(fit["gain"], BETA_EFFECT_RANGE)
    return (
        {"trial": trial.name, "grasp": trial.grasp, "mean_speed": mean_speed_before(trial)}
        | fit
        | {"beta_effect": effect, "error_alignment": data.error_alignment()}
    )


def _fit_one(job):
    grasp_model, trial, dt = job
    return fit_trial_alpha_beta(grasp_model, trial, dt)


def fit_relations(rows) -> tuple[LinearFit, LinearFit | None, LinearFit | None]:
    """Fig. 9's lines through per-trial fits: (c vs speed, beta vs speed, alpha vs beta).

    beta's and alpha's lines are fitted on the trials that identify beta, and are None where
    fewer than 3 or than :data:`BETA_IDENTIFIED_SHARE` of the trials do.
    """
    speeds = [r["mean_speed"] for r in rows]
    gain = LinearFit.fit(speeds, [r["gain"] for r in rows])
    ident = [r for r in rows if r["beta_identified"]]
    if len(ident) < max(3, BETA_IDENTIFIED_SHARE * len(rows)):
        return gain, None, None
    beta = LinearFit.fit([r["mean_speed"] for r in ident], [r["beta"] for r in ident])
    return gain, beta, LinearFit.fit([r["beta"] for r in ident], [r["alpha"] for r in ident])


def fit_alpha_beta_from_trials(
    grasp_set, trials, progress=None, map_fn=None, dt: float = DEFAULT_FIT_DT
) -> AlphaBetaModel:
    """Fit every perturbed trial at step ``dt``, then the relations of Fig. 9.

    ``map_fn(fn, items)`` runs the per-trial fits (the slow step; default: the builtin
    ``map``, here in this process); :func:`cds_service.parallel.mapper` runs them on Ray.
    Trials are taken in name order; every :data:`HOLD_OUT_EVERY`-th is held out of the
    relations (when there are at least six) and scores them: ``held_out`` gives the RMS
    finger error of those trials reproduced with the predicted gains, beside the same with
    the fitted trials' mean gain (a relation that predicts nothing does no better than it).
    """
    trials = sorted(trials, key=lambda tr: tr.name)
    work = [(grasp_set[tr.grasp], tr, dt) for tr in trials]
    rows = []
    for row in (map_fn or map)(_fit_one, work):
        rows.append(row)
        if progress and len(rows) % 6 == 0:
            progress(f"alpha/beta: {len(rows)}/{len(work)} trials")
    held = set(range(HOLD_OUT_EVERY - 1, len(rows), HOLD_OUT_EVERY)) if len(rows) >= 6 else set()
    for i, r in enumerate(rows):
        r["held_out"] = i in held
    fitted = [r for r in rows if not r["held_out"]]
    model = AlphaBetaModel(*fit_relations(fitted), trials=rows, dt=dt)
    if held:  # the same relations, scored on the trials they did not see
        mean_gain = float(np.mean([r["gain"] for r in fitted]))
        pred, const = [], []
        for i in sorted(held):
            data = reaction_data(work[i][0], work[i][1], dt)
            a, b = model.predict(rows[i]["mean_speed"])
            pred.append(data.cost(a, b))
            const.append(data.cost(mean_gain, 1.0))
        held_out = {
            "trials": len(held),
            "rms_predicted": math.sqrt(float(np.mean(pred))),
            "rms_mean_gain": math.sqrt(float(np.mean(const))),
            "rms_fitted": math.sqrt(float(np.mean([rows[i]["rms_error"] ** 2 for i in held]))),
        }
        model = dataclasses.replace(model, held_out=held_out)
    return model
