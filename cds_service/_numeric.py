"""Small numeric helpers shared across the package (the hot paths' and the reports')."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["all_finite", "wilson"]

_SMALL = 128  # arrays up to this size are summed as Python floats


def all_finite(a: np.ndarray) -> bool:
    """True when every entry of ``a`` is finite (one sum; entry-wise only if the sum is not finite).

    Small arrays (the controller's 3- to 60-vectors) are summed as Python floats,
    which is several times cheaper than a numpy reduction at that size.
    """
    total = sum(a.ravel().tolist()) if a.size <= _SMALL else float(a.sum())
    return math.isfinite(total) or bool(np.isfinite(a).all())


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % by default); (0, 1) for no trials."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)
