"""``cds bench alphabeta``: can the alpha/beta fit give back a relation it was handed?

A recovery study of the paper's Fig. 9 (issue 18). Perturbed trials are made by the
CDS itself (Algorithm 1, explicit step, at the service's 100 Hz, recorded at 50 Hz
like the demonstrations, with the generator's noise), on a finger slave learned
from synthetic demonstrations:

- the hand runs the learned master DS, its speed scaled per trial (0.6-1.5 times), from
  a random start; in the closing phase (2-4 cm from the target) the target jumps 8-14 cm
  sideways;
- after the jump the fingers follow Algorithm 1 at known gains. In the *related* set the
  gain ``c = alpha beta`` and ``beta`` are linear in the mean hand speed before the jump
  (:data:`TRUTH`) with noise; in the *null* set they are drawn independently of it over
  the same ranges.

Each trial is fitted as the grasp set's learning fits it
(:func:`~cds_service.cds.alpha_beta.fit_trial_alpha_beta`), and the relations are
refitted on the fitted values. The figures are the recovered slope and intercept with
studentised bootstrap 95 % intervals (trials resampled) against the truth, the share of fits at a
bound, how many trials identify beta, and the null's slope interval: the baseline a
relation must beat. Seeds: trial k of the related set draws from the stream ``(seed, 0, k)``,
of the null from ``(seed, 1, k)``, demonstration i of the grasp set from ``(seed, 2, i)``: two
seeds share no draw, so a run over several seeds repeats the study independently.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..cds.alpha_beta import (
    BETA_EFFECT_RANGE,
    fit_relations,
    fit_trial_alpha_beta,
)
from ..cds.model import EXPLICIT_STEP_LIMIT
from ..demos.format import Trial
from ..errors import ParameterError

__all__ = [
    "TRUTH", "TUNING_SEEDS", "make_trial", "learn_models", "bootstrap_ci", "run", "run_seeds", "format_report",
    "format_seeds",
]  # fmt: skip

#: The seeds the study's design (ranges, noise, the fit's analysis) was tried on; figures are
#: reported on others (the CLI's default starts at 50000).
TUNING_SEEDS = range(1000, 30000)

#: The relations the related set is made with: value = intercept + slope * mean speed [m/s].
TRUTH = {"gain": {"intercept": 3.0, "slope": -3.0}, "beta": {"intercept": 1.6, "slope": -1.5}}
#: c is clipped to (and, in the null, drawn from) this range, and to the slave's explicit limit at
#: 100 Hz (2.8-4.1 on the slaves measured; the truth's c stays below 2.3 over the study's speeds).
_GAIN_RANGE = (0.4, 2.6)
_BETA_RANGE = (0.3, 1.6)
_DT = 0.01  # the service's period
_RECORD_EVERY = 2  # 50 Hz recordings
#: The grasp whose finger slave the study runs on by default.
DEFAULT_GRASP = "power_palm_down"


def learn_models(seed: int, grasp: str):
    """The grasp set the study's trials are made with: ``grasp`` learned from 10 synthetic reaches of ``seed``."""
    from ..cds.grasp_set import learn_grasp_set
    from ..demos.generator import generate_trial

    trials = [generate_trial(grasp, random_state=(seed, 2, i), name=f"u{i:02d}") for i in range(10)]
    return learn_grasp_set(trials, fit_alpha_beta=False, random_state=seed)


def _truth(speed: float, rng, related: bool, gain_max: float) -> tuple[float, float, bool]:
    """(c, beta) for a trial, and whether c had to be clipped to the slave's explicit step."""
    if related:
        gain = TRUTH["gain"]["intercept"] + TRUTH["gain"]["slope"] * speed + rng.normal(0.0, 0.1)
        beta = TRUTH["beta"]["intercept"] + TRUTH["beta"]["slope"] * speed + rng.normal(0.0, 0.05)
    else:
        gain, beta = rng.uniform(*_GAIN_RANGE), rng.uniform(*_BETA_RANGE)
    hi = min(_GAIN_RANGE[1], gain_max)
    clipped = gain > hi
    return float(np.clip(gain, _GAIN_RANGE[0], hi)), float(np.clip(beta, *_BETA_RANGE)), bool(clipped)


