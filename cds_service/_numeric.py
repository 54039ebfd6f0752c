"""Small numeric helpers shared by the hot paths."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["all_finite"]

_SMALL = 128  # arrays up to this size are summed as Python floats


def all_finite(a: np.ndarray) -> bool:
    """True when every entry of ``a`` is finite (one sum; entry-wise only if the sum is not finite).

    Small arrays (the controller's 3- to 60-vectors) are summed as Python floats,
    which is several times cheaper than a numpy reduction at that size.
    """
    total = sum(a.ravel().tolist()) if a.size <= _SMALL else float(a.sum())
    return math.isfinite(total) or bool(np.isfinite(a).all())
