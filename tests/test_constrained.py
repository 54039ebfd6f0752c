import numpy as np
import pytest

from cds_service.errors import DataError, ShapeError
from cds_service.learning.constrained import fit_origin_gmm
from cds_service.learning.gmr import GMR


def finger_like_data(rng, n=600):
    """y(x): a finger-closure-like curve through the origin, plus noise."""
    x = rng.uniform(0.0, 0.4, size=(n, 1))
    y = np.hstack([-1.2 * np.tanh(6 * x), -0.5 * x + 0.8 * x**2]) + 0.01 * rng.normal(size=(n, 2))
    return x, y


@pytest.mark.parametrize("k", [1, 3, 6])
def test_regression_passes_through_the_origin(rng, k):
    x, y = finger_like_data(rng)
    model = fit_origin_gmm(x, y, k, random_state=0)
    g = GMR(model.gmm, model.input_dims, model.output_dims)
    at_zero = g.predict(np.zeros((1, 1)))
    assert np.abs(at_zero).max() < 1e-9
    assert np.abs(g.predict_one(np.zeros(1))).max() < 1e-9
    assert model.meta["origin_constrained"] is True


def test_origin_constraint_holds_for_multivariate_inputs(rng):
    x = rng.normal(size=(500, 3))
    y = np.column_stack([np.sin(x[:, 0]) + x[:, 1] * x[:, 2], x[:, 2] ** 2 - x[:, 0]])
    model = fit_origin_gmm(x, y, 4, random_state=1)
    g = GMR(model.gmm, model.input_dims, model.output_dims)
    assert np.abs(g.predict(np.zeros((1, 3)))).max() < 1e-9


def test_constrained_fit_follows_the_data(rng):
    x, y = finger_like_data(rng)
    model = fit_origin_gmm(x, y, 5, random_state=0)
    g = GMR(model.gmm, model.input_dims, model.output_dims)
    assert np.abs(g.predict(x) - y).mean() < 0.05


def test_bad_input(rng):
    with pytest.raises(ShapeError, match="same number of rows"):
        fit_origin_gmm(rng.normal(size=(20, 1)), rng.normal(size=(19, 2)), 1)
    y = rng.normal(size=(20, 2))
    y[0, 0] = np.inf
    with pytest.raises(DataError, match="Y holds 1 non-finite"):
        fit_origin_gmm(rng.normal(size=(20, 1)), y, 1)
    with pytest.raises(DataError, match="free parameters"):
        fit_origin_gmm(rng.normal(size=(5, 1)), rng.normal(size=(5, 2)), 3)