def make_trial(grasp_model, rng, related: bool, name: str) -> tuple[Trial, dict]:
    """One perturbed trial made by the CDS at known gains; returns it and its truth."""
    cds = grasp_model.cds
    fingers = cds.slave("fingers")
    j = cds.slave_names.index("fingers")
    scale = rng.uniform(0.6, 1.5)
    xm = np.array([-0.22, -0.08, 0.09]) + rng.uniform(-0.03, 0.03, 3)
    onset_d = rng.uniform(0.02, 0.04)
    side = np.array([0.0, 1.0, 0.0]) * rng.choice([-1.0, 1.0]) * rng.uniform(0.08, 0.14)
    xf = cds.infer(xm)[j].copy()
    target = np.zeros(3)
    t, hand, fing, targets = [], [], [], []
    onset = None
    gains = (1.0, 1.0)
    clipped = False
    # Algorithm 1's explicit step, as the service runs it: c dt L <= 0.5 on this slave.
    gain_max = EXPLICIT_STEP_LIMIT / (_DT * fingers.lipschitz)
    path = 0.0
    for k in range(int(4.0 / _DT)):
        if onset is None and np.linalg.norm(xm) < onset_d:
            onset = k * _DT
            target = side.copy()
            xm = xm - side  # the hand stays; its offset from the new target grows
            speed = path / max(onset, 1e-9)
            gain, beta, clipped = _truth(speed, rng, related, gain_max)
            gains = (gain, beta)
        if k % _RECORD_EVERY == 0:
            t.append(k * _DT)
            hand.append(target + xm)
            fing.append(xf.copy())
            targets.append(target.copy())
        v = scale * cds.master.velocity_one(xm)
        path += float(np.linalg.norm(v)) * _DT
        xm = xm + _DT * v
        c, beta = gains
        xf, _ = fingers.increment(xf, cds.infer(xm)[j], c / beta, beta, _DT)
        if onset is not None and k * _DT > onset + 1.0:
            break
    if onset is None:
        raise ParameterError(f"trial {name}: the hand never came within {onset_d:.3f} m of the target")
    n = len(t)
    trial = Trial(
        name=name,
        t=np.array(t),
        hand_pos=np.array(hand) + rng.normal(0.0, 0.0005, (n, 3)),
        hand_quat=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
        fingers=grasp_model.final_fingers + np.array(fing) + rng.normal(0.0, 0.004, (n, 9)),
        target_pos=np.array(targets),
        target_quat=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
        grasp=grasp_model.name,
        object_size=0.045,
        perturbed=True,
        onset_time=float(onset),
        synthetic=True,
    )
    return trial, {"gain": gains[0], "beta": gains[1], "alpha": gains[0] / gains[1], "clipped": clipped}


def _fit_job(job):
    grasp_model, seed, related, name = job
    trial, truth = make_trial(grasp_model, np.random.default_rng(seed), related, name)
    fit = fit_trial_alpha_beta(grasp_model, trial, dt=_DT)  # with beta's own effect at the fitted c
    return fit | {"truth": truth}


def _line_with_se(x: np.ndarray, y: np.ndarray):
    """Least squares y = a + b x along the last axis: (b, a, se(b), se(a)), classical standard errors."""
    n = x.shape[-1]
    xm, ym = x.mean(-1, keepdims=True), y.mean(-1, keepdims=True)
    sxx = ((x - xm) ** 2).sum(-1)
    b = ((x - xm) * (y - ym)).sum(-1) / sxx
    a = ym[..., 0] - b * xm[..., 0]
    s2 = ((y - (a[..., None] + b[..., None] * x)) ** 2).sum(-1) / (n - 2)
    return b, a, np.sqrt(s2 / sxx), np.sqrt(s2 * (1.0 / n + xm[..., 0] ** 2 / sxx))


