"""Gaussian mixture regression (GMR): E[y | x] and Cov[y | x] under a joint GMM.

For each component k, with input block I and output block O,

    mu_k(x)    = mu_O + Sigma_OI Sigma_I^-1 (x - mu_I) = A_k x + b_k
    Sigma_k|x  = Sigma_O - Sigma_OI Sigma_I^-1 Sigma_IO
    h_k(x)     = pi_k N(x; mu_I, Sigma_I) / sum_j pi_j N(x; mu_I^j, Sigma_I^j)

and the regression is E[y | x] = sum_k h_k(x) mu_k(x). Responsibilities are
computed with log-sum-exp, so queries far from the data stay finite (the nearest
component in Mahalanobis distance takes over; they never become NaN).

Everything that does not depend on the query is precomputed once, so a single
query costs a handful of small numpy operations.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import ShapeError
from ._checks import as_points
from .gmm import GaussianMixture

__all__ = ["GMR", "StackedGMR"]

_LOG_2PI = float(np.log(2.0 * np.pi))
_MAHA_CAP = 1e300


class GMR:
    """A conditioned mixture of linear-Gaussian experts, ready to query.

    Args:
        gmm: The joint mixture.
        input_dims: Indices of the conditioning dimensions.
        output_dims: Indices of the predicted dimensions (default: all others).

    Attributes:
        A: Per-component gains Sigma_OI Sigma_I^-1, shape (K, d_out, d_in).
        b: Per-component offsets mu_O - A mu_I, shape (K, d_out).
    """

    def __init__(self, gmm: GaussianMixture, input_dims, output_dims=None):
        d = gmm.n_dims
        inp = np.atleast_1d(np.asarray(input_dims, dtype=int))
        out = (
            np.setdiff1d(np.arange(d), inp)
            if output_dims is None
            else np.atleast_1d(np.asarray(output_dims, dtype=int))
        )
        if inp.size == 0 or out.size == 0:
            raise ShapeError("input_dims and output_dims must both be non-empty")
        if np.any(inp < 0) or np.any(inp >= d) or np.any(out < 0) or np.any(out >= d):
            raise ShapeError(f"dimension indices must lie in [0, {d}); got input {inp.tolist()}, output {out.tolist()}")
        if np.intersect1d(inp, out).size:
            raise ShapeError(f"input_dims {inp.tolist()} and output_dims {out.tolist()} overlap")
        k = gmm.n_components
        kk = np.arange(k)
        s_ii = gmm.covariances[np.ix_(kk, inp, inp)]
        s_oi = gmm.covariances[np.ix_(kk, out, inp)]
        s_oo = gmm.covariances[np.ix_(kk, out, out)]
        s_ii_inv = np.linalg.inv(s_ii)
        A = s_oi @ s_ii_inv
        b = gmm.means[:, out] - np.einsum("koi,ki->ko", A, gmm.means[:, inp])
        cond = s_oo - A @ np.swapaxes(s_oi, 1, 2)
        self.input_dims = inp
        self.output_dims = out
        self._setup(gmm.priors, gmm.means[:, inp], s_ii, A, b, 0.5 * (cond + np.swapaxes(cond, 1, 2)))

    @classmethod
    def from_experts(cls, priors, means_in, covariances_in, A, b, conditional_covariances=None) -> GMR:
        """Build from the gating mixture over x and the linear experts y = A_k x + b_k."""
        self = cls.__new__(cls)
        means_in = np.asarray(means_in, float)
        k, d_in = means_in.shape
        A = np.asarray(A, float)
        d_out = A.shape[1]
        self.input_dims = np.arange(d_in)
        self.output_dims = np.arange(d_in, d_in + d_out)
        if conditional_covariances is None:
            conditional_covariances = np.zeros((k, d_out, d_out))
        self._setup(
            np.asarray(priors, float),
            means_in,
            np.asarray(covariances_in, float),
            A,
            np.asarray(b, float),
            np.asarray(conditional_covariances, float),
        )
        return self

    def _setup(self, priors, means_in, covs_in, A, b, cond_covs):
        chol = np.linalg.cholesky(covs_in)
        self.priors = priors
        self.means_in = np.ascontiguousarray(means_in)
        self.A = np.ascontiguousarray(A)
        self.b = np.ascontiguousarray(b)
        self.conditional_covariances = cond_covs
        self._linv = np.ascontiguousarray(np.linalg.inv(chol))  # (K, d_in, d_in), lower triangular
        d_in = means_in.shape[1]
        log_det = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
        self._log_norm = np.log(priors) - 0.5 * (d_in * _LOG_2PI + log_det)
        # Gates for one query (local_linear_one): with x_a = [x, 1],
        #   log pi_k N(x) = log_norm_k - 0.5 (x^T P_k x - 2 mu_k^T P_k x + mu_k^T P_k mu_k)
        # is linear in vec(x_a x_a^T), so one product gives all K of them.
        k = self.A.shape[0]
        da = d_in + 1
        prec = np.swapaxes(self._linv, 1, 2) @ self._linv
        pmu = np.einsum("kij,kj->ki", prec, self.means_in)
        gates = np.zeros((k, da, da))
        gates[:, :d_in, :d_in] = -0.5 * prec
        gates[:, :d_in, d_in] = pmu
        gates[:, d_in, d_in] = self._log_norm - 0.5 * np.einsum("ki,ki->k", pmu, self.means_in)
        self._gate_w = np.ascontiguousarray(gates.reshape(k, -1))
        self._d_in = d_in
        # The single-query fast path is a stack of one (see StackedGMR).
        self._single = StackedGMR([self], [np.arange(d_in)], d_in)

    @property
    def n_inputs(self) -> int:
        """Dimension of x."""
        return self.means_in.shape[1]

    @property
    def n_outputs(self) -> int:
        """Dimension of y."""
        return self.A.shape[1]

    @property
    def n_components(self) -> int:
        """Number of components K."""
        return self.A.shape[0]

    def _log_gates(self, X: np.ndarray) -> np.ndarray:
        z = np.einsum("kij,nj->nki", self._linv, X) - np.einsum("kij,kj->ki", self._linv, self.means_in)[None]
        maha = np.minimum(np.einsum("nki,nki->nk", z, z), _MAHA_CAP)
        return self._log_norm[None, :] - 0.5 * maha

    def responsibilities(self, X) -> np.ndarray:
        """h_k(x_n), shape (N, K); each row sums to 1."""
        X = as_points(X, "x", self.n_inputs)
        logp = self._log_gates(X)
        logp -= logp.max(axis=1, keepdims=True)
        h = np.exp(logp)
        return h / h.sum(axis=1, keepdims=True)

    def predict(self, X, return_covariance: bool = False):
        """E[y | x] for a batch of inputs.

        Args:
            X: Inputs, shape (N, d_in) (a 1-D array is read as N one-dimensional inputs
                when d_in = 1, else as a single point).
            return_covariance: Also return Cov[y | x] (law of total covariance).

        Returns:
            Means of shape (N, d_out), and with ``return_covariance`` covariances of
            shape (N, d_out, d_out).
        """
        X = np.asarray(X, dtype=float)
        if X.ndim == 1 and self.n_inputs > 1:
            X = X[None, :]
        X = as_points(X, "x", self.n_inputs)
        h = self.responsibilities(X)
        mu_k = np.einsum("koi,ni->nko", self.A, X) + self.b[None]
        mean = np.einsum("nk,nko->no", h, mu_k)
        if not return_covariance:
            return mean
        second = np.einsum("nk,koq->noq", h, self.conditional_covariances) + np.einsum("nk,nko,nkq->noq", h, mu_k, mu_k)
        cov = second - np.einsum("no,nq->noq", mean, mean)
        return mean, 0.5 * (cov + np.swapaxes(cov, 1, 2))

    def predict_one(self, x: np.ndarray) -> np.ndarray:
        """E[y | x] for one finite input of shape (d_in,); the control-loop fast path.

        No validation is done here: callers in the loop validate their state once.
        Distances are capped as in :meth:`responsibilities`, so the result is never NaN.
        """
        return self._single.predict_one(x)

    def local_linear_one(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mixture's local affine map at x: (sum_k h_k(x) A_k, sum_k h_k(x) b_k).

        E[y | x] = A_eff x + b_eff at this x; used for linearly-implicit integration.
        """
        xa = np.ones(self._d_in + 1)
        xa[: self._d_in] = x
        logp = np.dot(self._gate_w, np.multiply(xa[:, None], xa).ravel())
        top = max(logp.tolist())
        if not math.isfinite(top):
            h = self.responsibilities(x[None, :])[0]
        else:
            h = np.exp(logp - top)
            h /= h.sum()
        return np.tensordot(h, self.A, axes=1), h @ self.b


