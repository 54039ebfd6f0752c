"""alpha and beta from perturbed demonstrations (paper Sec. IV-B, Fig. 9).

For each perturbed trial, the (alpha, beta) with which the CDS best reproduces
the fingers after the onset are found by search; the master is closed on the
recorded hand, so only the coupling parameters explain the fingers. Then the
paper's two linear relations are fitted:

    beta  = b0 + b1 * v     (v: mean hand speed before the onset [m/s]; b1 < 0 in humans)
    alpha = a0 + a1 * beta  (a1 > 0: faster re-opening comes with larger re-opening)

and at run time alpha and beta are predicted from the hand speed observed before
a perturbation, clipped to [ALPHA_BETA_MIN, ALPHA_BETA_MAX]. A relation is used only
where the trials support its slope (p < 0.05, and inside the fitted range); otherwise
the trials' mean stands in for it, so that a slope that is noise (one a change of
floating-point rounding can flip) never decides the gains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize
from scipy.stats import t as student_t

from ..errors import ModelFormatError, ParameterError

__all__ = ["AlphaBetaModel", "LinearFit", "fit_trial_alpha_beta", "fit_alpha_beta_from_trials", "mean_speed_before"]

ALPHA_BETA_MIN = 0.1
ALPHA_BETA_MAX = 10.0
#: A fitted slope is used for prediction when its p-value is below this (else the mean).
SLOPE_SIGNIFICANCE = 0.05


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
    """Predicts (alpha, beta) from the mean hand speed before a perturbation."""

    beta_vs_speed: LinearFit
    alpha_vs_beta: LinearFit
    trials: list = field(default_factory=list, compare=False)

    @classmethod
    def default(cls) -> AlphaBetaModel:
        """alpha = beta = 1 whatever the speed (no perturbed demonstrations)."""
        return cls(LinearFit(0.0, 1.0, 0.0, 0), LinearFit(0.0, 1.0, 0.0, 0))

    def predict(self, mean_speed: float) -> tuple[float, float]:
        """(alpha, beta) for a mean hand speed [m/s] observed before the perturbation."""
        if not math.isfinite(mean_speed) or mean_speed < 0:
            raise ParameterError(f"mean hand speed must be finite and >= 0, got {mean_speed}")
        beta = min(ALPHA_BETA_MAX, max(ALPHA_BETA_MIN, float(self.beta_vs_speed.predict(mean_speed))))
        alpha = min(ALPHA_BETA_MAX, max(ALPHA_BETA_MIN, float(self.alpha_vs_beta.predict(beta))))
        return alpha, beta

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {
            "beta_vs_speed": vars(self.beta_vs_speed),
            "alpha_vs_beta": vars(self.alpha_vs_beta),
            "trials": list(self.trials),
        }

    @classmethod
    def from_dict(cls, data) -> AlphaBetaModel:
        """Inverse of :meth:`to_dict` (None gives the default)."""
        if data is None:
            return cls.default()
        try:
            return cls(
                LinearFit(**data["beta_vs_speed"]), LinearFit(**data["alpha_vs_beta"]), list(data.get("trials", []))
            )
        except (KeyError, TypeError) as exc:
            raise ModelFormatError(f"alpha_beta: malformed ({exc})") from None


def mean_speed_before(trial) -> float:
    """Mean hand speed from the start to the perturbation onset [m/s]."""
    i = trial.onset_index
    path = np.linalg.norm(np.diff(trial.hand_pos[: i + 1], axis=0), axis=1).sum()
    return float(path / max(trial.t[i] - trial.t[0], 1e-9))


def _inferred_fingers(cds, xi_m, dt) -> np.ndarray:
    """xi_f~ at every tick with the master closed on the recording (independent of alpha, beta)."""
    j = cds.slave_names.index("fingers")
    return np.array([cds.infer(xm + dt * cds.master.velocity_one(xm))[j] for xm in xi_m[:-1]])


def _finger_error(slave, tildes, xi_f, dt, alpha, beta) -> float:
    """Mean squared finger error of the coupled reproduction over the recorded ticks."""
    x = xi_f[0].copy()
    err = 0.0
    for i, tilde in enumerate(tildes, start=1):
        x, _ = slave.increment(x, tilde, alpha, beta, dt)
        d = x - xi_f[i]
        err += float(d @ d)
    return err / max(len(tildes), 1)


def fit_trial_alpha_beta(grasp_model, trial) -> dict:
    """(alpha, beta) that best reproduce one perturbed trial's fingers after the onset.

    Search: 63 starts over log(alpha beta) and log(alpha / beta), alpha and beta in
    [0.1, 10], the best three refined by Nelder-Mead. Returns the trial name, mean speed before the onset, alpha,
    beta and the RMS finger error [rad] of the best fit.
    """
    from .grasp_set import _goal_frame_trial

    if not trial.perturbed:
        raise ParameterError(f"trial {trial.name} is not perturbed")
    t, xi_m, xi_f, _ = _goal_frame_trial(trial, grasp_model.final_fingers, grasp_model.palm_rotation)
    i0 = trial.onset_index
    dt = float(np.mean(np.diff(t)))
    cds = grasp_model.cds
    slave = cds.slave("fingers")
    tildes = _inferred_fingers(cds, xi_m[i0:], dt)
    xf = xi_f[i0:]
    lo, hi = math.log(ALPHA_BETA_MIN), math.log(ALPHA_BETA_MAX)

    # Search in u = log(alpha * beta), w = log(alpha / beta): where the slave DS is
    # nearly linear the fingers depend on the product alone, a valley along w that
    # defeats a search in (log alpha, log beta).
    def ab(p):
        a, b = np.clip([(p[0] + p[1]) / 2, (p[0] - p[1]) / 2], lo, hi)
        return float(a), float(b)

    def cost(p):
        a, b = ab(p)
        return _finger_error(slave, tildes, xf, dt, math.exp(a), math.exp(b))

    starts = sorted(
        (cost(p), p) for p in ((u, w) for u in np.linspace(2 * lo, 2 * hi, 9) for w in np.linspace(lo - hi, hi - lo, 7))
    )
    best_cost, best_p = starts[0]
    for _, p in starts[:3]:  # the landscape has several valleys: refine the best three
        res = minimize(cost, p, method="Nelder-Mead", options={"xatol": 0.01, "fatol": 1e-12, "maxiter": 80})
        if res.fun < best_cost:
            best_cost, best_p = float(res.fun), res.x
    best_a, best_b = ab(best_p)
    return {
        "trial": trial.name,
        "grasp": trial.grasp,
        "mean_speed": mean_speed_before(trial),
        "alpha": math.exp(best_a),
        "beta": math.exp(best_b),
        "rms_error": math.sqrt(best_cost),
    }


def _fit_one(job):
    grasp_model, trial = job
    return fit_trial_alpha_beta(grasp_model, trial)


def fit_alpha_beta_from_trials(grasp_set, trials, progress=None, jobs: int = 1) -> AlphaBetaModel:
    """Fit every perturbed trial (in ``jobs`` processes), then the two linear relations of Fig. 9."""
    work = [(grasp_set[tr.grasp], tr) for tr in trials]
    rows = []

    def done(row):
        rows.append(row)
        if progress and len(rows) % 6 == 0:
            progress(f"alpha/beta: {len(rows)}/{len(work)} trials")

    if jobs <= 1 or len(work) < 2:
        for job in work:
            done(_fit_one(job))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
            for row in pool.map(_fit_one, work, chunksize=max(1, len(work) // (4 * jobs))):
                done(row)
    speeds = [r["mean_speed"] for r in rows]
    betas = [r["beta"] for r in rows]
    alphas = [r["alpha"] for r in rows]
    return AlphaBetaModel(LinearFit.fit(speeds, betas), LinearFit.fit(betas, alphas), rows)