def bootstrap_ci(x, y, rng, n: int = 2000) -> dict:
    """95 % studentised (bootstrap-t) intervals for a line's slope and intercept, trials resampled.

    Each resample's estimate is standardised by its own standard error; the interval is
    ``estimate - q * se`` at that t's 97.5 and 2.5 % quantiles. Second-order accurate where
    the percentile interval is first-order: on 40 trials with the study's speeds and c drawn
    independently of them, the percentile interval missed a zero slope 6.7 % of the time and
    the bootstrap-t 5.6 % (1000 simulated draws, 1000 resamples each).
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 3 or np.ptp(x) == 0:
        raise ParameterError(f"a bootstrap interval needs at least 3 trials with spread speeds, got {len(x)}")
    b, a, se_b, se_a = _line_with_se(x, y)
    i = rng.integers(0, len(x), (n, len(x)))
    i = i[np.ptp(x[i], axis=1) > 0]  # a resample of one speed has no line
    bb, ba, bse_b, bse_a = _line_with_se(x[i], y[i])
    q = [97.5, 2.5]
    out = {}
    for part, est, se, boot, boot_se in (("slope", b, se_b, bb, bse_b), ("intercept", a, se_a, ba, bse_a)):
        ok = boot_se > 0
        if se == 0 or not ok.any():  # an exact line: no spread to standardise
            out[part] = [float(est), float(est)]
            continue
        t_hi, t_lo = np.percentile((boot[ok] - est) / boot_se[ok], q)
        out[part] = [float(est - t_hi * se), float(est - t_lo * se)]
    return out


def run(trials: int = 40, seed: int = 0, map_fn=None, progress=print, grasp: str = DEFAULT_GRASP) -> dict:
    """The study on ``grasp``'s finger slave: ``trials`` related and ``trials`` null trials; the JSON-ready report.

    ``map_fn(fn, items)`` runs the fits (default: the builtin ``map``, in this process;
    :func:`cds_service.parallel.mapper`: on Ray).
    """
    if trials < 3:
        raise ParameterError(f"the study needs at least 3 trials per set to fit a line, got {trials}")
    from ..demos.generator import grasp_specs

    if grasp not in grasp_specs():
        raise ParameterError(f"unknown grasp {grasp!r}; choose one of {list(grasp_specs())}")
    gm = learn_models(seed, grasp)[grasp]
    work = [(gm, (seed, 0, k), True, f"related{k:03d}") for k in range(trials)]
    work += [(gm, (seed, 1, k), False, f"null{k:03d}") for k in range(trials)]
    progress(f"  fitting {len(work)} CDS-made trials ({trials} related to speed, {trials} null)")
    rows = list((map_fn or map)(_fit_job, work))
    related = [r for r in rows if r["trial"].startswith("related")]
    null = [r for r in rows if r["trial"].startswith("null")]
    rng = np.random.default_rng(seed)
    recovered: dict[str, dict | None] = {}
    ci95: dict[str, dict | None] = {}
    gain_fit, beta_fit, _ = fit_relations(related)  # as cds learn fits them
    identified = [r for r in related if r["beta_identified"]]
    for key, f, use in (("gain", gain_fit, related), ("beta", beta_fit, identified)):
        if f is None:
            recovered[key], ci95[key] = None, None
            continue
        recovered[key] = {"slope": f.slope, "intercept": f.intercept, "r2": f.r2, "p_value": f.p_value, "n": f.n}
        ci95[key] = bootstrap_ci([r["mean_speed"] for r in use], [r[key] for r in use], rng)
    null_gain = bootstrap_ci([r["mean_speed"] for r in null], [r["gain"] for r in null], rng)
    gain_err = [abs(math.log(r["gain"] / r["truth"]["gain"])) for r in related]
    return {
        "grasp": grasp,
        "truth": TRUTH,
        "recovered": recovered,
        "ci95": ci95,
        "at_bounds": sum(r["gain_at_bound"] for r in rows) / len(rows),
        "beta_identified": sum(r["beta_identified"] for r in rows) / len(rows),
        "truth_clipped": sum(r["truth"]["clipped"] for r in rows) / len(rows),
        # beta's own effect: the reactions at the trial's fitted c with beta at either end of its range.
        "beta_effect_median_rad": float(np.median([r["beta_effect"] for r in rows])),
        # -1: the reaction starts on the side of the attractor no demonstration came from.
        "error_alignment_median": float(np.median([r["error_alignment"] for r in rows])),
        "null_slope_ci95": null_gain["slope"],
        "gain_log_error_median": float(np.median(gain_err)),
        "speed_range": [min(r["mean_speed"] for r in rows), max(r["mean_speed"] for r in rows)],
        "trials": [{k: v for k, v in r.items() if k != "grasp"} for r in rows],
    }


def _inside(rep: dict, key: str, part: str) -> bool | None:
    if rep["recovered"][key] is None:
        return None
    lo, hi = rep["ci95"][key][part]
    return bool(lo <= rep["truth"][key][part] <= hi)


def _null_contains_0(rep: dict) -> bool:
    lo, hi = rep["null_slope_ci95"]
    return bool(lo <= 0.0 <= hi)


def run_seeds(seeds, trials: int = 40, map_fn=None, progress=print, grasp: str = DEFAULT_GRASP) -> dict:
    """:func:`run` on each seed; the first seed's report, with ``repeats``: one summary per seed."""
    reports = []
    for seed in seeds:
        progress(f"seed {seed}")
        reports.append(run(trials, seed, map_fn, progress, grasp))
    out = dict(reports[0])
    out["repeats"] = [
        {
            "seed": seed,
            "inside": {f"{k}_{p}": _inside(r, k, p) for k in ("gain", "beta") for p in ("slope", "intercept")},
            "recovered": r["recovered"],
            "ci95": r["ci95"],
            "null_slope_ci95": r["null_slope_ci95"],
            "null_contains_0": _null_contains_0(r),
            "beta_identified": r["beta_identified"],
            "at_bounds": r["at_bounds"],
            "truth_clipped": r["truth_clipped"],
            "beta_effect_median_rad": r["beta_effect_median_rad"],
            "error_alignment_median": r["error_alignment_median"],
        }
        for seed, r in zip(seeds, reports, strict=True)
    ]
    return out


