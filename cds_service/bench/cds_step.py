"""``cds bench cds``: cost of one full CDS step (Algorithm 1), beside a naive step.

The model is the product's size at its largest: master d = 3, finger slave d = 9,
orientation slave d = 3, Psi = norm, K = 8 in every mixture. The baseline runs
the same step with the textbook GMR (scipy densities, a fresh solve per query).
The step is timed as the control loop runs it: each step takes the state the
previous one returned.
"""

from __future__ import annotations

import time

import numpy as np

from ..cds.coupling import as_coupling
from ..cds.model import CDSModel, CDSState, CouplingParams, Slave, step
from ..learning.gmm import GaussianMixture
from ..learning.seds import StableDS
from ..learning.serialization import LabeledGMM
from .gmr_speed import naive_gmr

__all__ = ["random_cds", "run"]


def _random_stable(rng, d, k=8) -> StableDS:
    A = []
    for _ in range(k):
        M = rng.normal(size=(d, d))
        S = rng.normal(size=(d, d))
        A.append(-(M @ M.T / d + 0.5 * np.eye(d)) + 0.3 * (S - S.T))
    covs = []
    for _ in range(k):
        q = rng.normal(size=(d, d))
        covs.append(q @ q.T / d + 0.05 * np.eye(d))
    pri = rng.uniform(0.5, 1.5, k)
    return StableDS(
        pri / pri.sum(),
        rng.normal(size=(k, d)) * 0.2,
        np.array(covs),
        np.array(A),
        np.zeros(d),
        np.array([0.01 * np.eye(d)] * k),
    )


def _random_inference(rng, d, k=8) -> LabeledGMM:
    D = d + 1
    covs = []
    for _ in range(k):
        q = rng.normal(size=(D, D))
        covs.append(q @ q.T / D + 0.05 * np.eye(D))
    pri = rng.uniform(0.5, 1.5, k)
    return LabeledGMM(GaussianMixture(pri / pri.sum(), rng.normal(size=(k, D)), np.array(covs)), [0], list(range(1, D)))


def random_cds(random_state=0) -> CDSModel:
    """A CDS of the product's size with K = 8 everywhere."""
    rng = np.random.default_rng(random_state)
    slaves = (
        Slave("fingers", _random_inference(rng, 9), _random_stable(rng, 9)),
        Slave("orientation", _random_inference(rng, 3), _random_stable(rng, 3)),
    )
    return CDSModel(_random_stable(rng, 3), slaves, as_coupling("norm"))


def _naive_step(model: CDSModel, xi_m, xi_s, params):
    m = model.master.to_gmm()
    v_m = naive_gmr(m, xi_m, 3)
    xm = xi_m + v_m * params.dt
    psi = np.array([np.linalg.norm(xm)])
    out = []
    for s, x in zip(model.slaves, xi_s, strict=True):
        tilde = naive_gmr(s.inference_gmm.gmm, psi, 1)
        v = naive_gmr(s.dynamics.to_gmm(), params.beta * (x - tilde), s.n_dims)
        out.append(x + params.alpha * v * params.dt)
    return xm, out


def run(print_fn=print) -> dict:
    """Time :func:`~cds_service.cds.model.step` and the naive step; print both."""
    model = random_cds()
    rng = np.random.default_rng(1)
    state = CDSState.initial(rng.normal(size=3) * 0.1, [rng.normal(size=9) * 0.2, rng.normal(size=3) * 0.2])
    params = CouplingParams(alpha=1.0, beta=1.0, dt=0.005)
    nxt = step(model, state, params)
    xm, xs = _naive_step(model, state.xi_m, state.xi_s, params)
    assert np.allclose(nxt.xi_m, xm) and all(np.allclose(a, b) for a, b in zip(nxt.xi_s, xs, strict=True))

    def timed(fn, n):
        samples = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            samples.append(time.perf_counter() - t0)
        return np.array(samples) * 1e6

    # As in the control loop, each step takes the state the previous one returned (every step
    # validates the state it is given); restarted every 250 steps, off the clock.
    fast = []
    for _ in range(20):
        s = state
        for _ in range(250):
            t0 = time.perf_counter()
            s = step(model, s, params)
            fast.append(time.perf_counter() - t0)
    fast_us = np.array(fast) * 1e6
    unc = timed(lambda: step(model, nxt, params, coupled=False), 3000)
    naive = timed(lambda: _naive_step(model, state.xi_m, state.xi_s, params), 200)
    res = {
        "step_median_us": float(np.median(fast_us)),
        "step_p99_us": float(np.percentile(fast_us, 99)),
        "uncoupled_median_us": float(np.median(unc)),
        "baseline_median_us": float(np.median(naive)),
    }
    print_fn("One CDS step: master d=3, fingers d=9, orientation d=3, K=8 in all five mixtures")
    print_fn(
        f"  coupled step (Algorithm 1)   median {res['step_median_us']:8.1f} us   p99 {res['step_p99_us']:8.1f} us   (target: median <= 100 us)"
    )
    print_fn(f"  uncoupled step (baseline DS) median {res['uncoupled_median_us']:8.1f} us")
    print_fn(
        f"  naive scipy GMR step         median {res['baseline_median_us']:8.1f} us   ({res['baseline_median_us'] / res['step_median_us']:.0f}x slower)"
    )
    return res
