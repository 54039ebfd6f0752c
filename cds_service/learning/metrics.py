"""Accuracy metrics for learned dynamical systems (the SEDS authors' LASA set).

- velocity RMSE: per point sqrt(mean over dims of (f(x) - xdot)^2), averaged over points;
- e_dot: mean over points of |1 - cos(angle(f(x), xdot))|, 0 where an angle is undefined;
- DTW: dynamic-time-warping distance (sum of Euclidean point costs on the best path).
"""

from __future__ import annotations

import numpy as np

from ._checks import as_points

__all__ = ["velocity_rmse", "direction_error", "dtw_distance"]


def velocity_rmse(predicted, measured) -> float:
    """Mean over points of the per-point RMS velocity error."""
    p, m = as_points(predicted, "predicted"), as_points(measured, "measured")
    return float(np.sqrt(np.mean((p - m) ** 2, axis=1)).mean())


def direction_error(predicted, measured) -> float:
    """Mean |1 - cos(angle)| between predicted and measured velocities (e_dot)."""
    p, m = as_points(predicted, "predicted"), as_points(measured, "measured")
    norms = np.linalg.norm(p, axis=1) * np.linalg.norm(m, axis=1)
    cos = np.divide(np.einsum("ni,ni->n", p, m), norms, out=np.ones(len(p)), where=norms > 0)
    return float(np.abs(1.0 - cos).mean())


def dtw_distance(a, b) -> float:
    """DTW distance between two paths of shape (n, d) and (m, d).

    Classic recurrence D[i, j] = c(i, j) + min(D[i-1, j], D[i, j-1], D[i-1, j-1])
    with Euclidean point cost, evaluated one anti-diagonal at a time (vectorised).
    """
    a, b = as_points(a, "a"), as_points(b, "b", None)
    n, m = len(a), len(b)
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    D = np.full((n + 1, m + 1), np.inf)
    D[0, 0] = 0.0
    for s in range(2, n + m + 1):
        i = np.arange(max(1, s - m), min(n, s - 1) + 1)
        j = s - i
        best = np.minimum(np.minimum(D[i - 1, j], D[i, j - 1]), D[i - 1, j - 1])
        D[i, j] = cost[i - 1, j - 1] + best
    return float(D[n, m])
