"""Movement profiles of the human motor-control models the demonstrations follow."""

from __future__ import annotations

import numpy as np

__all__ = ["minimum_jerk"]


def minimum_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk position profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 on [0, 1] (clipped; Flash & Hogan 1985)."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
