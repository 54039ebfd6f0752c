"""SEDS: Stable Estimator of Dynamical Systems (Khansari-Zadeh & Billard, 2011).

Learns xi_dot = f(xi) as the GMR of a joint GMM P(xi, xi_dot) whose every
component satisfies the SEDS conditions for global asymptotic stability at the
attractor xi*:

    f(xi) = sum_k h_k(xi) (A_k xi + b_k),    b_k = -A_k xi*,
    A_k + A_k^T negative definite for every k.

Parameterisation (stable by construction, checked again at the end):

    A_k = -(M_k M_k^T + eps I) + (S_k - S_k^T)

with M_k lower triangular, S_k strictly lower triangular and eps the stability
margin, so (A_k + A_k^T) / 2 = -(M_k M_k^T + eps I) has every eigenvalue <= -eps.
The gating mixture (priors through a softmax, means, covariances through
Cholesky factors with log diagonals) is free, as in the original SEDS. The joint
GMM is recovered as mu_dot_k = A_k (mu_k - xi*), Sigma_dot,xi_k = A_k Sigma_k and
Sigma_dot_k = A_k Sigma_k A_k^T + Q_k.

Objectives: ``"mse"`` (mean squared velocity error, the SEDS authors' LASA
setting) and ``"likelihood"`` (negative log-likelihood of the joint data).

Two ways to treat the gating (``gating``):

- ``"em"`` (the default): the gating is the EM fit of the joint data P(xi, xi_dot),
  marginalised on xi, and only the gains are learned. With the gating fixed, the mean
  squared error is a quadratic in the A_k and the stable set {A_k + A_k^T <= -2 eps I}
  is convex, so with the ridge (``gain_penalty > 0``) the gains are the *unique*
  minimiser of a strictly convex problem; it is solved by ADMM to a relative tolerance
  (``tol``). The result is then the same, to that tolerance, whatever the rounding of
  the machine's BLAS kernel: EM is a contraction near its fixed point, and the convex
  problem has one answer. Measured by ``cds bench kernels``.
- ``"optimised"``: SEDS as published. Every parameter (priors, means, covariances and
  gains) is optimised by L-BFGS-B on analytic gradients, from the EM fit projected on
  the stable set. The fit is a little closer (3-10 % lower training error measured on
  the iCub's demonstrations), but the problem has many equally good optima, and which
  one the search stops in hinges on rounding: the same data learned under two OpenBLAS
  kernels gave fields up to 140 % apart away from the demonstrations.

Three choices of :func:`fit_seds` go beyond the paper:

- **A relative stability margin.** Every eigenvalue of (A_k + A_k^T)/2 is <= -eps with
  eps = m * rms|xi_dot| / rms|xi - xi*|, the data's own rate [1/s] times the margin m.
  An absolute margin near 0 gives systems that are stable on paper but spiral for
  minutes far from the data, and whose explicit-Euler steps at control rates need not
  contract.
- **BIC on thinned data** (``bic_stride``). BIC assumes independent samples; successive
  samples of a trajectory are strongly correlated, and on densely sampled
  demonstrations plain BIC keeps adding components up to the largest K offered.
  Thinning the data for the selection only (the fit uses all points) restores its
  trade-off.
- **A ridge on the gains** (``gain_penalty``): lambda * sum_k ||A_k||_F^2 is added to the
  objective, lambda = gain_penalty * mean|xi_dot|^2 / rate^2. Without it, directions the
  data never explores (common in 9-D finger spaces) can take gains of hundreds of 1/s,
  which no explicit-Euler control loop integrates stably.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import minimize
from scipy.special import logsumexp

from ..errors import ObjectiveError, ParameterError, ShapeError, StabilityError
from ._checks import as_points, check_enough_points, check_n_components
from .gmm import GaussianMixture, fit_gmm, select_gmm_bic
from .gmr import GMR

__all__ = ["StableDS", "StabilityReport", "fit_seds", "OBJECTIVES", "GATINGS"]

OBJECTIVES = ("mse", "likelihood")
#: How :func:`fit_seds` treats the gating mixture (module docstring).
GATINGS = ("em", "optimised")
_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class StabilityReport:
    """The SEDS stability check of a model.

    Attributes:
        max_eigenvalues: Largest eigenvalue of (A_k + A_k^T) / 2 for each k, shape (K,).
        attractor_residual: max_k |b_k + A_k xi*| (0 when b_k = -A_k xi* holds).
        stable: Every max eigenvalue < 0 and the residual within round-off.
    """

    max_eigenvalues: np.ndarray
    attractor_residual: float
    stable: bool

    def as_dict(self) -> dict:
        """JSON-ready form."""
        return {
            "max_eigenvalues": [float(v) for v in self.max_eigenvalues],
            "attractor_residual": float(self.attractor_residual),
            "stable": bool(self.stable),
        }


@dataclass(frozen=True)
class StableDS:
    """A first-order DS xi_dot = sum_k h_k(xi) A_k (xi - xi*), in SEDS form.

    Attributes:
        priors: Shape (K,).
        means: Gating means over xi, shape (K, d).
        covariances: Gating covariances over xi, shape (K, d, d).
        A: Linear gains, shape (K, d, d).
        attractor: xi*, shape (d,).
        noise: Velocity covariance Q_k given xi, shape (K, d, d).
        fit_info: How the model was learned (objective, iterations, seconds, ...).
    """

    priors: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    A: np.ndarray
    attractor: np.ndarray
    noise: np.ndarray
    fit_info: dict = field(default_factory=dict, compare=False)
    _gmr: GMR = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        # Contiguous copies: a model predicts the same bits however its arrays were laid out when made
        # (a strided view goes down another BLAS path, and rounds differently).
        means = np.ascontiguousarray(self.means, float)
        if means.ndim != 2:
            raise ShapeError(f"means must have shape (K, d), got {means.shape}")
        k, d = means.shape
        A = np.ascontiguousarray(self.A, float)
        att = np.ascontiguousarray(self.attractor, float).reshape(-1)
        if A.shape != (k, d, d):
            raise ShapeError(f"A must have shape ({k}, {d}, {d}), got {A.shape}")
        if att.shape != (d,):
            raise ShapeError(f"attractor must have shape ({d},), got {att.shape}")
        b = -np.einsum("kij,j->ki", A, att)
        covs, noise = (np.ascontiguousarray(v, float) for v in (self.covariances, self.noise))
        gmr = GMR.from_experts(np.ascontiguousarray(self.priors, float), means, covs, A, b, noise)
        object.__setattr__(self, "_gmr", gmr)
        for name, value in (("A", A), ("attractor", att), ("means", means)):
            object.__setattr__(self, name, value)

    @property
    def n_components(self) -> int:
        """Number of components K."""
        return self.A.shape[0]

    @property
    def n_dims(self) -> int:
        """State dimension d."""
        return self.A.shape[1]

    @property
    def b(self) -> np.ndarray:
        """Offsets b_k = -A_k xi*, shape (K, d)."""
        return self._gmr.b

    def velocity(self, X) -> np.ndarray:
        """xi_dot for a batch of states, shape (N, d) -> (N, d)."""
        return self._gmr.predict(np.atleast_2d(np.asarray(X, float)))

    def velocity_one(self, x: np.ndarray) -> np.ndarray:
        """xi_dot for one finite state of shape (d,) (unvalidated fast path)."""
        return self._gmr.predict_one(x)

    def local_gain_one(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(sum_k h_k(x) A_k, sum_k h_k(x) b_k): the DS's local affine map at one state."""
        return self._gmr.local_linear_one(x)

    def stability(self) -> StabilityReport:
        """Check A_k + A_k^T < 0 and b_k = -A_k xi* on the model as it is used."""
        sym = 0.5 * (self.A + np.swapaxes(self.A, 1, 2))
        max_eig = np.linalg.eigvalsh(sym).max(axis=1)
        resid = float(np.abs(self.b + np.einsum("kij,j->ki", self.A, self.attractor)).max())
        scale = 1.0 + float(np.abs(self.A).max()) * (1.0 + float(np.abs(self.attractor).max()))
        return StabilityReport(max_eig, resid, bool(np.all(max_eig < 0) and resid <= 1e-12 * scale))

    def to_gmm(self) -> GaussianMixture:
        """The joint mixture P(xi, xi_dot) that this DS is the regression of."""
        k, d = self.means.shape
        mu_dot = np.einsum("kij,kj->ki", self.A, self.means - self.attractor)
        cov = np.empty((k, 2 * d, 2 * d))
        cross = self.A @ self.covariances
        cov[:, :d, :d] = self.covariances
        cov[:, d:, :d] = cross
        cov[:, :d, d:] = np.swapaxes(cross, 1, 2)
        vv = cross @ np.swapaxes(self.A, 1, 2) + self.noise
        cov[:, d:, d:] = 0.5 * (vv + np.swapaxes(vv, 1, 2))
        return GaussianMixture(self.priors, np.hstack([self.means, mu_dot]), cov)

    def integrate(self, x0, dt: float, n_steps: int, tol: float = 0.0) -> np.ndarray:
        """Explicit Euler roll-out from x0; stops early once within ``tol`` of xi*.

        Returns:
            States visited, shape (n, d) with n <= n_steps + 1, starting at x0.
        """
        x = as_points(np.atleast_2d(x0), "x0", self.n_dims)[0].copy()
        if dt <= 0:
            raise ParameterError(f"dt must be > 0, got {dt}")
        out = [x.copy()]
        for _ in range(int(n_steps)):
            x = x + dt * self._gmr.predict_one(x)
            out.append(x.copy())
            if tol > 0 and np.linalg.norm(x - self.attractor) < tol:
                break
        return np.array(out)


