import numpy as np
import pytest

from cds_service.errors import ShapeError
from cds_service.learning.gmm import GaussianMixture
from cds_service.learning.gmr import GMR


def random_spd(rng, d):
    q = rng.normal(size=(d, d))
    return q @ q.T + d * np.eye(d)


def test_single_gaussian_equals_the_analytic_conditional(rng):
    d = 5
    mu = rng.normal(size=d)
    S = random_spd(rng, d)
    gmm = GaussianMixture(np.array([1.0]), mu[None], S[None])
    inp, out = [0, 3], [1, 2, 4]
    X = rng.normal(size=(7, 2))
    mean, cov = GMR(gmm, inp, out).predict(X, return_covariance=True)
    S_ii, S_oi, S_oo = S[np.ix_(inp, inp)], S[np.ix_(out, inp)], S[np.ix_(out, out)]
    expected_mean = mu[out] + (S_oi @ np.linalg.solve(S_ii, (X - mu[inp]).T)).T
    expected_cov = S_oo - S_oi @ np.linalg.solve(S_ii, S_oi.T)
    np.testing.assert_allclose(mean, expected_mean, rtol=1e-12, atol=1e-12)
    for c in cov:
        np.testing.assert_allclose(c, expected_cov, rtol=1e-10, atol=1e-12)


def mixture(rng, k=8, d=6):
    pri = rng.uniform(0.5, 1.5, k)
    return GaussianMixture(pri / pri.sum(), rng.normal(size=(k, d)), np.array([random_spd(rng, d) for _ in range(k)]))


def test_batched_single_and_reference_agree(rng):
    gmm = mixture(rng)
    g = GMR(gmm, [0, 1, 2], [3, 4, 5])
    X = rng.normal(size=(50, 3)) * 3
    batch = g.predict(X)
    for x, y in zip(X, batch, strict=True):
        np.testing.assert_allclose(g.predict_one(x), y, rtol=1e-10, atol=1e-12)
    # Reference: responsibilities from the marginal mixture, then each expert.
    h = gmm.marginal([0, 1, 2]).responsibilities(X)
    ref = sum(
        h[:, [k]]
        * (
            gmm.means[k, 3:]
            + (gmm.covariances[k, 3:, :3] @ np.linalg.solve(gmm.covariances[k, :3, :3], (X - gmm.means[k, :3]).T)).T
        )
        for k in range(gmm.n_components)
    )
    np.testing.assert_allclose(batch, ref, rtol=1e-9, atol=1e-10)


def test_mixture_covariance_is_the_law_of_total_covariance(rng):
    gmm = mixture(rng, k=3, d=3)
    g = GMR(gmm, [0], [1, 2])
    x = np.array([[0.3]])
    mean, cov = g.predict(x, return_covariance=True)
    h = g.responsibilities(x)[0]
    mus = g.A[:, :, 0] * 0.3 + g.b
    expected = sum(h[k] * (g.conditional_covariances[k] + np.outer(mus[k], mus[k])) for k in range(3)) - np.outer(
        mean[0], mean[0]
    )
    np.testing.assert_allclose(cov[0], expected, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov[0]) > 0)


@pytest.mark.parametrize("scale", [1e3, 1e8, 1e50, 1e150])
def test_far_from_the_data_stays_finite(rng, scale):
    gmm = mixture(rng, k=4, d=4)
    g = GMR(gmm, [0, 1], [2, 3])
    X = rng.normal(size=(20, 2)) * scale
    y = g.predict(X)
    assert np.all(np.isfinite(g.responsibilities(X)))
    assert np.all(np.isfinite(y))
    assert np.all(np.isfinite(np.array([g.predict_one(x) for x in X])))
    np.testing.assert_allclose(g.responsibilities(X).sum(axis=1), 1.0)


def test_bad_splits_are_rejected(rng):
    gmm = mixture(rng, k=2, d=3)
    with pytest.raises(ShapeError, match="overlap"):
        GMR(gmm, [0, 1], [1, 2])
    with pytest.raises(ShapeError, match=r"\[0, 3\)"):
        GMR(gmm, [0], [5])
    with pytest.raises(ShapeError, match="must have 2 columns"):
        GMR(gmm, [0, 1]).predict(np.zeros((4, 3)))


def test_stacked_query_equals_each_mixture_alone(rng):
    from cds_service.learning.gmr import StackedGMR

    a = GMR(mixture(rng, k=8, d=6), [0, 1, 2], [3, 4, 5])
    b = GMR(mixture(rng, k=3, d=4), [0, 1], [2, 3])
    c = GMR(mixture(rng, k=5, d=3), [0], [1, 2])
    stacked = StackedGMR([a, b, c], [[0, 1, 2], [3, 4], [1]], 5)
    assert stacked.n_outputs == 7
    for scale in (0.1, 1.0, 10.0, 1e3, 1e160):  # the last overflows the squared distances
        for x in rng.normal(size=(20, 5)) * scale:
            expected = np.concatenate(
                [a.predict(x[None, :3])[0], b.predict(x[None, 3:])[0], c.predict(x[None, 1:2])[0]]
            )
            with np.errstate(over="ignore", invalid="ignore"):
                got = stacked.predict_one(x)
            np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12 * max(1.0, scale))


def test_stacked_scalar_query_for_one_shared_input(rng):
    from cds_service.learning.gmr import StackedGMR

    a = GMR(mixture(rng, k=8, d=10), [0], list(range(1, 10)))
    b = GMR(mixture(rng, k=4, d=4), [0], [1, 2, 3])
    stacked = StackedGMR([a, b], [[0], [0]], 1)
    for p in (0.0, 1e-3, 0.2, 3.0, 1e4):
        expected = np.concatenate([a.predict(np.array([[p]]))[0], b.predict(np.array([[p]]))[0]])
        np.testing.assert_allclose(stacked.predict_scalar(p), expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(stacked.predict_one(np.array([p])), expected, rtol=1e-9, atol=1e-12)
    with pytest.raises(ShapeError, match="one-input stack"):
        StackedGMR([a, GMR(mixture(rng, k=2, d=4), [0, 1], [2, 3])], [[0], [0, 1]], 2).predict_scalar(0.1)
    with pytest.raises(ShapeError, match="input indices"):
        StackedGMR([a], [[0, 1]], 2)
