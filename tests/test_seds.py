import numpy as np
import pytest

from cds_service.datasets import load_lasa_shape
from cds_service.errors import DataError, ObjectiveError, ParameterError, ShapeError, StabilityError
from cds_service.learning import seds as seds_module
from cds_service.learning.seds import fit_seds


def lasa_train(name, step=8):
    """Demos 1-4 of a shape, every `step`-th sample (subsampled for speed)."""
    shape = load_lasa_shape(name)
    X = np.vstack([p[::step] for p in shape.positions[:4]])
    V = np.vstack([v[::step] for v in shape.velocities[:4]])
    return X, V


def roll_out_batch(model, X0, dt=0.01, steps=30000):
    X = X0.copy()
    for _ in range(steps):
        X = X + dt * model.velocity(X)
    return X


@pytest.fixture(scope="module", params=["Angle", "Sine", "CShape"])
def lasa_model(request):
    X, V = lasa_train(request.param)
    return request.param, X, V, fit_seds(X, V, 4, max_iter=150, random_state=0)


def test_learned_lasa_models_pass_the_eigenvalue_check(lasa_model):
    _, _, _, model = lasa_model
    report = model.stability()
    sym = 0.5 * (model.A + np.swapaxes(model.A, 1, 2))
    np.testing.assert_allclose(report.max_eigenvalues, np.linalg.eigvalsh(sym).max(axis=1), rtol=1e-9, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(sym) <= -model.fit_info["stability_margin"] * (1 - 1e-9))
    assert report.attractor_residual == 0.0


def test_learned_lasa_models_fit_the_data_better_than_their_start(lasa_model):
    _, _, _, model = lasa_model
    assert model.fit_info["final_cost"] < model.fit_info["initial_cost"]


def test_reproductions_from_random_starts_converge(lasa_model, rng):
    name, X, _, model = lasa_model
    centre = 0.5 * (X.max(axis=0) + X.min(axis=0))
    extent = X.max(axis=0) - X.min(axis=0)
    starts = centre + (rng.uniform(size=(200, 2)) - 0.5) * 3.0 * extent
    end = roll_out_batch(model, starts)
    dist = np.linalg.norm(end - model.attractor, axis=1)
    assert np.all(np.isfinite(end))
    assert dist.max() < 1e-2 * extent.max(), f"{name}: worst distance {dist.max():.3g}"


def test_zero_velocity_at_the_attractor(lasa_model):
    _, _, _, model = lasa_model
    np.testing.assert_allclose(model.velocity(model.attractor[None]), 0.0, atol=1e-12)


def test_likelihood_objective_with_a_shifted_attractor(rng):
    X, V = lasa_train("Sine", step=10)
    att = np.array([5.0, -2.0])
    model = fit_seds(X + att, V, 3, objective="likelihood", attractor=att, max_iter=100, gating="optimised")
    assert model.stability().stable
    np.testing.assert_allclose(model.velocity(att[None]), 0.0, atol=1e-12)
    np.testing.assert_allclose(model.b, -np.einsum("kij,j->ki", model.A, att), atol=0)
    assert model.fit_info["objective"] == "likelihood"
    assert model.fit_info["final_cost"] < model.fit_info["initial_cost"]
    starts = att + rng.uniform(-60, 60, size=(200, 2))
    end = roll_out_batch(model, starts)
    assert np.linalg.norm(end - att, axis=1).max() < 0.5


def test_bic_selects_k_when_not_given():
    X, V = lasa_train("Line", step=10)
    model = fit_seds(X, V, None, k_range=range(1, 4), max_iter=50)
    bic = model.fit_info["bic"]
    assert set(bic) == {1, 2, 3}
    assert model.n_components == min(bic, key=bic.get)  # the K of the lowest BIC


@pytest.mark.parametrize("gating", ["em", "optimised"])
def test_an_unstable_result_is_refused(monkeypatch, gating):
    X, V = lasa_train("Line", step=20)

    def unstable_gain(M, S, eps):
        return np.abs(M @ np.swapaxes(M, 1, 2)) + np.eye(M.shape[1])

    def unstable_projection(A, eps):
        return np.abs(A) + np.eye(A.shape[1])

    monkeypatch.setattr(seds_module, "_gain", unstable_gain)
    monkeypatch.setattr(seds_module, "_project_stable", unstable_projection)
    with pytest.raises(StabilityError, match="fails the stability check") as info:
        fit_seds(X, V, 2, max_iter=5, gating=gating)
    assert np.all(info.value.max_eigenvalues > 0)


def test_unknown_objective():
    with pytest.raises(ObjectiveError, match=r"unknown objective 'l2'; choose one of \['mse', 'likelihood'\]"):
        fit_seds(np.zeros((10, 2)), np.zeros((10, 2)), 1, objective="l2")


def test_mismatched_shapes(rng):
    with pytest.raises(ShapeError, match="same number of rows, got 10 and 9"):
        fit_seds(rng.normal(size=(10, 2)), rng.normal(size=(9, 2)), 1)
    with pytest.raises(ShapeError, match="Xdot must have 2 columns"):
        fit_seds(rng.normal(size=(10, 2)), rng.normal(size=(10, 3)), 1)


def test_nan_in_velocities(rng):
    V = rng.normal(size=(50, 2))
    V[3, 0] = np.nan
    with pytest.raises(DataError, match="Xdot holds 1 non-finite"):
        fit_seds(rng.normal(size=(50, 2)), V, 1)