# ---------------------------------------------------------------------------
# Parameter packing


class _Layout:
    """Where each block of parameters sits in the flat optimisation vector."""

    def __init__(self, k: int, d: int, with_noise: bool):
        self.k, self.d = k, d
        self.tril = np.tril_indices(d)
        self.stril = np.tril_indices(d, -1)
        self.diag_in_tril = np.flatnonzero(self.tril[0] == self.tril[1])
        nt, ns = len(self.tril[0]), len(self.stril[0])
        sizes = [("a", k), ("mu", k * d), ("lsig", k * nt), ("m", k * nt), ("s", k * ns)]
        if with_noise:
            sizes.append(("lq", k * nt))
        self.slices = {}
        start = 0
        for name, n in sizes:
            self.slices[name] = slice(start, start + n)
            start += n
        self.size = start
        self.nt, self.ns = nt, ns

    def tri(self, flat: np.ndarray, log_diag: bool) -> np.ndarray:
        vals = flat.reshape(self.k, self.nt)
        if log_diag:
            vals = vals.copy()
            vals[:, self.diag_in_tril] = np.exp(vals[:, self.diag_in_tril])
        L = np.zeros((self.k, self.d, self.d))
        L[:, self.tril[0], self.tril[1]] = vals
        return L

    def tri_params(self, L: np.ndarray, log_diag: bool) -> np.ndarray:
        vals = L[:, self.tril[0], self.tril[1]].copy()
        if log_diag:
            vals[:, self.diag_in_tril] = np.log(vals[:, self.diag_in_tril])
        return vals.reshape(-1)

    def tri_grad(self, G: np.ndarray, L: np.ndarray, log_diag: bool) -> np.ndarray:
        g = G[:, self.tril[0], self.tril[1]]
        if log_diag:
            g = g.copy()
            g[:, self.diag_in_tril] *= L[:, self.tril[0], self.tril[1]][:, self.diag_in_tril]
        return g.reshape(-1)