def format_seeds(rep: dict) -> str:
    """One line per seed: which truths lie inside their intervals, and the null."""
    mark = {True: "yes", False: "NO", None: "n/i"}
    lines = [
        f"{'seed':>6}{'c slope':>9}{'c icpt':>8}{'b slope':>9}{'b icpt':>8}{'b slope 95 %':>20}{'null c':>8}"
        f"{'beta id':>9}{'b effect':>10}{'align':>7}{'bound':>7}{'clip':>6}"
    ]
    for r in rep["repeats"]:
        i = r["inside"]
        ci = r["ci95"]["beta"]
        b_ci = "-" if ci is None else f"[{ci['slope'][0]:.2f}, {ci['slope'][1]:.2f}]"
        lines.append(
            f"{r['seed']:>6}{mark[i['gain_slope']]:>9}{mark[i['gain_intercept']]:>8}{mark[i['beta_slope']]:>9}"
            f"{mark[i['beta_intercept']]:>8}{b_ci:>20}{mark[r['null_contains_0']]:>8}{100 * r['beta_identified']:>8.0f}%"
            f"{1000 * r['beta_effect_median_rad']:>6.1f} mr{r['error_alignment_median']:>7.2f}"
            f"{100 * r['at_bounds']:>6.0f}%{100 * r['truth_clipped']:>5.0f}%"
        )
    n = len(rep["repeats"])
    count = {k: sum(r["inside"][k] is True for r in rep["repeats"]) for k in rep["repeats"][0]["inside"]}
    nulls = sum(r["null_contains_0"] for r in rep["repeats"])
    detected = sum(
        r["ci95"]["beta"] is not None and (r["ci95"]["beta"]["slope"][1] < 0 or r["ci95"]["beta"]["slope"][0] > 0)
        for r in rep["repeats"]
    )
    lines.append(
        f"inside on {n} seeds: c slope {count['gain_slope']}, c intercept {count['gain_intercept']},"
        f" beta slope {count['beta_slope']}, beta intercept {count['beta_intercept']}"
        f" (n/i: beta identified in fewer than half the trials); beta slope interval excludes 0 on {detected};"
        f" null c interval contains 0 on {nulls}"
    )
    return "\n".join(lines)


def format_report(rep: dict) -> str:
    """The study's figures as text, the truth beside them."""
    lines = [
        f"grasp {rep['grasp']}: speeds before the jump: {rep['speed_range'][0]:.3f}-{rep['speed_range'][1]:.3f} m/s;"
        f" fits at a bound: {100 * rep['at_bounds']:.0f} %; beta identified in {100 * rep['beta_identified']:.0f} %"
        f" of the trials; median |log(c_fit / c_true)| {rep['gain_log_error_median']:.3f}; beta's own effect"
        f" (beta {BETA_EFFECT_RANGE[0]} against {BETA_EFFECT_RANGE[1]} at the trial's fitted c) {1000 * rep['beta_effect_median_rad']:.1f}"
        " mrad median (the recording's noise: 4 mrad a motor); the reaction's first error against the side the"
        f" slave was taught on: cosine {rep['error_alignment_median']:.2f} median",
        f"{'relation':<36}{'truth':>10}{'recovered':>16}{'95 % interval':>22}{'inside':>8}",
    ]
    for key, label in (("gain", "c = alpha beta vs speed"), ("beta", "beta vs speed")):
        for part in ("slope", "intercept"):
            truth = rep["truth"][key][part]
            if rep["recovered"][key] is None:
                lines.append(f"{label + ' ' + part:<36}{truth:>10.2f}{'not identified':>16}")
                continue
            lo, hi = rep["ci95"][key][part]
            inside = "yes" if _inside(rep, key, part) else "NO"
            lines.append(
                f"{label + ' ' + part:<36}{truth:>10.2f}{rep['recovered'][key][part]:>16.2f}"
                f"{f'[{lo:.2f}, {hi:.2f}]':>22}{inside:>8}"
            )
    lo, hi = rep["null_slope_ci95"]
    lines.append(
        f"{'null: c vs speed slope':<36}{0.0:>10.2f}{'':>16}{f'[{lo:.2f}, {hi:.2f}]':>22}"
        f"{'yes' if _null_contains_0(rep) else 'NO':>8}"
    )
    return "\n".join(lines)


def write_json(rep: dict, path) -> Path:
    """Write the report (JSON)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rep, indent=1) + "\n")
    return path