def test_k_below_one_and_too_few_points(rng):
    with pytest.raises(ParameterError, match="K"):
        fit_seds(rng.normal(size=(50, 2)), rng.normal(size=(50, 2)), 0)
    with pytest.raises(DataError, match="free parameters but only 12 data points"):
        fit_seds(rng.normal(size=(12, 2)), rng.normal(size=(12, 2)), 3)


def test_bad_stability_margin(rng):
    with pytest.raises(ParameterError, match="stability_margin must be > 0"):
        fit_seds(rng.normal(size=(50, 2)), rng.normal(size=(50, 2)), 1, stability_margin=0.0)


def test_gating_covariances_stay_positive_definite_on_data_in_a_subspace():
    # Postures of 9 finger motors driven by two synergies: the data never leave a 2-D
    # subspace, and L L^T of the fitted factors can lose its small eigenvalues to rounding
    # (a learned finger slave once had 1e-19 of the largest, and failed to load). The fit
    # floors them at EM's regularisation.
    rng = np.random.default_rng(3)
    basis = np.linalg.qr(rng.normal(size=(9, 2)))[0].T
    t = np.linspace(0.0, 2.0, 100)
    X, V = [], []
    for i in range(6):
        a = (1.0 + 0.1 * i) * np.exp(-2 * t)
        b = 0.3 * (1 + 0.2 * i) * np.sin(3 * t) * np.exp(-2 * t)
        P = np.outer(a, basis[0]) + np.outer(b, basis[1])
        X.append(P)
        V.append(np.gradient(P, t, axis=0))
    X, V = np.vstack(X), np.vstack(V)
    model = fit_seds(X, V, 2, random_state=0, reg_covar=1e-6)
    # The fit works on positions scaled to unit size: the floor is 1e-6 of their mean variance.
    floor = 1e-6 * float(np.mean(np.var(X, axis=0)))
    assert np.linalg.eigvalsh(model.covariances).min() >= 0.99 * floor
    np.linalg.cholesky(model.covariances)  # what loading the model does


def _reach_like(rng, n=400):
    """A 3-D reach toward the origin along curved paths (the master DS's kind of data)."""
    starts = rng.uniform([-0.4, -0.2, 0.05], [-0.25, 0.2, 0.25], size=(8, 3))
    X, V = [], []
    for x0 in starts:
        t = np.linspace(0.0, 1.0, n // 8)[:, None]
        bend = np.array([0.0, 0.08, -0.05]) * np.sin(np.pi * t)
        x = x0 * (1 - t) ** 2 + bend
        X.append(x)
        V.append(np.gradient(x, t[:, 0], axis=0))
    return np.vstack(X), np.vstack(V)


def test_the_gains_with_the_gating_fixed_are_the_same_whatever_the_rounding(rng):
    """Data changed at the last bit (as another BLAS kernel's rounding changes every sum) give the same field.

    The SEDS search over every parameter stops in one of many optima, which one hinging on such
    bits; with the gating fixed at EM's fit, the gains solve a strictly convex problem.
    """
    X, V = _reach_like(rng)
    bits = 1.0 + 2.0**-52 * rng.choice([-1.0, 1.0], size=X.shape)
    kw = dict(n_components=4, stability_margin=0.3, gain_penalty=1e-4, random_state=0)
    a, b = fit_seds(X, V, **kw), fit_seds(X * bits, V, **kw)
    assert a.fit_info["gating"] == "em" and a.fit_info["converged"] and b.fit_info["converged"]
    grid = np.stack(
        np.meshgrid(*[np.linspace(lo, hi, 6) for lo, hi in zip(X.min(0) - 0.1, X.max(0) + 0.1, strict=True)]), -1
    )
    grid = grid.reshape(-1, 3)
    fa, fb = a.velocity(grid), b.velocity(grid)
    rel = np.linalg.norm(fa - fb, axis=1) / np.maximum(np.linalg.norm(fa, axis=1), 1e-3)
    assert rel.max() < 1e-6


def test_the_convex_gains_are_optimal_among_stable_gains(rng):
    """No stable gains near the solution do better: the cost rises along every feasible direction tried."""
    X, V = _reach_like(rng)
    model = fit_seds(X, V, 3, stability_margin=0.3, gain_penalty=1e-4, random_state=0)
    Y, W, scale, rate = seds_module._normalised(X, V, model.attractor)
    h = seds_module.GaussianMixture(model.priors, (model.means - model.attractor) / scale, model.covariances / scale**2)
    resp = h.responsibilities(Y)
    lam = seds_module._ridge(1e-4, W, rate, "mse")
    eps = model.fit_info["stability_margin"]

    def cost(A):
        f = np.einsum("nk,kij,nj->ni", resp, A, Y)
        return 0.5 * float(((f - W) ** 2).sum()) / len(Y) + lam * float((A * A).sum())

    best = cost(model.A)
    assert best == pytest.approx(model.fit_info["final_cost"], rel=1e-9)
    assert best < model.fit_info["initial_cost"]
    for _ in range(50):
        step = seds_module._project_stable(model.A + 1e-3 * rng.normal(size=model.A.shape), eps)
        assert cost(step) >= best - 1e-12


def test_the_gating_fixed_asks_for_the_squared_error_and_a_known_gating():
    rng = np.random.default_rng(0)
    X, V = rng.normal(size=(50, 2)), rng.normal(size=(50, 2))
    with pytest.raises(ParameterError, match="not convex in the gains.*gating='optimised'"):
        fit_seds(X, V, 1, objective="likelihood")
    with pytest.raises(ParameterError, match="unknown gating 'fixed'.*'em', 'optimised'"):
        fit_seds(X, V, 1, gating="fixed")
    with pytest.raises(ParameterError, match="tol must be in"):
        fit_seds(X, V, 1, tol=0.0)