def _gain(M: np.ndarray, S: np.ndarray, eps: float) -> np.ndarray:
    d = M.shape[1]
    return -(M @ np.swapaxes(M, 1, 2) + eps * np.eye(d)) + (S - np.swapaxes(S, 1, 2))


class _Problem:
    """Objective and analytic gradient of SEDS in the packed parameterisation."""

    def __init__(self, X, V, layout: _Layout, objective: str, eps: float, gain_penalty: float = 0.0):
        self.X, self.V, self.lay, self.objective, self.eps = X, V, layout, objective, eps
        self.gain_penalty = gain_penalty

    def unpack(self, theta):
        lay, k, d = self.lay, self.lay.k, self.lay.d
        a = theta[lay.slices["a"]]
        mu = theta[lay.slices["mu"]].reshape(k, d)
        Lsig = lay.tri(theta[lay.slices["lsig"]], log_diag=True)
        M = lay.tri(theta[lay.slices["m"]], log_diag=False)
        S = np.zeros((k, d, d))
        S[:, lay.stril[0], lay.stril[1]] = theta[lay.slices["s"]].reshape(k, lay.ns)
        Lq = lay.tri(theta[lay.slices["lq"]], log_diag=True) if "lq" in lay.slices else None
        return a, mu, Lsig, M, S, Lq

    def __call__(self, theta):
        X, V, lay = self.X, self.V, self.lay
        n, d = X.shape
        a, mu, Lsig, M, S, Lq = self.unpack(theta)
        A = _gain(M, S, self.eps)
        Linv = np.linalg.inv(Lsig)
        diff = X[None] - mu[:, None, :]  # (K, N, d)
        z = diff @ np.swapaxes(Linv, 1, 2)
        log_det = 2.0 * np.log(np.diagonal(Lsig, axis1=1, axis2=2)).sum(axis=1)
        log_pi = a - logsumexp(a)
        logp = log_pi[:, None] - 0.5 * (d * _LOG_2PI + log_det[:, None] + (z * z).sum(axis=2))  # (K, N)
        g = X[None] @ np.swapaxes(A, 1, 2)  # A_k x_n, attractor at 0, (K, N, d)

        if self.objective == "mse":
            h = np.exp(logp - logsumexp(logp, axis=0, keepdims=True))
            f = (h[:, :, None] * g).sum(axis=0)
            r = f - V
            value = 0.5 * float((r * r).sum()) / n
            e = (g * r[None]).sum(axis=2) / n
            c = h * (e - (h * e).sum(axis=0, keepdims=True))
            gA = np.swapaxes(h[:, :, None] * r[None], 1, 2) @ X / n
            gLq = None
        else:
            Lqinv = np.linalg.inv(Lq)
            res = V[None] - g  # (K, N, d)
            w = res @ np.swapaxes(Lqinv, 1, 2)
            log_det_q = 2.0 * np.log(np.diagonal(Lq, axis1=1, axis2=2)).sum(axis=1)
            logq = logp - 0.5 * (d * _LOG_2PI + log_det_q[:, None] + (w * w).sum(axis=2))
            norm = logsumexp(logq, axis=0, keepdims=True)
            value = -float(norm.sum()) / n
            c = -np.exp(logq - norm) / n
            Qinv = np.swapaxes(Lqinv, 1, 2) @ Lqinv
            qe = res @ Qinv  # rows are (Q^-1 e)^T; Q symmetric
            cqe = c[:, :, None] * qe
            gA = np.swapaxes(cqe, 1, 2) @ X
            gQ = 0.5 * (np.swapaxes(cqe, 1, 2) @ qe - c.sum(axis=1)[:, None, None] * Qinv)
            gLq = lay.tri_grad(2.0 * gQ @ Lq, Lq, log_diag=True)

        if self.gain_penalty > 0:
            # Ridge on the gains: keeps directions without data from growing stiff.
            value += self.gain_penalty * float((A * A).sum())
            gA = gA + 2.0 * self.gain_penalty * A

        # Gradient through the gating log-densities logp (coefficients c, shape (K, N)).
        P = np.swapaxes(Linv, 1, 2) @ Linv
        cd = c[:, :, None] * diff
        ck = c.sum(axis=1)
        g_a = ck - np.exp(log_pi) * ck.sum()
        g_mu = (P @ cd.sum(axis=1)[:, :, None])[:, :, 0]
        wdd = np.swapaxes(cd, 1, 2) @ diff
        g_sig = 0.5 * (P @ wdd @ P) - 0.5 * ck[:, None, None] * P
        g_lsig = lay.tri_grad(2.0 * g_sig @ Lsig, Lsig, log_diag=True)
        g_m = lay.tri_grad(-(gA + np.swapaxes(gA, 1, 2)) @ M, M, log_diag=False)
        g_s = (gA - np.swapaxes(gA, 1, 2))[:, lay.stril[0], lay.stril[1]].reshape(-1)
        parts = [g_a, g_mu.reshape(-1), g_lsig, g_m, g_s]
        if gLq is not None:
            parts.append(gLq)
        return value, np.concatenate(parts)


