"""Coupling functions Psi: R^{d_m} -> R^{d_c} with Psi(0) = 0 (paper eq. 2)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError

__all__ = ["Coupling", "norm_coupling", "identity_coupling", "norm_with_tolerance", "COUPLINGS"]


@dataclass(frozen=True)
class Coupling:
    """A named coupling function.

    Attributes:
        name: ``"norm"``, ``"identity"`` or a user name.
        fn: Maps xi_m of shape (d_m,) to Psi of shape (d_c,).
    """

    name: str
    fn: Callable[[np.ndarray], np.ndarray]
    #: Optional fast form of a one-dimensional Psi: xi_m -> float (same value as ``fn``).
    scalar: Callable[[np.ndarray], float] | None = None

    def __call__(self, xi_m: np.ndarray) -> np.ndarray:
        """Psi(xi_m)."""
        return self.fn(xi_m)

    def check(self, d_m: int) -> int:
        """Verify Psi(0) = 0 and a finite output for a d_m-dimensional master; returns d_c.

        Raises:
            ParameterError: Psi(0) != 0, or non-finite, or not a 1-D output.
        """
        out = np.asarray(self.fn(np.zeros(d_m)), dtype=float)
        if out.ndim != 1 or out.size == 0:
            raise ParameterError(f"coupling {self.name!r} must return a 1-D array, got shape {out.shape}")
        if not np.all(np.isfinite(out)) or np.abs(out).max() > 1e-12:
            raise ParameterError(f"coupling {self.name!r} must satisfy Psi(0) = 0 (eq. 2), got Psi(0) = {out.tolist()}")
        probe = np.asarray(self.fn(np.full(d_m, 0.1)), dtype=float)
        if probe.shape != out.shape or not np.all(np.isfinite(probe)):
            raise ParameterError(f"coupling {self.name!r} gives shape {probe.shape} or non-finite values away from 0")
        return out.size


def _norm_scalar(xi_m: np.ndarray) -> float:
    return math.sqrt(float(xi_m @ xi_m))


def _norm(xi_m: np.ndarray) -> np.ndarray:
    return np.array([_norm_scalar(xi_m)])


def _identity(xi_m: np.ndarray) -> np.ndarray:
    return xi_m


norm_coupling = Coupling("norm", _norm, _norm_scalar)


def norm_with_tolerance(tolerance: float) -> Coupling:
    """Psi(xi_m) = max(0, ||xi_m|| - tolerance): the norm coupling with an arrival tolerance [m].

    Psi(0) = 0 still holds. Within ``tolerance`` of the target the slaves see the hand
    as arrived: a robot whose hand stops a few millimetres short (IK regularisation,
    contact with the object) still closes its fingers completely.
    """
    if not (np.isfinite(tolerance) and tolerance >= 0):
        raise ParameterError(f"tolerance must be a finite number >= 0, got {tolerance!r}")

    def scalar(xi_m: np.ndarray) -> float:
        return max(0.0, math.sqrt(float(xi_m @ xi_m)) - tolerance)

    def fn(xi_m: np.ndarray) -> np.ndarray:
        return np.array([scalar(xi_m)])

    return Coupling(f"norm-{tolerance:g}", fn, scalar)


identity_coupling = Coupling("identity", _identity)
COUPLINGS = {"norm": norm_coupling, "identity": identity_coupling}


def as_coupling(coupling) -> Coupling:
    """A :class:`Coupling` from a name, a Coupling, or a callable."""
    if isinstance(coupling, Coupling):
        return coupling
    if isinstance(coupling, str):
        if coupling not in COUPLINGS:
            raise ParameterError(f"unknown coupling {coupling!r}; choose one of {list(COUPLINGS)} or pass a callable")
        return COUPLINGS[coupling]
    if callable(coupling):
        return Coupling(getattr(coupling, "__name__", "custom"), coupling)
    raise ParameterError(f"coupling must be a name, a Coupling or a callable, got {type(coupling).__name__}")
