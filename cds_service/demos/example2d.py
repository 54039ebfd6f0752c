"""The paper's 2D example (Sec. III-B): a 1-D master xi_x and a 1-D slave xi_f.

The demonstrations are synthetic: minimum-jerk convergence of xi_x (reach) and a
slower one of xi_f (finger curl), so that, as in the paper's Fig. 3(a), "the
reaching motion converges slightly faster than the finger curl". Psi = identity.
"""

from __future__ import annotations

import numpy as np

from ..cds.learn import learn_cds
from ..cds.model import CDSModel
from .profiles import minimum_jerk

__all__ = ["example_demonstrations", "learn_example"]


def example_demonstrations(n: int = 6, rate_hz: float = 50.0, random_state=0):
    """N synthetic demos: (times, xi_x trials, xi_f trials), each trial (T, 1).

    xi_x starts in [0.25, 0.35] and reaches 0 at about 1.2 s; xi_f starts in
    [-1.0, -0.8] (open) and reaches 0 (closed) at about 1.6 s.
    """
    rng = np.random.default_rng(random_state)
    t = np.arange(0.0, 2.2, 1.0 / rate_hz)
    times, xs, fs = [], [], []
    for _ in range(n):
        tx, tf = rng.uniform(1.1, 1.3), rng.uniform(1.5, 1.7)
        x0, f0 = rng.uniform(0.25, 0.35), rng.uniform(-1.0, -0.8)
        times.append(t)
        xs.append((x0 * (1 - minimum_jerk(t / tx)))[:, None])
        fs.append((f0 * (1 - minimum_jerk(t / tf)))[:, None])
    return times, xs, fs


def learn_example(random_state=0) -> tuple[CDSModel, dict, tuple]:
    """Learn the 2D example's CDS; returns (model, report, demonstrations)."""
    demos = example_demonstrations(random_state=random_state)
    times, xs, fs = demos
    model, report = learn_cds(
        times, xs, {"xi_f": fs}, coupling="identity", k_master=3, k_inference=3, k_slave=3, random_state=random_state
    )
    return model, report, demos
