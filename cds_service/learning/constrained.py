"""A GMM for P(x, y) whose regression passes through the origin: E[y | x = 0] = 0.

This is the CDS inference model P(Psi(xi_m), xi_s) of Shukla & Billard (2011),
eq. 3. The constraint is imposed on every component: the component's regression
line y = B_k x + c_k has c_k = mu_y - B_k mu_x = 0. Then E[y | 0] = sum_k h_k(0) 0 = 0
exactly (up to floating-point round-off), whatever the gating.

Each component is written as p(x | k) p(y | x, k) = N(x; mu_k, S_k) N(y; B_k x, Q_k),
so EM keeps closed-form M-steps: weighted mean and covariance of x, and a
weighted least-squares regression of y on x without intercept.
"""

from __future__ import annotations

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
    rng = _rng(random_state)
    reg_x = reg_covar * (float(np.mean(np.var(X, axis=0))) or 1.0) * np.eye(dx)
    reg_y = reg_covar * (float(np.mean(np.var(Y, axis=0))) or 1.0) * np.eye(dy)
    ridge = reg_covar * (float(np.mean(X * X)) or 1.0) * np.eye(dx)

    Z = np.hstack([X, Y])
    labels = _lloyd(Z, kmeans_plusplus(Z, k, rng))
    resp = np.zeros((n, k))
    resp[np.arange(n), labels] = 1.0

    def m_step(resp):
        nk = resp.sum(axis=0) + 10 * np.finfo(float).eps
        priors = nk / nk.sum()
        mu = (resp.T @ X) / nk[:, None]
        S = np.empty((k, dx, dx))
        B = np.empty((k, dy, dx))
        Q = np.empty((k, dy, dy))
        for j in range(k):
            w = resp[:, j, None]
            dxj = X - mu[j]
            S[j] = (w * dxj).T @ dxj / nk[j] + reg_x
            B[j] = np.linalg.solve((w * X).T @ X + ridge * nk[j], (w * X).T @ Y).T
            e = Y - X @ B[j].T
            Q[j] = (w * e).T @ e / nk[j] + reg_y
        return priors, mu, 0.5 * (S + np.swapaxes(S, 1, 2)), B, 0.5 * (Q + np.swapaxes(Q, 1, 2))

    params = m_step(resp)
    prev = -np.inf
    for _ in range(max_iter):
        priors, mu, S, B, Q = params
        logp = np.empty((n, k))
        for j in range(k):
            logp[:, j] = np.log(priors[j]) + _log_gauss(X - mu[j], S[j]) + _log_gauss(Y - X @ B[j].T, Q[j])
        norm = logsumexp(logp, axis=1, keepdims=True)
        ll = float(norm.mean())
        resp = np.exp(logp - norm)
        params = m_step(resp)
        if abs(ll - prev) < tol * max(1.0, abs(ll)):
            break
        prev = ll
    priors, mu, S, B, Q = params
    means = np.hstack([mu, np.einsum("kij,kj->ki", B, mu)])
    cov = np.empty((k, dx + dy, dx + dy))
    cross = B @ S
    cov[:, :dx, :dx] = S
    cov[:, dx:, :dx] = cross
    cov[:, :dx, dx:] = np.swapaxes(cross, 1, 2)
    yy = cross @ np.swapaxes(B, 1, 2) + Q
    cov[:, dx:, dx:] = 0.5 * (yy + np.swapaxes(yy, 1, 2))
    gmm = GaussianMixture(priors, means, cov)
    return LabeledGMM(
        gmm,
        range(dx),
        range(dx, dx + dy),
        meta={"origin_constrained": True, "log_likelihood": float(norm.sum())},
    )