def _initial_theta(joint: GaussianMixture, layout: _Layout, eps: float) -> np.ndarray:
    d = layout.d
    kk = np.arange(joint.n_components)
    ix, iv = np.arange(d), np.arange(d, 2 * d)
    sxx = joint.covariances[np.ix_(kk, ix, ix)]
    svx = joint.covariances[np.ix_(kk, iv, ix)]
    svv = joint.covariances[np.ix_(kk, iv, iv)]
    A0 = svx @ np.linalg.inv(sxx)
    sym = 0.5 * (A0 + np.swapaxes(A0, 1, 2))
    w, U = np.linalg.eigh(sym)
    w = np.minimum(w, -2.0 * eps)
    neg = -(U * w[:, None, :]) @ np.swapaxes(U, 1, 2) - eps * np.eye(d)
    M = np.linalg.cholesky(0.5 * (neg + np.swapaxes(neg, 1, 2)))
    skew = 0.5 * (A0 - np.swapaxes(A0, 1, 2))
    parts = [
        np.log(joint.priors),
        joint.means[:, :d].reshape(-1),
        layout.tri_params(np.linalg.cholesky(sxx), log_diag=True),
        layout.tri_params(M, log_diag=False),
        skew[:, layout.stril[0], layout.stril[1]].reshape(-1),
    ]
    if "lq" in layout.slices:
        q = svv - A0 @ np.swapaxes(svx, 1, 2)
        q = 0.5 * (q + np.swapaxes(q, 1, 2)) + 1e-6 * np.eye(d)
        parts.append(layout.tri_params(np.linalg.cholesky(q), log_diag=True))
    return np.concatenate(parts)


