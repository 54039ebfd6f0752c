"""The ballistic predictor of the catch: the crossing of an analytic flight, and its refusals."""

import numpy as np
import pytest

from cds_service.errors import CDSError
from cds_service.sim.interception import GRAVITY_M_S2, BallisticPredictor, toss_velocity


def _flight(p0, v0, t):
    return p0 + v0 * t - np.array([0.0, 0.0, 0.5 * GRAVITY_M_S2 * t**2])


def test_toss_velocity_lands_where_and_when_asked():
    start, end = np.array([-0.7, 0.1, 0.05]), np.array([-0.4, 0.06, 0.0])
    v = toss_velocity(start, end, 1.2)
    np.testing.assert_allclose(_flight(start, v, 1.2), end, atol=1e-12)
    with pytest.raises(CDSError, match="flight_s must be positive"):
        toss_velocity(start, end, 0.0)


def test_the_crossing_of_a_flight_is_found_from_its_first_samples():
    p0, v0 = np.array([-0.7, 0.1, 0.05]), np.array([0.25, -0.03, 5.8])
    pred = BallisticPredictor()
    for k, t in enumerate(np.arange(0.0, 0.05, 0.01)):
        pred.observe(t, _flight(p0, v0, t))
        if k < 2:
            assert pred.crossing(0.0) is None  # too few observations to fit
    t_hit, p_hit = pred.crossing(0.0)
    # Where -g/2 t^2 + vz t + z0 = 0 on the way down.
    a, b, c = -0.5 * GRAVITY_M_S2, v0[2], p0[2]
    t_true = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
    assert t_hit == pytest.approx(t_true, abs=1e-9)
    np.testing.assert_allclose(p_hit, _flight(p0, v0, t_true), atol=1e-9)
    assert p_hit[2] == pytest.approx(0.0, abs=1e-9)
    assert pred.elapsed == pytest.approx(0.04)


def test_noisy_samples_refine_the_prediction():
    rng = np.random.default_rng(3)
    p0, v0 = np.array([-0.7, 0.1, 0.05]), np.array([0.25, 0.0, 5.8])
    t_true = (v0[2] + np.sqrt(v0[2] ** 2 + 2 * GRAVITY_M_S2 * p0[2])) / GRAVITY_M_S2
    pred, errors = BallisticPredictor(), []
    for t in np.arange(0.0, 0.6, 0.01):
        pred.observe(t, _flight(p0, v0, t) + rng.normal(0, 0.002, 3))
        hit = pred.crossing(0.0)
        if hit is not None:
            errors.append(float(np.linalg.norm(hit[1] - _flight(p0, v0, t_true))))
    assert errors[-1] < errors[0] and errors[-1] < 0.01


def test_a_flight_that_never_reaches_the_height_has_no_crossing():
    pred = BallisticPredictor()
    for t in (0.0, 0.01, 0.02):
        pred.observe(t, _flight(np.zeros(3), np.array([0.0, 0.0, 1.0]), t))
    assert pred.crossing(1.0) is None  # the apex is 5 cm up


def test_bad_observations_are_refused_by_name():
    pred = BallisticPredictor()
    pred.observe(0.1, [0.0, 0.0, 0.0])
    with pytest.raises(CDSError, match="must increase"):
        pred.observe(0.1, [0.0, 0.0, 0.0])
    with pytest.raises(CDSError, match="NaN or inf"):
        pred.observe(0.2, [0.0, np.nan, 0.0])
    assert len(pred) == 1  # nothing refused was kept
    with pytest.raises(CDSError, match="min_samples"):
        BallisticPredictor(min_samples=1)
