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
bootstrap 95 % intervals (trials resampled) against the truth, the share of fits at a
bound, how many trials identify beta, and the null's slope interval: the baseline a
relation must beat. Seeds: trial k of the related set uses ``seed + k``, of the null
``seed + 10000 + k``; the grasp set is learned from seed ``seed``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..cds.alpha_beta import LinearFit, fit_trial_alpha_beta, mean_speed_before
from ..demos.format import Trial
from ..errors import ParameterError

__all__ = ["TRUTH", "make_trial", "run", "format_report"]

#: The relations the related set is made with: value = intercept + slope * mean speed [m/s].
TRUTH = {"gain": {"intercept": 4.0, "slope": -4.0}, "beta": {"intercept": 1.6, "slope": -1.5}}
_GAIN_RANGE = (0.4, 3.8)  # clipped to (and, in the null, drawn from): below the explicit limit at 100 Hz
_BETA_RANGE = (0.3, 1.6)
_DT = 0.01  # the service's period
_RECORD_EVERY = 2  # 50 Hz recordings
#: The grasp whose finger slave the study runs on by default.
DEFAULT_GRASP = "power_palm_down"


def _learn(seed: int, grasp: str):
    from ..cds.grasp_set import learn_grasp_set
    from ..demos.generator import generate_trial

    trials = [generate_trial(grasp, random_state=seed + i, name=f"u{i:02d}") for i in range(10)]
    return learn_grasp_set(trials, fit_alpha_beta=False, random_state=seed)


def _truth(speed: float, rng, related: bool) -> tuple[float, float]:
    if related:
        gain = TRUTH["gain"]["intercept"] + TRUTH["gain"]["slope"] * speed + rng.normal(0.0, 0.1)
        beta = TRUTH["beta"]["intercept"] + TRUTH["beta"]["slope"] * speed + rng.normal(0.0, 0.05)
    else:
        gain, beta = rng.uniform(*_GAIN_RANGE), rng.uniform(*_BETA_RANGE)
    return float(np.clip(gain, *_GAIN_RANGE)), float(np.clip(beta, *_BETA_RANGE))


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
    path = 0.0
    for k in range(int(4.0 / _DT)):
        if onset is None and np.linalg.norm(xm) < onset_d:
            onset = k * _DT
            target = side.copy()
            xm = xm - side  # the hand stays; its offset from the new target grows
            speed = path / max(onset, 1e-9)
            gains = _truth(speed, rng, related)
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
    return trial, {"gain": gains[0], "beta": gains[1], "alpha": gains[0] / gains[1]}


def _fit_job(job):
    grasp_model, seed, related, name = job
    trial, truth = make_trial(grasp_model, np.random.default_rng(seed), related, name)
    fit = fit_trial_alpha_beta(grasp_model, trial, dt=_DT)
    return fit | {"truth": truth, "speed": mean_speed_before(trial)}


def _bootstrap(x, y, rng, n: int = 2000) -> dict:
    x, y = np.asarray(x), np.asarray(y)
    slopes, intercepts = [], []
    for _ in range(n):
        i = rng.integers(0, len(x), len(x))
        if np.ptp(x[i]) == 0:
            continue
        f = LinearFit.fit(x[i], y[i])
        slopes.append(f.slope)
        intercepts.append(f.intercept)
    q = [2.5, 97.5]
    return {"slope": np.percentile(slopes, q).tolist(), "intercept": np.percentile(intercepts, q).tolist()}


