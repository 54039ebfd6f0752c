"""``cds bench lasa``: SEDS on the LASA handwriting dataset, the SEDS authors' protocol.

Protocol (nbfigueroa/ds-opt evaluation scripts, see docs/benchmarks.md): the 26
single-pattern shapes; demos 1-4 train and 5-7 test, every 2nd sample; K by BIC
(K <= 15; BIC on every 20th training point, as plain BIC on densely sampled
trajectories always picks the largest K); objective ``mse``, at most 500 iterations per optimisation stage.
Metrics on train and test: velocity RMSE, e_dot, and DTW between each demo and
the reproduction integrated from its 20th sample (dt 0.01 s, <= 3000 steps,
stop within 0.1 of the target). The baseline is an unconstrained GMR with the
same K fitted by EM on the same data.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..datasets.lasa import LASA_SHAPES, load_lasa_shape
from ..learning.gmm import fit_gmm
from ..learning.gmr import GMR
from ..learning.metrics import direction_error, dtw_distance, velocity_rmse
from ..learning.seds import fit_seds
from ..learning.serialization import save_model

__all__ = ["REFERENCE_SEDS", "ShapeResult", "run_shape", "run_lasa", "format_table"]

#: Published SEDS figures (ds-opt results/seds_stats_all.mat, mean of 10 runs):
#: shape -> (rmse_train, rmse_test, edot_train, edot_test, K).
REFERENCE_SEDS = {
    "Angle": (4.693, 9.239, 0.021, 0.027, 5.0),
    "BendedLine": (4.128, 8.248, 0.304, 0.276, 9.3),
    "CShape": (4.037, 7.514, 0.062, 0.104, 7.5),
    "DoubleBendedLine": (3.023, 2.964, 0.181, 0.149, 5.4),
    "GShape": (2.876, 4.325, 0.020, 0.055, 5.8),
    "heee": (4.340, 6.012, 0.050, 0.071, 4.9),
    "JShape": (2.783, 5.059, 0.024, 0.111, 5.0),
    "JShape_2": (3.433, 13.941, 0.048, 0.104, 10.8),
    "Khamesh": (2.593, 5.336, 0.033, 0.080, 5.0),
    "Leaf_1": (4.859, 5.810, 0.241, 0.216, 5.5),
    "Leaf_2": (3.030, 3.354, 0.069, 0.098, 6.0),
    "Line": (3.535, 14.410, 0.039, 0.078, 4.1),
    "LShape": (3.290, 7.073, 0.036, 0.060, 4.0),
    "NShape": (5.783, 9.595, 0.095, 0.117, 6.0),
    "PShape": (2.746, 3.621, 0.029, 0.039, 4.7),
    "RShape": (2.767, 4.842, 0.036, 0.100, 4.7),
    "Saeghe": (3.332, 5.389, 0.059, 0.192, 4.8),
    "Sharpc": (4.442, 7.289, 0.035, 0.069, 4.0),
    "Sine": (1.785, 2.616, 0.016, 0.031, 5.5),
    "Snake": (3.715, 5.020, 0.117, 0.144, 4.0),
    "Spoon": (1.668, 2.519, 0.013, 0.025, 4.9),
    "Sshape": (6.348, 7.815, 0.063, 0.102, 4.0),
    "Trapezoid": (2.506, 4.430, 0.015, 0.043, 8.1),
    "Worm": (1.699, 2.185, 0.018, 0.035, 5.2),
    "WShape": (4.963, 5.647, 0.075, 0.111, 5.5),
    "Zshape": (4.698, 10.695, 0.027, 0.141, 7.7),
}
REFERENCE_MEAN = {
    "rmse_train": 3.580,
    "rmse_test": 6.344,
    "edot_train": 0.066,
    "edot_test": 0.099,
    "dtw_train": 2782.0,
    "dtw_test": 3954.0,
    "K": 5.7,
}

DT = 0.01
MAX_STEPS = 3000
STOP_RADIUS = 0.1
START_INDEX = 19  # the 20th sample
#: BIC model selection on every 20th training point (25 per demonstration): see fit_seds.
BIC_STRIDE = 20


@dataclass
class ShapeResult:
    """One shape's figures for SEDS and for the GMR baseline."""

    shape: str
    K: int
    rmse_train: float
    rmse_test: float
    edot_train: float
    edot_test: float
    dtw_train: float
    dtw_test: float
    fit_seconds: float
    stable: bool
    baseline_rmse_train: float
    baseline_rmse_test: float
    baseline_edot_train: float
    baseline_edot_test: float
    baseline_dtw_train: float
    baseline_dtw_test: float
    baseline_fit_seconds: float
    baseline_stable: bool