def fit_seds(
    X,
    Xdot,
    n_components: int | None = None,
    *,
    objective: str = "mse",
    attractor=None,
    k_range=range(1, 16),
    max_iter: int = 500,
    stability_margin: float = 0.01,
    random_state=0,
    reg_covar: float = 1e-6,
    bic_stride: int = 1,
    gain_penalty: float = 0.0,
    gating: str = "em",
    tol: float = 1e-10,
) -> StableDS:
    """Learn a globally asymptotically stable DS from states and velocities.

    Args:
        X: States xi, shape (N, d).
        Xdot: Velocities xi_dot at those states, shape (N, d).
        n_components: K; chosen by BIC over ``k_range`` on the joint data when None.
        objective: ``"mse"`` or ``"likelihood"`` (the latter with ``gating="optimised"`` only).
        attractor: xi*, shape (d,); the origin when None.
        k_range: Candidate K values for BIC selection.
        max_iter: L-BFGS-B iterations per stage (``"optimised"``); ADMM's limit is 100 times it (``"em"``).
        stability_margin: Relative margin m > 0 (module docstring): every eigenvalue of
            (A_k + A_k^T)/2 is <= -eps, eps = m times the data's rate; ``fit_info["stability_margin"]`` is eps.
        random_state: Seed for the EM initialisation.
        reg_covar: Relative covariance regularisation (times the data's mean variance) of EM
            and of the floor under the fitted gating covariances' eigenvalues.
        bic_stride: Select K by BIC on every ``bic_stride``-th point (module docstring).
        gain_penalty: Relative ridge on the gains, 0 for plain SEDS (module docstring; ``fit_info["max_gain"]``).
        gating: ``"em"`` (the same result on every machine) or ``"optimised"`` (SEDS as published): module docstring.
        tol: ``gating="em"``'s relative tolerance (``fit_info["converged"]``: reached within the limit).

    Returns:
        A :class:`StableDS`; ``fit_info`` records the objective, K, BIC table, iterations, seconds, stability.

    Raises:
        DataError, ShapeError, ParameterError, ObjectiveError: bad input.
        StabilityError: the optimised model fails its stability check (never returned unstable).
    """
    t0 = time.perf_counter()
    X, V, att, n_components = _checked(X, Xdot, n_components, objective, attractor, stability_margin, gating, tol)
    Y, W, scale, rate = _normalised(X, V, att)
    eps = stability_margin * (rate if rate > 0 else 1.0)
    joint, bics = _joint_gmm(Y, W, n_components, objective, k_range, bic_stride, random_state, reg_covar)
    layout = _Layout(joint.n_components, X.shape[1], with_noise=objective == "likelihood")
    problem = _Problem(Y, W, layout, objective, eps, _ridge(gain_penalty, W, rate, objective))
    theta, A, info = _fit(problem, _initial_theta(joint, layout, eps), gating, max_iter, tol, reg_covar)
    model = _model(problem, theta, eps, reg_covar, scale, att, A)
    report = _checked_stable(model)
    model.fit_info.update(
        objective=objective, gating=gating, n_components=joint.n_components, bic=bics, **info,
        seconds=time.perf_counter() - t0, stability=report.as_dict(), stability_margin=eps,
        max_gain=float(np.linalg.norm(model.A, ord=2, axis=(1, 2)).max()),
    )  # fmt: skip
    return model


def _fit(problem: _Problem, theta0: np.ndarray, gating: str, max_iter: int, tol: float, reg_covar: float):
    """(theta, the gains or None for theta's, the fit's record: costs, iterations, converged) of ``gating``."""
    if gating == "em":
        floor = reg_covar * float(np.mean(np.var(problem.X, axis=0)))
        A, j0, cost, n_iter, converged = _convex_gains(problem, theta0, floor, 100 * max_iter, tol)
        theta = theta0
    else:
        (theta, j0, cost, n_iter), A, converged = _optimise(problem, theta0, max_iter), None, None
    return theta, A, {"initial_cost": float(j0), "final_cost": float(cost), "n_iter": n_iter, "converged": converged}