def run(trials: int = 40, seed: int = 0, jobs: int = 2, progress=print, grasp: str = DEFAULT_GRASP) -> dict:
    """The study on ``grasp``'s finger slave: ``trials`` related and ``trials`` null trials; the JSON-ready report."""
    if trials < 3:
        raise ParameterError(f"the study needs at least 3 trials per set to fit a line, got {trials}")
    from ..demos.generator import GRASP_SPECS

    if grasp not in GRASP_SPECS:
        raise ParameterError(f"unknown grasp {grasp!r}; choose one of {list(GRASP_SPECS)}")
    gm = _learn(seed, grasp)[grasp]
    work = [(gm, seed + k, True, f"related{k:03d}") for k in range(trials)]
    work += [(gm, seed + 10000 + k, False, f"null{k:03d}") for k in range(trials)]
    progress(f"  fitting {len(work)} CDS-made trials ({trials} related to speed, {trials} null) in {jobs} process(es)")
    if jobs <= 1:
        rows = [_fit_job(w) for w in work]
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
            rows = list(pool.map(_fit_job, work, chunksize=4))
    related = [r for r in rows if r["trial"].startswith("related")]
    null = [r for r in rows if r["trial"].startswith("null")]
    rng = np.random.default_rng(seed)
    recovered: dict[str, dict | None] = {}
    ci95: dict[str, dict | None] = {}
    for key in ("gain", "beta"):
        use = related if key == "gain" else [r for r in related if r["beta_identified"]]
        if len(use) < 3:
            recovered[key], ci95[key] = None, None
            continue
        f = LinearFit.fit([r["speed"] for r in use], [r[key] for r in use])
        recovered[key] = {"slope": f.slope, "intercept": f.intercept, "r2": f.r2, "p_value": f.p_value, "n": f.n}
        ci95[key] = _bootstrap([r["speed"] for r in use], [r[key] for r in use], rng)
    null_gain = _bootstrap([r["speed"] for r in null], [r["gain"] for r in null], rng)
    gain_err = [abs(math.log(r["gain"] / r["truth"]["gain"])) for r in related]
    return {
        "grasp": grasp,
        "truth": TRUTH,
        "recovered": recovered,
        "ci95": ci95,
        "at_bounds": sum(r["gain_at_bound"] for r in rows) / len(rows),
        "beta_identified": sum(r["beta_identified"] for r in rows) / len(rows),
        "null_slope_ci95": null_gain["slope"],
        "gain_log_error_median": float(np.median(gain_err)),
        "speed_range": [min(r["speed"] for r in rows), max(r["speed"] for r in rows)],
        "trials": [{k: v for k, v in r.items() if k != "grasp"} for r in rows],
    }


def format_report(rep: dict) -> str:
    """The study's figures as text, the truth beside them."""
    lines = [
        f"grasp {rep['grasp']}: speeds before the jump: {rep['speed_range'][0]:.3f}-{rep['speed_range'][1]:.3f} m/s;"
        f" fits at a bound: {100 * rep['at_bounds']:.0f} %; beta identified in {100 * rep['beta_identified']:.0f} %"
        f" of the trials; median |log(c_fit / c_true)| {rep['gain_log_error_median']:.3f}",
        f"{'relation':<36}{'truth':>10}{'recovered':>16}{'95 % interval':>22}{'inside':>8}",
    ]
    for key, label in (("gain", "c = alpha beta vs speed"), ("beta", "beta vs speed")):
        for part in ("slope", "intercept"):
            truth = rep["truth"][key][part]
            if rep["recovered"][key] is None:
                lines.append(f"{label + ' ' + part:<36}{truth:>10.2f}{'not identified':>16}")
                continue
            lo, hi = rep["ci95"][key][part]
            inside = "yes" if lo <= truth <= hi else "NO"
            lines.append(
                f"{label + ' ' + part:<36}{truth:>10.2f}{rep['recovered'][key][part]:>16.2f}"
                f"{f'[{lo:.2f}, {hi:.2f}]':>22}{inside:>8}"
            )
    lo, hi = rep["null_slope_ci95"]
    lines.append(
        f"{'null: c vs speed slope':<36}{0.0:>10.2f}{'':>16}{f'[{lo:.2f}, {hi:.2f}]':>22}"
        f"{'yes' if lo <= 0 <= hi else 'NO':>8}"
    )
    return "\n".join(lines)


def write_json(rep: dict, path) -> Path:
    """Write the report (JSON)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rep, indent=1) + "\n")
    return path
