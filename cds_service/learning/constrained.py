"""A GMM for P(x, y) whose regression passes through the origin: E[y | x = 0] = 0.

This is the CDS inference model P(Psi(xi_m), xi_s) of Shukla & Billard (2011),
eq. 3. Each component is written as p(x | k) p(y | x, k) =
N(x; mu_k, S_k) N(y; B_k x + c_k, Q_k), so the GMR is

    E[y | x] = sum_k h_k(x) (B_k x + c_k),   E[y | 0] = sum_k h_k(0) c_k.

The constraint is one linear equation on the intercepts, sum_k w_k c_k = 0 with
w_k = h_k(0). EM alternates: the gating (pi_k, mu_k, S_k) from the
responsibilities, then the experts (B_k, c_k) by weighted least squares under
that equation (closed form with one Lagrange multiplier per output), then Q_k.
The last step re-solves the experts for the final gating, so the returned model
meets E[y | 0] = 0 to round-off (tested to 1e-9).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from ..errors import ParameterError, ShapeError
from ._checks import as_points, check_enough_points, check_n_components
from .gmm import GaussianMixture, _lloyd, _rng, kmeans_plusplus
from .serialization import LabeledGMM

__all__ = ["fit_origin_gmm"]

_LOG_2PI = float(np.log(2.0 * np.pi))


def _log_gauss(R: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """log N(r; 0, cov) for rows r of R."""
    L = np.linalg.cholesky(cov)
    z = np.linalg.solve(L, R.T)
    return -0.5 * (R.shape[1] * _LOG_2PI + 2.0 * np.log(np.diag(L)).sum() + (z * z).sum(axis=0))


def fit_origin_gmm(
    X,
    Y,
    n_components: int,
    *,
    random_state=None,
    reg_covar: float = 1e-6,
    max_iter: int = 300,
    tol: float = 1e-7,
) -> LabeledGMM:
    """Fit P(x, y) by EM under E[y | x = 0] = 0.

    Args:
        X: Inputs, shape (N, d_x) (for CDS: Psi(xi_m)).
        Y: Outputs, shape (N, d_y) (for CDS: xi_s).
        n_components: K >= 1.
        random_state: Seed or Generator.
        reg_covar: Relative diagonal regularisation of covariances.
        max_iter: EM iterations.
        tol: Relative log-likelihood improvement that stops EM.

    Returns:
        A :class:`LabeledGMM` over [x, y] with ``input_dims`` = x's and
        ``output_dims`` = y's columns.
    """
    X = as_points(X, "X")
    Y = as_points(Y, "Y")
    if len(X) != len(Y):
        raise ShapeError(f"X and Y must have the same number of rows, got {len(X)} and {len(Y)}")
    k = check_n_components(n_components)
    if reg_covar < 0:
        raise ParameterError(f"reg_covar must be >= 0, got {reg_covar}")
    n, dx = X.shape
    dy = Y.shape[1]
    n_params = (k - 1) + k * (dx + dx * (dx + 1) // 2 + dy * dx + dy * (dy + 1) // 2)
    check_enough_points(n, n_params, f"a {k}-component origin-constrained GMM")
    data = _EMData.of(X, Y, k, reg_covar)
    Z = np.hstack([X, Y])
    labels = _lloyd(Z, kmeans_plusplus(Z, k, _rng(random_state)))
    resp = np.zeros((n, k))
    resp[np.arange(n), labels] = 1.0
    params = _m_step(data, resp)
    prev = -np.inf
    for _ in range(max_iter):
        logp = _log_joint(data, params)
        norm = logsumexp(logp, axis=1, keepdims=True)
        ll = float(norm.mean())
        params = _m_step(data, np.exp(logp - norm))
        if abs(ll - prev) < tol * max(1.0, abs(ll)):
            break
        prev = ll
    return LabeledGMM(
        _joint(params),
        range(dx),
        range(dx, dx + dy),
        meta={"origin_constrained": True, "log_likelihood": float(ll * n)},
    )


@dataclass(frozen=True)
class _EMData:
    """The data and the fixed regularisations of one EM run."""

    X: np.ndarray
    Y: np.ndarray
    k: int
    design: np.ndarray  # [x, 1]
    reg_x: np.ndarray
    reg_y: np.ndarray
    ridge: np.ndarray

    @classmethod
    def of(cls, X: np.ndarray, Y: np.ndarray, k: int, reg_covar: float) -> _EMData:
        dx, dy = X.shape[1], Y.shape[1]
        return cls(
            X,
            Y,
            k,
            np.hstack([X, np.ones((len(X), 1))]),
            reg_covar * (float(np.mean(np.var(X, axis=0))) or 1.0) * np.eye(dx),
            reg_covar * (float(np.mean(np.var(Y, axis=0))) or 1.0) * np.eye(dy),
            reg_covar * (float(np.mean(X * X)) or 1.0) * np.eye(dx),
        )


def _gating(data: _EMData, resp: np.ndarray):
    """The gating (counts, priors, means, covariances of x) from the responsibilities."""
    X, k, dx = data.X, data.k, data.X.shape[1]
    nk = resp.sum(axis=0) + 10 * np.finfo(float).eps
    priors = nk / nk.sum()
    mu = (resp.T @ X) / nk[:, None]
    S = np.empty((k, dx, dx))
    for j in range(k):
        dxj = X - mu[j]
        S[j] = (resp[:, j, None] * dxj).T @ dxj / nk[j] + data.reg_x
    return nk, priors, mu, 0.5 * (S + np.swapaxes(S, 1, 2))


def _experts(data: _EMData, resp: np.ndarray, nk, priors, mu, S):
    """The experts (B, c, Q) by weighted least squares under sum_k h_k(0) c_k = 0."""
    X, Y, Z, k = data.X, data.Y, data.design, data.k
    dx, dy = X.shape[1], Y.shape[1]
    e_c = np.zeros(dx + 1)
    e_c[-1] = 1.0
    # h_k(0): the gate weights at x = 0 under the current gating.
    logw = np.array([np.log(priors[j]) + _log_gauss(-mu[j][None], S[j])[0] for j in range(k)])
    w = np.exp(logw - logsumexp(logw))
    theta_u = np.empty((k, dx + 1, dy))
    ginv_e = np.empty((k, dx + 1))
    for j in range(k):
        Zw = resp[:, j, None] * Z
        G = Zw.T @ Z
        G[:dx, :dx] += data.ridge * nk[j]
        G[-1, -1] += 1e-12 * nk[j]
        theta_u[j] = np.linalg.solve(G, Zw.T @ Y)
        ginv_e[j] = np.linalg.solve(G, e_c)
    # Minimise the summed squared errors subject to sum_k w_k c_k = 0 (per output).
    lam = (w @ theta_u[:, -1, :]) / float((w * w) @ ginv_e[:, -1])
    theta = theta_u - (w[:, None, None] * ginv_e[:, :, None]) * lam[None, None, :]
    B = np.swapaxes(theta[:, :dx, :], 1, 2)
    c = theta[:, -1, :]
    Q = np.empty((k, dy, dy))
    for j in range(k):
        res = Y - X @ B[j].T - c[j]
        Q[j] = (resp[:, j, None] * res).T @ res / nk[j] + data.reg_y
    return B, c, 0.5 * (Q + np.swapaxes(Q, 1, 2))


def _m_step(data: _EMData, resp: np.ndarray):
    nk, priors, mu, S = _gating(data, resp)
    B, c, Q = _experts(data, resp, nk, priors, mu, S)
    return priors, mu, S, B, c, Q


def _log_joint(data: _EMData, params) -> np.ndarray:
    """log pi_k N(x; mu_k, S_k) N(y; B_k x + c_k, Q_k), shape (N, K)."""
    priors, mu, S, B, c, Q = params
    X, Y = data.X, data.Y
    logp = np.empty((len(X), data.k))
    for j in range(data.k):
        logp[:, j] = np.log(priors[j]) + _log_gauss(X - mu[j], S[j]) + _log_gauss(Y - X @ B[j].T - c[j], Q[j])
    return logp


def _joint(params) -> GaussianMixture:
    """The components as Gaussians over [x, y]."""
    priors, mu, S, B, c, Q = params
    k, dx, dy = len(priors), mu.shape[1], c.shape[1]
    means = np.hstack([mu, np.einsum("kij,kj->ki", B, mu) + c])
    cov = np.empty((k, dx + dy, dx + dy))
    cross = B @ S
    cov[:, :dx, :dx] = S
    cov[:, dx:, :dx] = cross
    cov[:, :dx, dx:] = np.swapaxes(cross, 1, 2)
    yy = cross @ np.swapaxes(B, 1, 2) + Q
    cov[:, dx:, dx:] = 0.5 * (yy + np.swapaxes(yy, 1, 2))
    return GaussianMixture(priors, means, cov)