def _rollout(step, x0: np.ndarray) -> np.ndarray:
    """Euler roll-out of x_dot = step(x) from x0, protocol settings; stops if it blows up."""
    x = x0.copy()
    out = [x.copy()]
    for _ in range(MAX_STEPS):
        x = x + DT * step(x)
        if not np.all(np.isfinite(x)) or np.abs(x).max() > 1e6:
            break
        out.append(x.copy())
        if np.linalg.norm(x) < STOP_RADIUS:
            break
    return np.array(out)


def _mean_dtw(step, demos) -> float:
    return float(np.mean([dtw_distance(_rollout(step, pos[START_INDEX]), pos) for pos, _ in demos]))


def _gmr_is_stable(gmr: GMR) -> bool:
    sym = 0.5 * (gmr.A + np.swapaxes(gmr.A, 1, 2))
    return bool(np.all(np.linalg.eigvalsh(sym).max(axis=1) < 0) and np.abs(gmr.b).max() < 1e-9)


def run_shape(name: str, random_state: int = 0, models_out: str | None = None) -> ShapeResult:
    """Learn one shape with SEDS and the GMR baseline and measure both."""
    train, test = load_lasa_shape(name).split()
    X = np.vstack([p for p, _ in train])
    V = np.vstack([v for _, v in train])
    Xt = np.vstack([p for p, _ in test])
    Vt = np.vstack([v for _, v in test])

    t0 = time.perf_counter()
    # SEDS as published: every parameter optimised (the robots' learning fixes the gating; fit_seds).
    model = fit_seds(
        X, V, objective="mse", max_iter=500, random_state=random_state, bic_stride=BIC_STRIDE, gating="optimised"
    )
    fit_seconds = time.perf_counter() - t0
    k = model.n_components
    if models_out:
        Path(models_out).mkdir(parents=True, exist_ok=True)
        save_model(Path(models_out) / f"{name}.json", model)

    t0 = time.perf_counter()
    joint = fit_gmm(np.hstack([X, V]), k, random_state=random_state).gmm
    base = GMR(joint, [0, 1], [2, 3])
    base_seconds = time.perf_counter() - t0

    ours = _scores(model.velocity, model.velocity_one, (X, V, Xt, Vt), train, test)
    baseline = _scores(base.predict, base.predict_one, (X, V, Xt, Vt), train, test)
    return ShapeResult(
        shape=name,
        K=k,
        **ours,
        fit_seconds=fit_seconds,
        stable=model.stability().stable,
        **{f"baseline_{key}": value for key, value in baseline.items()},
        baseline_fit_seconds=base_seconds,
        baseline_stable=_gmr_is_stable(base),
    )


def _scores(predict, predict_one, data, train, test) -> dict:
    """RMSE, e_dot and DTW of one model on the train and test sets."""
    X, V, Xt, Vt = data
    return {
        "rmse_train": velocity_rmse(predict(X), V),
        "rmse_test": velocity_rmse(predict(Xt), Vt),
        "edot_train": direction_error(predict(X), V),
        "edot_test": direction_error(predict(Xt), Vt),
        "dtw_train": _mean_dtw(predict_one, train),
        "dtw_test": _mean_dtw(predict_one, test),
    }


def _shape_job(job) -> ShapeResult:
    return run_shape(*job)


