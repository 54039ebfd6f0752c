"""Input checks shared by the learning modules (one place for the messages)."""

from __future__ import annotations

import numpy as np

from ..errors import DataError, ParameterError, ShapeError


def as_points(X, name: str = "X", n_dims: int | None = None) -> np.ndarray:
    """Return ``X`` as a finite float array of shape (n_points, n_dims).

    A 1-D array is read as one point per entry of a 1-D space.

    Raises:
        ShapeError: ``X`` is not 1-D or 2-D, or has the wrong number of columns.
        DataError: ``X`` is empty or holds NaN or inf.
    """
    try:
        arr = np.asarray(X, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{name} is not numeric: {exc}") from None
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ShapeError(f"{name} must have shape (n_points, n_dims), got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise DataError(f"{name} is empty (shape {arr.shape})")
    if n_dims is not None and arr.shape[1] != n_dims:
        raise ShapeError(f"{name} must have {n_dims} columns, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise DataError(
            f"{name} holds {int(bad.sum())} non-finite value(s) (NaN or inf); "
            f"first at row {row}, column {col}: {arr[row, col]}"
        )
    return arr


def check_n_components(n_components) -> int:
    """Return ``n_components`` as an int >= 1, or raise ParameterError."""
    if isinstance(n_components, bool) or not isinstance(n_components, (int, np.integer)):
        raise ParameterError(f"K (n_components) must be an integer >= 1, got {n_components!r}")
    if n_components < 1:
        raise ParameterError(f"K (n_components) must be >= 1, got {n_components}")
    return int(n_components)


def gmm_n_parameters(n_components: int, n_dims: int) -> int:
    """Free parameters of a full-covariance GMM: priors, means, covariances."""
    return (n_components - 1) + n_components * n_dims + n_components * n_dims * (n_dims + 1) // 2


def check_enough_points(n_points: int, n_params: int, what: str) -> None:
    """Raise DataError when there are fewer data points than free parameters."""
    if n_points < n_params:
        raise DataError(
            f"{what} has {n_params} free parameters but only {n_points} data points; use fewer components or more data"
        )
