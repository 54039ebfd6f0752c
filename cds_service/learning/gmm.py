"""Gaussian mixture models: the container, EM fitting and BIC model selection.

A :class:`GaussianMixture` is immutable; fitting functions return new ones.
Every random operation takes ``random_state`` (an int or a numpy Generator).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import logsumexp

from ..errors import DataError, ParameterError, ShapeError
from ._checks import as_points, check_enough_points, check_n_components, gmm_n_parameters

__all__ = ["GaussianMixture", "EMResult", "fit_gmm", "select_gmm_bic", "kmeans_plusplus"]

_LOG_2PI = float(np.log(2.0 * np.pi))


def _rng(random_state) -> np.random.Generator:
    if isinstance(random_state, np.random.Generator):
        return random_state
    return np.random.default_rng(random_state)


@dataclass(frozen=True)
class GaussianMixture:
    """A mixture of K full-covariance Gaussians in D dimensions.

    Attributes:
        priors: Mixing weights, shape (K,), positive, summing to 1.
        means: Component means, shape (K, D).
        covariances: Component covariances, shape (K, D, D), symmetric positive definite.
    """

    priors: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    _chol: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        priors = np.asarray(self.priors, dtype=float).reshape(-1)
        means = np.asarray(self.means, dtype=float)
        covs = np.asarray(self.covariances, dtype=float)
        if means.ndim != 2:
            raise ShapeError(f"means must have shape (K, D), got {means.shape}")
        k, d = means.shape
        check_n_components(k)
        if priors.shape != (k,):
            raise ShapeError(f"priors must have shape ({k},) to match means {means.shape}, got {priors.shape}")
        if covs.shape != (k, d, d):
            raise ShapeError(f"covariances must have shape ({k}, {d}, {d}), got {covs.shape}")
        for name, arr in (("priors", priors), ("means", means), ("covariances", covs)):
            if not np.all(np.isfinite(arr)):
                raise DataError(f"{name} holds NaN or inf")
        if np.any(priors <= 0) or abs(priors.sum() - 1.0) > 1e-8:
            raise ParameterError(f"priors must be positive and sum to 1, got {priors.tolist()}")
        if not np.allclose(covs, np.swapaxes(covs, 1, 2), rtol=1e-10, atol=1e-12):
            raise ParameterError("covariances must be symmetric")
        try:
            chol = np.linalg.cholesky(covs)
        except np.linalg.LinAlgError:
            eig = np.linalg.eigvalsh(covs).min(axis=1)
            raise ParameterError(
                f"covariances must be positive definite; smallest eigenvalue per component: {eig.tolist()}"
            ) from None
        for name, arr in (("priors", priors), ("means", means), ("covariances", covs), ("_chol", chol)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_components(self) -> int:
        """Number of components K."""
        return self.means.shape[0]

    @property
    def n_dims(self) -> int:
        """Dimension D of the space."""
        return self.means.shape[1]

    def log_weighted_densities(self, X) -> np.ndarray:
        """log(pi_k N(x_n; mu_k, Sigma_k)) for every point and component, shape (N, K)."""
        X = as_points(X, "X", self.n_dims)
        return _log_weighted_densities(X, self.priors, self.means, self._chol)

    def log_likelihood(self, X) -> np.ndarray:
        """log p(x_n) for each point, shape (N,)."""
        return logsumexp(self.log_weighted_densities(X), axis=1)

    def responsibilities(self, X) -> np.ndarray:
        """Posterior p(k | x_n), shape (N, K); rows sum to 1."""
        logp = self.log_weighted_densities(X)
        return np.exp(logp - logsumexp(logp, axis=1, keepdims=True))

    def marginal(self, dims) -> GaussianMixture:
        """The mixture over a subset of the dimensions."""
        idx = np.asarray(dims, dtype=int)
        return GaussianMixture(
            self.priors, self.means[:, idx], self.covariances[np.ix_(np.arange(self.n_components), idx, idx)]
        )

    def bic(self, X) -> float:
        """Bayesian information criterion on data X (lower is better)."""
        X = as_points(X, "X", self.n_dims)
        n_params = gmm_n_parameters(self.n_components, self.n_dims)
        return float(-2.0 * self.log_likelihood(X).sum() + n_params * np.log(X.shape[0]))

    def sample(self, n: int, random_state=None) -> np.ndarray:
        """Draw n points, shape (n, D)."""
        rng = _rng(random_state)
        ks = rng.choice(self.n_components, size=n, p=self.priors)
        z = rng.standard_normal((n, self.n_dims))
        return self.means[ks] + np.einsum("nij,nj->ni", self._chol[ks], z)


def _log_weighted_densities(X, priors, means, chol) -> np.ndarray:
    """log(pi_k N(x; mu_k, L_k L_k^T)), shape (N, K), from Cholesky factors L_k."""
    n, d = X.shape
    out = np.empty((n, means.shape[0]))
    for k in range(means.shape[0]):
        diff = X - means[k]
        z = np.linalg.solve(chol[k], diff.T)  # (d, n); triangular but small d
        maha = np.einsum("dn,dn->n", z, z)
        log_det = 2.0 * np.log(np.diag(chol[k])).sum()
        out[:, k] = np.log(priors[k]) - 0.5 * (d * _LOG_2PI + log_det + np.minimum(maha, 1e300))
    return out


def kmeans_plusplus(X, n_components: int, random_state=None) -> np.ndarray:
    """k-means++ seeding (Arthur & Vassilvitskii 2007): centres, shape (K, D)."""
    X = as_points(X)
    k = check_n_components(n_components)
    if k > X.shape[0]:
        raise DataError(f"cannot seed {k} centres from {X.shape[0]} points")
    rng = _rng(random_state)
    centres = [X[rng.integers(X.shape[0])]]
    d2 = ((X - centres[0]) ** 2).sum(axis=1)
    for _ in range(1, k):
        total = d2.sum()
        idx = rng.choice(X.shape[0], p=d2 / total) if total > 0 else rng.integers(X.shape[0])
        centres.append(X[idx])
        d2 = np.minimum(d2, ((X - X[idx]) ** 2).sum(axis=1))
    return np.array(centres)


def _lloyd(X, centres, n_iter=20) -> np.ndarray:
    labels = np.full(len(X), -1)  # no point is in a cluster yet
    for _ in range(max(1, n_iter)):
        d2 = ((X[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
        new = d2.argmin(axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
        for k in range(centres.shape[0]):
            members = X[labels == k]
            if len(members):
                centres[k] = members.mean(axis=0)
    return labels


@dataclass(frozen=True)
class EMResult:
    """What :func:`fit_gmm` returns: the mixture and how the fit went."""

    gmm: GaussianMixture
    log_likelihood: float
    n_iter: int
    converged: bool


def _m_step(X, resp, reg):
    nk = resp.sum(axis=0) + 10 * np.finfo(float).eps
    priors = nk / nk.sum()
    means = (resp.T @ X) / nk[:, None]
    covs = np.empty((len(nk), X.shape[1], X.shape[1]))
    for k in range(len(nk)):
        diff = X - means[k]
        covs[k] = (resp[:, k, None] * diff).T @ diff / nk[k]
        covs[k] = 0.5 * (covs[k] + covs[k].T) + reg * np.eye(X.shape[1])
    return priors, means, covs


def fit_gmm(
    X,
    n_components: int,
    *,
    random_state=None,
    reg_covar: float = 1e-6,
    max_iter: int = 300,
    tol: float = 1e-6,
) -> EMResult:
    """Fit a full-covariance GMM by expectation-maximisation.

    Initialised by k-means++ seeding and a few Lloyd iterations. Covariances are
    regularised by ``reg_covar`` times the mean data variance on the diagonal.

    Args:
        X: Data, shape (N, D).
        n_components: K >= 1.
        random_state: Seed or numpy Generator.
        reg_covar: Relative diagonal regularisation (>= 0).
        max_iter: Maximum EM iterations.
        tol: Stop when the mean log-likelihood improves by less than this.

    Raises:
        DataError: NaN/inf in X, or fewer points than free parameters.
        ParameterError: K < 1 or a negative ``reg_covar``.
    """
    X = as_points(X)
    k = check_n_components(n_components)
    if reg_covar < 0:
        raise ParameterError(f"reg_covar must be >= 0, got {reg_covar}")
    n, d = X.shape
    check_enough_points(n, gmm_n_parameters(k, d), f"a {k}-component GMM in {d} dimensions")
    rng = _rng(random_state)
    scale = float(np.mean(np.var(X, axis=0))) or 1.0
    reg = reg_covar * scale
    centres = kmeans_plusplus(X, k, rng)
    labels = _lloyd(X, centres)
    resp = np.zeros((n, k))
    resp[np.arange(n), labels] = 1.0
    priors, means, covs = _m_step(X, resp, reg)
    prev = -np.inf
    converged = False
    n_iter = 0
    for _ in range(max_iter):
        n_iter += 1
        logp = _log_weighted_densities(X, priors, means, np.linalg.cholesky(covs))
        norm = logsumexp(logp, axis=1, keepdims=True)
        ll = float(norm.mean())
        resp = np.exp(logp - norm)
        priors, means, covs = _m_step(X, resp, reg)
        if abs(ll - prev) < tol * max(1.0, abs(ll)):
            converged = True
            break
        prev = ll
    gmm = GaussianMixture(priors, means, covs)
    return EMResult(gmm, float(gmm.log_likelihood(X).sum()), n_iter, converged)


def select_gmm_bic(
    X,
    k_range=range(1, 16),
    *,
    random_state=None,
    reg_covar: float = 1e-6,
    max_iter: int = 100,
) -> tuple[GaussianMixture, dict[int, float]]:
    """Fit one GMM per K in ``k_range`` and return the one with the lowest BIC.

    K values with more free parameters than data points are skipped.

    Returns:
        The best mixture and a mapping K -> BIC for every K tried.
    """
    X = as_points(X)
    rng = _rng(random_state)
    bics: dict[int, float] = {}
    best = None
    for k in k_range:
        k = check_n_components(k)
        if gmm_n_parameters(k, X.shape[1]) > X.shape[0]:
            continue
        gmm = fit_gmm(X, k, random_state=rng, reg_covar=reg_covar, max_iter=max_iter).gmm
        bics[k] = gmm.bic(X)
        if best is None or bics[k] < bics[best[0]]:
            best = (k, gmm)
    if best is None:
        raise DataError(f"{X.shape[0]} points are too few for any K in {list(k_range)}")
    return best[1], bics