class StackedGMR:
    """Several :class:`GMR` queried as one: y_i = E[y_i | x[inputs_i]] for every i, in a few products.

    The control loop asks every slave of a CDS the same kind of question each tick
    (all inference models at Psi, all slave DS at their own states). Queried one by
    one, each GMR costs a dozen numpy calls; stacked, all of them together cost
    about as much as one. With z_k = L_k^-1 (x - mu_k) (whitened input) and the
    expert outputs A_k x + b_k, everything is one product M x + c; per-mixture
    gates, normalisers and weighted sums follow from fixed 0/1 summation matrices.

    Args:
        gmrs: The mixtures.
        inputs: Per mixture, the indices of ``x`` it conditions on (mixtures may share them).
        n_inputs: Length of ``x``.

    The output is the concatenation of every mixture's y, in order. Distances are
    capped (as in :meth:`GMR.responsibilities`) and gates are normalised per mixture
    from its largest log-gate, so a finite query never gives NaN; outputs that
    overflow are the caller's to check.
    """

    def __init__(self, gmrs, inputs, n_inputs: int):
        gmrs = list(gmrs)
        inputs = [np.atleast_1d(np.asarray(i, dtype=int)) for i in inputs]
        if not gmrs or len(gmrs) != len(inputs):
            raise ShapeError(f"need one input index set per mixture; got {len(gmrs)} mixtures, {len(inputs)} sets")
        for g, idx in zip(gmrs, inputs, strict=True):
            if idx.size != g.n_inputs or np.any(idx < 0) or np.any(idx >= n_inputs):
                raise ShapeError(f"a mixture with {g.n_inputs} inputs got input indices {idx.tolist()} of {n_inputs}")
        ks = [g.n_components for g in gmrs]
        k_tot = sum(ks)
        n_gate = sum(k * g.n_inputs for k, g in zip(ks, gmrs, strict=True))
        n_exp = sum(k * g.n_outputs for k, g in zip(ks, gmrs, strict=True))
        n_out = sum(g.n_outputs for g in gmrs)
        M = np.zeros((n_gate + n_exp, n_inputs))
        c = np.zeros(n_gate + n_exp)
        gate_sum = np.zeros((k_tot, n_gate))
        log_norm = np.zeros(k_tot)
        expert_of = np.zeros(n_exp, dtype=int)
        collect = np.zeros((n_out, n_exp))
        normaliser = np.zeros((n_out, k_tot))
        row_g, row_e, comp, out = 0, n_gate, 0, 0
        self._groups = []
        for g, idx in zip(gmrs, inputs, strict=True):
            k, di, do = g.n_components, g.n_inputs, g.n_outputs
            self._groups.append((comp, comp + k))
            for j in range(k):
                M[np.ix_(range(row_g, row_g + di), idx)] = g._linv[j]
                c[row_g : row_g + di] = -g._linv[j] @ g.means_in[j]
                gate_sum[comp + j, row_g : row_g + di] = -0.5
                row_g += di
                M[np.ix_(range(row_e, row_e + do), idx)] = g.A[j]
                c[row_e : row_e + do] = g.b[j]
                expert_of[row_e - n_gate : row_e - n_gate + do] = comp + j
                collect[range(out, out + do), range(row_e - n_gate, row_e - n_gate + do)] = 1.0
                row_e += do
            log_norm[comp : comp + k] = g._log_norm
            normaliser[out : out + do, comp : comp + k] = 1.0
            comp += k
            out += do
        self._M, self._c = np.ascontiguousarray(M), c
        self._n_gate = n_gate
        self._gate_sum = gate_sum
        self._log_norm = log_norm
        self._floor = log_norm - 0.5 * _MAHA_CAP
        self._expert_of = expert_of
        self._collect = collect
        self._normaliser = normaliser
        self.n_inputs = n_inputs
        self.n_outputs = n_out
        self._quadratic = None
        if n_inputs == 1:
            # log-gate_k(x) = log_norm_k - 0.5 sum_i (m_i x + c_i)^2 and expert rows m x + c.
            m, cc = M[:, 0], c
            g2 = gate_sum.dot(m[:n_gate] ** 2)
            g1 = gate_sum.dot(2.0 * m[:n_gate] * cc[:n_gate])
            g0 = gate_sum.dot(cc[:n_gate] ** 2) + log_norm
            gates = np.stack([g2, g1, g0], axis=1)
            experts = np.stack([np.zeros(n_exp), m[n_gate:], cc[n_gate:]], axis=1)
            self._quadratic = np.ascontiguousarray(np.vstack([gates, experts]))

    def predict_one(self, x: np.ndarray) -> np.ndarray:
        """All outputs, concatenated, for one finite input of shape (n_inputs,) (no validation)."""
        r = self._M.dot(x)
        r += self._c
        z = r[: self._n_gate]
        z *= z
        logp = self._gate_sum.dot(z)
        logp += self._log_norm
        return self._combine(logp, r[self._n_gate :])

    def predict_scalar(self, x: float) -> np.ndarray:
        """:meth:`predict_one` for a one-dimensional input given as a float.

        With one input the log-gates are quadratics in x and the experts lines, so a
        single product with [x^2, x, 1] gives them all.
        """
        if self._quadratic is None:
            raise ShapeError(f"predict_scalar needs a one-input stack; this one has {self.n_inputs} inputs")
        r = self._quadratic.dot(np.array((x * x, x, 1.0)))
        k = self._log_norm.size
        return self._combine(r[:k], r[k:])

    def _combine(self, logp: np.ndarray, experts: np.ndarray) -> np.ndarray:
        """Normalised gates per mixture, then the gate-weighted expert outputs."""
        vals = logp.tolist()
        for a, b in self._groups:
            top = max(vals[a:b])
            if not math.isfinite(top):  # a mixture's gates all underflowed: cap the distances, again
                with np.errstate(invalid="ignore"):
                    capped = np.maximum(np.where(np.isnan(logp), -np.inf, logp), self._floor)
                return self._combine(capped, experts)
            logp[a:b] -= top
        h = np.exp(logp, out=logp)
        weighted = h[self._expert_of]
        weighted *= experts
        return self._collect.dot(weighted) / self._normaliser.dot(h)