def run_lasa(shapes=LASA_SHAPES, *, map_fn=None, random_state: int = 0, models_out=None, progress=None):
    """Run :func:`run_shape` on each shape; results in order.

    ``map_fn(fn, items)`` runs the shapes (default: the builtin ``map``, one after the
    other in this process; :func:`cds_service.parallel.mapper`: on Ray).
    """
    shapes = list(shapes)
    for s in shapes:
        if s not in LASA_SHAPES:
            from ..errors import ParameterError

            raise ParameterError(f"unknown LASA shape {s!r}; choose from {list(LASA_SHAPES)}")
    results = []
    for r in (map_fn or map)(_shape_job, [(s, random_state, models_out) for s in shapes]):
        results.append(r)
        if progress:
            progress(r)
    return results


def format_table(results) -> str:
    """The per-shape table, then means beside the reference SEDS and the GMR baseline."""
    head = (
        f"{'shape':<17}{'K':>3} {'rmse tr':>8}{'rmse te':>8}{'edot tr':>8}{'edot te':>8}"
        f"{'dtw tr':>8}{'dtw te':>8}{'fit s':>7} {'stable':<6}| {'ref rmse tr/te':>15} | "
        f"{'GMR rmse tr/te':>15}{'GMR edot te':>12}{'GMR stable':>11}"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        ref = REFERENCE_SEDS.get(r.shape)
        ref_s = f"{ref[0]:7.3f}/{ref[1]:7.3f}" if ref else ""
        lines.append(
            f"{r.shape:<17}{r.K:>3} {r.rmse_train:8.3f}{r.rmse_test:8.3f}{r.edot_train:8.3f}{r.edot_test:8.3f}"
            f"{r.dtw_train:8.0f}{r.dtw_test:8.0f}{r.fit_seconds:7.2f} {str(r.stable):<6}| {ref_s:>15} | "
            f"{r.baseline_rmse_train:7.3f}/{r.baseline_rmse_test:7.3f}{r.baseline_edot_test:12.3f}"
            f"{str(r.baseline_stable):>11}"
        )
    lines.append("-" * len(head))
    m = {
        key: float(np.mean([getattr(r, key) for r in results]))
        for key in asdict(results[0])
        if key not in ("shape", "stable", "baseline_stable")
    }
    names = [r.shape for r in results]
    ref_rows = [REFERENCE_SEDS[n] for n in names if n in REFERENCE_SEDS]
    ref_same = np.mean(ref_rows, axis=0) if ref_rows else None
    n_stable = sum(r.stable for r in results)
    lines.append(
        f"{'mean: SEDS (ours)':<21}{m['rmse_train']:8.3f}{m['rmse_test']:8.3f}{m['edot_train']:8.3f}"
        f"{m['edot_test']:8.3f}{m['dtw_train']:8.0f}{m['dtw_test']:8.0f}{m['fit_seconds']:7.2f} "
        f"{n_stable}/{len(results)} stable, mean K {m['K']:.1f}, max fit {max(r.fit_seconds for r in results):.2f} s"
    )
    if ref_same is not None:
        lines.append(
            f"{'mean: SEDS reference':<21}{ref_same[0]:8.3f}{ref_same[1]:8.3f}{ref_same[2]:8.3f}{ref_same[3]:8.3f}"
            f"{'':>16}{'':>8}  (published, same {len(ref_rows)} shapes; mean K {ref_same[4]:.1f})"
        )
    if len(ref_rows) == len(REFERENCE_SEDS):
        lines.append(
            f"{'':<21}{'':>32}{REFERENCE_MEAN['dtw_train']:8.0f}{REFERENCE_MEAN['dtw_test']:8.0f}"
            "  (published mean DTW, all 26 shapes)"
        )
    n_bstable = sum(r.baseline_stable for r in results)
    lines.append(
        f"{'mean: GMR baseline':<21}{m['baseline_rmse_train']:8.3f}{m['baseline_rmse_test']:8.3f}"
        f"{m['baseline_edot_train']:8.3f}{m['baseline_edot_test']:8.3f}{m['baseline_dtw_train']:8.0f}"
        f"{m['baseline_dtw_test']:8.0f}{m['baseline_fit_seconds']:7.2f} {n_bstable}/{len(results)} stable (same K, EM only)"
    )
    return "\n".join(lines)


def write_json(results, path) -> None:
    """One record per shape with the documented keys (plus baseline_* keys)."""
    Path(path).write_text(json.dumps([asdict(r) for r in results], indent=1) + "\n")
