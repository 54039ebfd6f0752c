"""Where a thrown object will cross a height: a ballistic fit to its observed flight (numpy only).

The catching scenario's perception (after Kim, Shukla and Billard, "Catching objects
in flight", IEEE T-RO 2014, who predict the interception point from the object's
observed flight and stream it to the arm as it is refined). In free flight the
object's centre follows ``p(t) = p0 + v0 t - g t^2 / 2 z``: with gravity known the
model is linear in (p0, v0), so a least-squares fit over every position seen since
the release gives both, and the crossing of a horizontal plane follows from the
descending root of the height's quadratic. Drag is not modelled (a 4 cm, 30 g ball
over 1 s loses a few mm to it); each new observation refines the fit.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import CDSError

__all__ = ["GRAVITY_M_S2", "BallisticPredictor", "toss_velocity"]

#: Standard gravity [m/s^2], the simulation's and the predictor's.
GRAVITY_M_S2 = 9.81


def toss_velocity(p_start, p_end, flight_s: float, g: float = GRAVITY_M_S2) -> np.ndarray:
    """The launch velocity [m/s] that carries an object from ``p_start`` to ``p_end`` [m] in ``flight_s`` [s]."""
    if not flight_s > 0.0:
        raise CDSError(f"flight_s must be positive, got {flight_s!r}")
    d = np.asarray(p_end, dtype=float) - np.asarray(p_start, dtype=float)
    return d / flight_s + np.array([0.0, 0.0, 0.5 * g * flight_s])


class BallisticPredictor:
    """Fits a ballistic flight to positions observed at times; predicts where it crosses a height.

    Args:
        g: Gravity [m/s^2], along world -z.
        min_samples: Observations needed before a prediction (three fix the fit's six
            unknowns with one spare per axis).
    """

    def __init__(self, g: float = GRAVITY_M_S2, min_samples: int = 3):
        if min_samples < 2:
            raise CDSError(f"min_samples must be at least 2, got {min_samples}")
        self.g = float(g)
        self.min_samples = int(min_samples)
        self._t: list[float] = []
        self._p: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._t)

    @property
    def elapsed(self) -> float:
        """The time [s] of the last observation (NaN before the first)."""
        return self._t[-1] if self._t else math.nan

    def observe(self, t: float, position) -> None:
        """Add the object's centre ``position`` [m], shape (3,), seen at time ``t`` [s] (strictly increasing)."""
        p = np.asarray(position, dtype=float).reshape(3)
        if not (math.isfinite(t) and np.all(np.isfinite(p))):
            raise CDSError("an observation holds NaN or inf")
        if self._t and t <= self._t[-1]:
            raise CDSError(f"observation times must increase: {t} after {self._t[-1]}")
        self._t.append(float(t))
        self._p.append(p)

    def fit(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        """(t0, p0 [m], v0 [m/s]) of the flight at the first observation, or None with too few observations."""
        if len(self._t) < self.min_samples:
            return None
        t0 = self._t[0]
        tau = np.asarray(self._t) - t0
        P = np.array(self._p)
        P[:, 2] += 0.5 * self.g * tau**2  # gravity known: what is left is linear in (p0, v0)
        A = np.column_stack([np.ones_like(tau), tau])
        coef, *_ = np.linalg.lstsq(A, P, rcond=None)
        return t0, coef[0], coef[1]

    def crossing(self, z: float) -> tuple[float, np.ndarray] | None:
        """(time [s], position [m]) where the flight comes down through height ``z`` [m], or None.

        None before :attr:`min_samples` observations, or when the fitted flight never
        reaches ``z`` (it stays below it).
        """
        fitted = self.fit()
        if fitted is None:
            return None
        t0, p0, v0 = fitted
        # -g/2 tau^2 + vz tau + (z0 - z) = 0: the later root is the descent.
        a, b, c = -0.5 * self.g, v0[2], p0[2] - z
        disc = b * b - 4.0 * a * c
        if disc < 0.0:
            return None
        tau = (-b - math.sqrt(disc)) / (2.0 * a)
        return t0 + tau, p0 + v0 * tau - np.array([0.0, 0.0, 0.5 * self.g * tau**2])