def _normalised(X: np.ndarray, V: np.ndarray, att: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """States and velocities shifted to the attractor and scaled by one factor: (Y, W, scale, rate [1/s]).

    The gains A_k are unchanged by a common scale; the rate is rms|W| / rms|Y|.
    """
    Y = X - att
    scale = float(np.abs(Y).max()) or 1.0
    Y, W = Y / scale, V / scale
    rate = float(np.sqrt((W * W).sum(axis=1).mean() / max((Y * Y).sum(axis=1).mean(), 1e-300)))
    return Y, W, scale, rate


def _checked_stable(model: StableDS) -> StabilityReport:
    """The model's stability report; StabilityError when it fails (a model is never returned unstable)."""
    report = model.stability()
    if not report.stable:
        raise StabilityError(
            f"SEDS produced a model that fails the stability check: max eigenvalues "
            f"{report.max_eigenvalues.tolist()}, attractor residual {report.attractor_residual}",
            report.max_eigenvalues,
        )
    return report


def _ridge(gain_penalty: float, W: np.ndarray, rate: float, objective: str) -> float:
    """The gain ridge's lambda (module docstring), in the objective's units."""
    lam = gain_penalty * float((W * W).sum(axis=1).mean()) / max(rate, 1e-12) ** 2
    if objective == "likelihood":
        lam /= max(float((W * W).sum(axis=1).mean()), 1e-12)  # the likelihood is not in velocity^2 units
    return lam


def _checked(X, Xdot, n_components, objective, attractor, stability_margin, gating, tol):
    """:func:`fit_seds`'s arguments checked: (X, Xdot, attractor, n_components)."""
    if objective not in OBJECTIVES:
        raise ObjectiveError(f"unknown objective {objective!r}; choose one of {list(OBJECTIVES)}")
    if gating not in GATINGS:
        raise ParameterError(f"unknown gating {gating!r}; choose one of {list(GATINGS)}")
    if gating == "em" and objective != "mse":
        raise ParameterError(
            f"objective {objective!r} is not convex in the gains with the gating fixed; use objective='mse' "
            "or gating='optimised'"
        )
    if not 0 < tol < 1:
        raise ParameterError(f"tol must be in (0, 1), got {tol}")
    X = as_points(X, "X")
    d = X.shape[1]
    V = as_points(Xdot, "Xdot", d)
    if V.shape[0] != X.shape[0]:
        raise ShapeError(f"X and Xdot must have the same number of rows, got {X.shape[0]} and {V.shape[0]}")
    if not stability_margin > 0:
        raise ParameterError(f"stability_margin must be > 0, got {stability_margin}")
    att = np.zeros(d) if attractor is None else as_points(np.atleast_2d(attractor), "attractor", d)[0]
    if n_components is not None:
        n_components = check_n_components(n_components)
    return X, V, att, n_components


def _joint_gmm(Y, W, n_components, objective, k_range, bic_stride, random_state, reg_covar):
    """The EM fit of P(xi, xi_dot) SEDS starts from, K by BIC when not given; (gmm, BIC table)."""
    joint_data = np.hstack([Y, W])
    if n_components is None:
        if bic_stride < 1:
            raise ParameterError(f"bic_stride must be >= 1, got {bic_stride}")
        best, bics = select_gmm_bic(joint_data[::bic_stride], k_range, random_state=random_state, reg_covar=reg_covar)
        return fit_gmm(joint_data, best.n_components, random_state=random_state, reg_covar=reg_covar).gmm, bics
    check_enough_points(
        len(Y), _n_seds_params(n_components, Y.shape[1], objective), f"a {n_components}-component SEDS model"
    )
    return fit_gmm(joint_data, n_components, random_state=random_state, reg_covar=reg_covar).gmm, {}


def _optimise(problem: _Problem, theta0: np.ndarray, max_iter: int) -> tuple[np.ndarray, float, float, int]:
    """SEDS's optimisation from ``theta0``: (theta, initial cost, final cost, iterations).

    Stage 1: with the gating fixed at the EM fit, the best stable gains are a convex
    problem (a quadratic in A_k over A_k + A_k^T <= -2 eps I); solving it first gives
    stage 2 (all parameters, the SEDS problem) a start far from the poor local minima
    that a projected EM guess falls into. A result worse than the start is not taken.
    """
    layout = problem.lay
    dyn = np.zeros(layout.size, dtype=bool)
    for name in ("m", "s", "lq"):
        if name in layout.slices:
            dyn[layout.slices[name]] = True
    bounds = _log_diag_bounds(layout)
    theta0 = np.clip(
        theta0, [-np.inf if b[0] is None else b[0] for b in bounds], [np.inf if b[1] is None else b[1] for b in bounds]
    )
    j0 = problem(theta0)[0]
    theta1, _, it1 = _minimize_subset(problem, theta0, dyn, max_iter, bounds)
    theta, cost, it2 = _minimize_subset(problem, theta1, np.ones(layout.size, dtype=bool), max_iter, bounds)
    if not (np.all(np.isfinite(theta)) and cost <= j0):
        theta, cost = theta0, j0
    return theta, j0, cost, int(it1 + it2)


def _model(problem: _Problem, theta: np.ndarray, eps: float, reg_covar: float, scale: float, att, A=None) -> StableDS:
    """The :class:`StableDS` of parameters ``theta`` (gains ``A`` in place of theta's when given), in the data's units."""
    Y, W = problem.X, problem.V
    a, mu, Lsig, M, S, Lq = problem.unpack(theta)
    A = _gain(M, S, eps) if A is None else A
    priors = np.exp(a - logsumexp(a))
    covs = _floored(Lsig @ np.swapaxes(Lsig, 1, 2), reg_covar * float(np.mean(np.var(Y, axis=0))))
    if Lq is not None:
        noise = Lq @ np.swapaxes(Lq, 1, 2)
    else:
        noise = _residual_covariances(Y, W, priors, mu, Lsig, A)
    return StableDS(
        priors=priors,
        means=mu * scale + att,
        covariances=covs * scale**2,
        A=A,
        attractor=att,
        noise=noise * scale**2,
    )


def _convex_gains(problem: _Problem, theta0: np.ndarray, floor: float, max_iter: int, tol: float):
    """The stable gains minimising the mean squared error with the gating of ``theta0`` fixed.

    With h_k(y_n) fixed, the prediction sum_k h_k(y_n) A_k y_n is linear in the gains:
    stacking the A_k's rows, it is Phi theta with Phi[n, (k, j)] = h_k(y_n) y_nj, the same
    design for every output coordinate, so the objective is one ridge regression per
    coordinate with the shared Hessian G = Phi^T Phi / n + 2 lambda I. The constraint
    (A_k + A_k^T) / 2 <= -eps I is convex, and its Euclidean projection clips the symmetric
    part's eigenvalues at -eps. ADMM alternates the regression (one Cholesky factor of
    G + rho I for every iteration) and the projection, and stops when both residuals are
    within ``tol`` relative to the iterates' size. The gating is the one the model is built
    with (its covariances floored at ``floor`` as in :func:`_model`).

    Returns:
        (A of shape (K, d, d), initial cost, final cost, iterations, converged).
    """
    Y, W, lay = problem.X, problem.V, problem.lay
    n, d, k = len(Y), lay.d, lay.k
    a, mu, Lsig, M0, S0, _ = problem.unpack(theta0)
    gate = GaussianMixture(np.exp(a - logsumexp(a)), mu, _floored(Lsig @ np.swapaxes(Lsig, 1, 2), floor))
    h = gate.responsibilities(Y)
    phi = (h[:, :, None] * Y[:, None, :]).reshape(n, k * d)
    G = phi.T @ phi / n + 2.0 * problem.gain_penalty * np.eye(k * d)
    rhs = phi.T @ W / n
    rho = float(np.trace(G)) / (k * d)
    factor = cho_factor(G + rho * np.eye(k * d))

    def as_theta(A):  # theta[(k, j), i] = A_k[i, j]
        return np.swapaxes(A, 1, 2).reshape(k * d, d)

    def as_gains(t):
        return np.swapaxes(t.reshape(k, d, d), 1, 2)

    def cost(A):
        r = phi @ as_theta(A) - W
        return 0.5 * float((r * r).sum()) / n + problem.gain_penalty * float((A * A).sum())

    A0 = _gain(M0, S0, problem.eps)
    z, u = as_theta(A0), np.zeros((k * d, d))
    converged, it = False, 0
    while not converged and it < max_iter:
        it += 1
        x = cho_solve(factor, rhs + rho * (z - u))
        z_old = z
        z = as_theta(_project_stable(as_gains(x + u), problem.eps))
        u = u + x - z
        size = max(float(np.linalg.norm(x)), float(np.linalg.norm(z)), 1e-300)
        primal, dual = float(np.linalg.norm(x - z)), rho * float(np.linalg.norm(z - z_old))
        converged = primal <= tol * size and dual <= tol * max(rho * float(np.linalg.norm(u)), size)
    A = np.ascontiguousarray(as_gains(z))
    return A, cost(A0), cost(A), it, converged


def _project_stable(A: np.ndarray, eps: float) -> np.ndarray:
    """The nearest gains (Frobenius) with every eigenvalue of (A_k + A_k^T) / 2 at most -eps."""
    sym = 0.5 * (A + np.swapaxes(A, 1, 2))
    w, U = np.linalg.eigh(sym)
    clipped = (U * np.minimum(w, -eps)[:, None, :]) @ np.swapaxes(U, 1, 2)
    return 0.5 * (clipped + np.swapaxes(clipped, 1, 2)) + 0.5 * (A - np.swapaxes(A, 1, 2))


_HUGE = 1e300


def _minimize_subset(problem, theta, free, max_iter, bounds=None):
    """L-BFGS-B over the entries of theta where ``free`` is True; returns (theta, cost, iterations)."""
    base = theta.copy()

    def fun(sub):
        # A line-search probe can leave the region where the objective is defined
        # (overflowing gains, a singular factor): answer with a huge cost so the
        # search backs off, instead of failing the whole fit.
        if not np.all(np.isfinite(sub)):
            return _HUGE, np.zeros_like(sub)
        full = base.copy()
        full[free] = sub
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                value, grad = problem(full)
        except np.linalg.LinAlgError:
            return _HUGE, np.zeros_like(sub)
        grad = grad[free]
        if not (np.isfinite(value) and np.all(np.isfinite(grad))):
            return _HUGE, np.zeros_like(sub)
        return value, grad

    sub_bounds = None if bounds is None else [b for b, f in zip(bounds, free, strict=True) if f]
    start = (
        theta[free]
        if sub_bounds is None
        else np.clip(
            theta[free],
            *np.array([(-np.inf if lo is None else lo, np.inf if hi is None else hi) for lo, hi in sub_bounds]).T,
        )
    )
    res = minimize(fun, start, jac=True, method="L-BFGS-B", bounds=sub_bounds, options={"maxiter": max_iter})
    out = base.copy()
    out[free] = res.x
    return out, float(res.fun), int(res.nit)


def _floored(covs: np.ndarray, floor: float) -> np.ndarray:
    """The covariances with every eigenvalue below ``floor`` raised to it (the others untouched).

    The Cholesky factor keeps the search's covariances positive definite in exact arithmetic
    only: where the data never leave a subspace (a 9-D finger posture moves on one or two
    synergies), L L^T can lose its small eigenvalues to rounding (1e-19 of the largest,
    measured on a learned finger slave, which then failed to load). EM's floor keeps them
    positive definite; a covariance already above it is returned bit for bit.
    """
    out = covs.copy()
    w, V = np.linalg.eigh(covs)
    for k in np.flatnonzero(w.min(axis=1) < floor):
        out[k] = (V[k] * np.maximum(w[k], floor)) @ V[k].T
    return out


def _log_diag_bounds(layout: _Layout) -> list:
    """Bounds keeping every Cholesky diagonal in [e^-9, e^3] (data scaled to unit size).

    Gating and noise covariances can then neither collapse nor explode during the search.
    """
    bounds: list[tuple[float | None, float | None]] = [(None, None)] * layout.size
    for name in ("lsig", "lq"):
        if name in layout.slices:
            start = layout.slices[name].start
            for k in range(layout.k):
                for j in layout.diag_in_tril:
                    bounds[start + k * layout.nt + j] = (-9.0, 3.0)
    return bounds


def _n_seds_params(k: int, d: int, objective: str) -> int:
    nt = d * (d + 1) // 2
    per = 1 + d + nt + nt + d * (d - 1) // 2 + (nt if objective == "likelihood" else 0)
    return k * per - 1


def _residual_covariances(Y, W, priors, mu, Lsig, A) -> np.ndarray:
    """Responsibility-weighted covariance of velocity residuals per component."""
    gmm = GaussianMixture(priors, mu, Lsig @ np.swapaxes(Lsig, 1, 2))
    h = gmm.responsibilities(Y)
    res = W[:, None, :] - np.einsum("kij,nj->nki", A, Y)
    nk = h.sum(axis=0) + 1e-12
    q = np.einsum("nk,nki,nkj->kij", h, res, res) / nk[:, None, None]
    scale = float(np.mean(np.var(W, axis=0))) or 1.0
    return 0.5 * (q + np.swapaxes(q, 1, 2)) + 1e-6 * scale * np.eye(Y.shape[1])
