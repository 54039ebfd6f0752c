"""``cds bench gmr``: cost of one GMR query and of a batch, beside a naive GMR.

The model is K = 8 components over 3 inputs and 3 outputs (the master DS size).
The baseline is the GMR most people write first: per query, per component,
scipy's multivariate normal density and a fresh solve of Sigma_I.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.stats import multivariate_normal

from ..learning.gmm import GaussianMixture
from ..learning.gmr import GMR

__all__ = ["random_gmm", "naive_gmr", "run"]


def random_gmm(k: int = 8, d_in: int = 3, d_out: int = 3, random_state=0) -> GaussianMixture:
    """A well-conditioned random joint mixture for timing."""
    rng = np.random.default_rng(random_state)
    d = d_in + d_out
    covs = []
    for _ in range(k):
        q = rng.normal(size=(d, d))
        covs.append(q @ q.T / d + 0.1 * np.eye(d))
    pri = rng.uniform(0.5, 1.5, k)
    return GaussianMixture(pri / pri.sum(), rng.normal(size=(k, d)), np.array(covs))


def naive_gmr(gmm: GaussianMixture, x: np.ndarray, d_in: int) -> np.ndarray:
    """Textbook GMR for one query, recomputing everything (the baseline)."""
    w = np.array(
        [
            p * multivariate_normal.pdf(x, m[:d_in], c[:d_in, :d_in])
            for p, m, c in zip(gmm.priors, gmm.means, gmm.covariances, strict=True)
        ]
    )
    w = w / w.sum()
    out = np.zeros(gmm.n_dims - d_in)
    for wk, m, c in zip(w, gmm.means, gmm.covariances, strict=True):
        out += wk * (m[d_in:] + c[d_in:, :d_in] @ np.linalg.solve(c[:d_in, :d_in], x - m[:d_in]))
    return out


def _per_call(fn, n: int, repeats: int = 7) -> tuple[float, float]:
    """Median and minimum over ``repeats`` of the mean time per call [s]."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t0) / n)
    return float(np.median(times)), float(np.min(times))


def run(print_fn=print) -> dict:
    """Time single and batched queries and print them beside the baseline."""
    gmm = random_gmm()
    gmr = GMR(gmm, [0, 1, 2], [3, 4, 5])
    rng = np.random.default_rng(1)
    x = rng.normal(size=3)
    X = rng.normal(size=(1000, 3))
    assert np.allclose(gmr.predict_one(x), naive_gmr(gmm, x, 3))
    one, one_min = _per_call(lambda: gmr.predict_one(x), 5000)
    checked, _ = _per_call(lambda: gmr.predict(x), 2000)
    batch, _ = _per_call(lambda: gmr.predict(X), 50)
    base, _ = _per_call(lambda: naive_gmr(gmm, x, 3), 300)
    res = {
        "single_us": one * 1e6,
        "single_min_us": one_min * 1e6,
        "single_validated_us": checked * 1e6,
        "batch_1000_us": batch * 1e6,
        "batch_per_point_us": batch * 1e3,
        "baseline_single_us": base * 1e6,
    }
    print_fn("GMR, K = 8, 3 inputs -> 3 outputs (median of 7 runs)")
    print_fn(
        f"  single query, predict_one          {res['single_us']:9.1f} us   (target <= 20 us; best run {res['single_min_us']:.1f} us)"
    )
    print_fn(f"  single query, predict (validated)  {res['single_validated_us']:9.1f} us")
    print_fn(
        f"  batch of 1000, predict             {res['batch_1000_us']:9.1f} us   ({res['batch_per_point_us']:.2f} us per point)"
    )
    print_fn(
        f"  baseline: naive scipy GMR, single  {res['baseline_single_us']:9.1f} us   ({res['baseline_single_us'] / res['single_us']:.0f}x slower)"
    )
    return res
