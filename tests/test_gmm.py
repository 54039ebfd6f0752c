import numpy as np
import pytest

from cds_service.errors import CDSError, DataError, ParameterError, ShapeError
from cds_service.learning.gmm import GaussianMixture, fit_gmm, kmeans_plusplus, select_gmm_bic


def two_blobs(rng, n=600):
    true_means = np.array([[-3.0, 0.0], [2.0, 1.5]])
    true_covs = np.array([[[1.0, 0.3], [0.3, 0.5]], [[0.4, -0.1], [-0.1, 0.8]]])
    gmm = GaussianMixture(np.array([0.35, 0.65]), true_means, true_covs)
    return gmm, gmm.sample(n, random_state=rng)


def test_em_recovers_a_known_two_component_mixture(rng):
    truth, X = two_blobs(rng, 4000)
    fit = fit_gmm(X, 2, random_state=0).gmm
    order = np.argsort(fit.means[:, 0])
    np.testing.assert_allclose(fit.priors[order], truth.priors, atol=0.03)
    np.testing.assert_allclose(fit.means[order], truth.means, atol=0.1)
    np.testing.assert_allclose(fit.covariances[order], truth.covariances, atol=0.1)


def test_em_is_seeded(rng):
    _, X = two_blobs(rng)
    a = fit_gmm(X, 3, random_state=7).gmm
    b = fit_gmm(X, 3, random_state=7).gmm
    np.testing.assert_array_equal(a.means, b.means)


def test_bic_selects_two_components(rng):
    _, X = two_blobs(rng, 2000)
    best, bics = select_gmm_bic(X, range(1, 6), random_state=0)
    assert best.n_components == 2
    assert set(bics) == {1, 2, 3, 4, 5}
    assert bics[2] == min(bics.values())


def test_kmeans_plusplus_returns_data_points(rng):
    X = rng.normal(size=(50, 3))
    c = kmeans_plusplus(X, 4, random_state=1)
    assert c.shape == (4, 3)
    assert all(any(np.array_equal(ci, x) for x in X) for ci in c)


def test_log_likelihood_matches_scipy(rng):
    from scipy.stats import multivariate_normal

    truth, X = two_blobs(rng, 20)
    expected = np.log(
        sum(
            p * multivariate_normal.pdf(X, m, c)
            for p, m, c in zip(truth.priors, truth.means, truth.covariances, strict=True)
        )
    )
    np.testing.assert_allclose(truth.log_likelihood(X), expected, rtol=1e-12)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_data_is_rejected(rng, bad):
    X = rng.normal(size=(100, 2))
    X[17, 1] = bad
    with pytest.raises(DataError, match="non-finite.*row 17, column 1"):
        fit_gmm(X, 2)


@pytest.mark.parametrize("k", [0, -1, 1.5, True])
def test_k_below_one_or_not_an_integer_is_rejected(rng, k):
    with pytest.raises(ParameterError, match="K"):
        fit_gmm(rng.normal(size=(100, 2)), k)


def test_too_few_points_for_the_parameters(rng):
    # 3 components in 2-D have 17 free parameters.
    with pytest.raises(DataError, match="17 free parameters but only 10 data points"):
        fit_gmm(rng.normal(size=(10, 2)), 3)


def test_mixture_shapes_must_agree():
    with pytest.raises(ShapeError, match="covariances must have shape"):
        GaussianMixture(np.array([1.0]), np.zeros((1, 2)), np.eye(3)[None])
    with pytest.raises(ShapeError, match="priors must have shape"):
        GaussianMixture(np.array([0.5, 0.5]), np.zeros((1, 2)), np.eye(2)[None])


def test_non_positive_definite_covariance_is_rejected():
    with pytest.raises(ParameterError, match="positive definite"):
        GaussianMixture(np.array([1.0]), np.zeros((1, 2)), np.array([[[1.0, 2.0], [2.0, 1.0]]]))


def test_every_error_shares_the_root_class(rng):
    with pytest.raises(CDSError):
        fit_gmm(rng.normal(size=(100, 2)), 0)
