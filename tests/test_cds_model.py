"""The paper's claims on the 2D example (Sec. III-B), measured."""

import numpy as np
import pytest

from cds_service.cds import CDSModel, CDSState, CouplingParams, rollout, step
from cds_service.demos.example2d import learn_example
from cds_service.errors import DataError, ParameterError, ShapeError
from cds_service.experiments.figures import PUSH_AT, perturbed_run


@pytest.fixture(scope="module")
def model():
    return learn_example(0)[0]


def slave_velocity_after_push(model, coupled):
    tr = perturbed_run(model, coupled=coupled, n=60)
    k = int(round(PUSH_AT / 0.02))
    return tr.xi_s_dot[0][k - 1, 0], tr.xi_s_dot[0][k + 1 : k + 10, 0]


def test_push_away_from_goal_reopens_the_slave_only_when_coupled(model):
    before, after = slave_velocity_after_push(model, coupled=True)
    assert before > 0  # closing before the push
    assert after.min() < 0  # re-opening after it
    before_u, after_u = slave_velocity_after_push(model, coupled=False)
    assert before_u > 0 and after_u.min() > 0  # the uncoupled slave keeps closing


def reopening(model, alpha=1.0, beta=1.0):
    tr = perturbed_run(model, alpha=alpha, beta=beta, n=120)
    k = int(round(PUSH_AT / 0.02))
    f = tr.xi_s[0][:, 0]
    speed = -tr.xi_s_dot[0][k + 1 :, 0].min() * alpha  # fastest re-opening rate [1/s]
    amplitude = f[k] - f[k:].min()
    return speed, amplitude


def test_reopening_speed_grows_with_alpha(model):
    speeds = [reopening(model, alpha=a)[0] for a in (0.5, 1.0, 2.0, 4.0)]
    assert all(b > a for a, b in zip(speeds, speeds[1:], strict=False)), speeds


def test_reopening_amplitude_grows_with_beta(model):
    amps = [reopening(model, beta=b)[1] for b in (0.5, 1.0, 2.0, 4.0)]
    assert amps[0] > 0
    assert all(b > a for a, b in zip(amps, amps[1:], strict=False)), amps


def test_in_coupled_runs_the_master_converges_before_the_slave(model):
    tr = rollout(model, CDSState.initial([0.3], [[-0.9]]), CouplingParams(dt=0.02), 400, stop_at_convergence=False)
    t_master = tr.t[np.argmax(np.abs(tr.xi_m[:, 0]) < 0.01 * 0.3)]
    t_slave = tr.t[np.argmax(np.abs(tr.xi_s[0][:, 0]) < 0.01 * 0.9)]
    assert t_master < t_slave


def test_global_convergence_from_random_states_and_parameters(model, rng):
    n_ok = 0
    for _ in range(200):
        state = CDSState.initial(rng.uniform(-1.0, 1.0, 1), [rng.uniform(-2.0, 2.0, 1)])
        # alpha, beta log-uniform over [0.1, 10] (scale parameters; the bounds included).
        alpha, beta = np.exp(rng.uniform(np.log(0.1), np.log(10.0), 2))
        params = CouplingParams(alpha=alpha, beta=beta, dt=0.05, epsilon=1e-3)
        tr = rollout(model, state, params, 1000, stop_at_convergence=False)  # 50 s
        assert np.all(np.isfinite(tr.xi_m)) and np.all(np.isfinite(tr.xi_s[0]))
        assert abs(tr.xi_m[-1, 0]) < 1e-2, (state, params)
        # Once the master has arrived the slave contracts monotonically, at a rate that
        # scales with alpha * beta and, outside the demonstrated range, with the SEDS
        # stability margin: every run is closing in, most have fully converged in 50 s.
        dist = np.abs(tr.xi_s[0][:, 0])
        assert np.all(np.diff(dist[-400:]) <= 1e-12), (state, params)
        assert dist[-1] < 0.5 * max(dist[0], 0.05), (state, params)
        n_ok += dist[-1] < 2e-2
    assert n_ok >= 160, n_ok


def test_measured_master_replaces_the_integrated_one(model):
    s = CDSState.initial([0.3], [[-0.9]])
    nxt = step(model, s, CouplingParams(dt=0.02), xi_m_measured=[0.2])
    expected = 0.2 + model.master.velocity_one(np.array([0.2]))[0] * 0.02
    assert nxt.xi_m[0] == pytest.approx(expected)


def test_convergence_flag_needs_both_velocities_below_epsilon(model):
    s = CDSState.initial([0.0], [[-0.5]])
    nxt = step(model, s, CouplingParams(dt=0.02, epsilon=1e-3))
    assert np.linalg.norm(nxt.xi_m_dot) < 1e-3 and not nxt.converged
    assert step(model, CDSState.initial([0.0], [[0.0]]), CouplingParams(dt=0.02)).converged


@pytest.mark.parametrize("alpha", [0.0, -1.0, float("nan"), float("inf"), "1"])
def test_alpha_must_be_positive(alpha):
    with pytest.raises(ParameterError, match="alpha must be"):
        CouplingParams(alpha=alpha)


def test_beta_must_be_positive():
    with pytest.raises(ParameterError, match="beta must be a finite number > 0, got -0.5"):
        CouplingParams(beta=-0.5)


def test_coupling_must_vanish_at_zero(model):
    with pytest.raises(ParameterError, match=r"Psi\(0\) = 0"):
        CDSModel(model.master, model.slaves, lambda x: x + 1.0)
    with pytest.raises(ParameterError, match="unknown coupling 'cosine'"):
        CDSModel(model.master, model.slaves, "cosine")


def test_dimension_mismatch_and_nan_state(model):
    params = CouplingParams(dt=0.02)
    with pytest.raises(ShapeError, match=r"xi_m must have shape \(1,\)"):
        step(model, CDSState.initial([0.1, 0.2], [[0.0]]), params)
    with pytest.raises(ShapeError, match="slave 'xi_f' state must have shape"):
        step(model, CDSState.initial([0.1], [[0.0, 1.0]]), params)
    with pytest.raises(DataError, match="NaN or inf"):
        step(model, CDSState.initial([np.nan], [[0.0]]), params)
    with pytest.raises(DataError, match="measured xi_m"):
        step(model, CDSState.initial([0.1], [[0.0]]), params, xi_m_measured=[np.inf])
    with pytest.raises(ShapeError, match="inference model takes 1 input"):
        CDSModel(model.master, model.slaves, lambda x: np.array([x[0], x[0]]))


def _algorithm_1(model, state, params, coupled=True):
    """Algorithm 1 written out from the model's parts, one slave and one query at a time."""
    xi_m_dot = model.master.velocity(state.xi_m)[0]
    xi_m = state.xi_m + params.dt * xi_m_dot
    psi = model.coupling(xi_m)
    out = []
    for s, x in zip(model.slaves, state.xi_s, strict=True):
        if coupled:
            tilde = s.inference.predict(psi[None])[0]
            v = s.dynamics.velocity(params.beta * (x - tilde))[0]
            out.append(x + params.alpha * params.dt * v)
        else:
            out.append(x + params.dt * s.dynamics.velocity(x)[0])
    return xi_m, out


def test_the_stacked_step_is_algorithm_1(rng):
    from cds_service.bench.cds_step import random_cds

    model = random_cds(3)  # the product's size: fingers d=9, orientation d=3, K=8 everywhere
    for coupled in (True, False):
        for _ in range(30):
            state = CDSState.initial(rng.normal(size=3) * 0.2, [rng.normal(size=9) * 0.3, rng.normal(size=3) * 0.3])
            params = CouplingParams(alpha=rng.uniform(0.1, 3.0), beta=rng.uniform(0.1, 3.0), dt=0.005)
            for _ in range(3):  # the later steps start from a state the step returned (not re-validated)
                xi_m, xi_s = _algorithm_1(model, state, params, coupled)
                state = step(model, state, params, coupled=coupled)
                np.testing.assert_allclose(state.xi_m, xi_m, rtol=1e-10, atol=1e-13)
                for a, b in zip(state.xi_s, xi_s, strict=True):
                    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13)


def test_large_gains_take_the_stable_implicit_increment(rng):
    from cds_service.bench.cds_step import random_cds

    model = random_cds(4)
    state = CDSState.initial([0.1, -0.1, 0.05], [rng.normal(size=9), rng.normal(size=3)])
    tildes = model.infer(step(model, state, CouplingParams(alpha=1.0, beta=1.0, dt=0.01)).xi_m)
    gaps = {}
    for gain in (5.0, 50.0, 5000.0):  # alpha beta dt L from about 2 to 2e5: an explicit step would overshoot
        nxt = step(model, state, CouplingParams(alpha=gain, beta=gain, dt=0.01))
        for s, x, t, got in zip(model.slaves, state.xi_s, tildes, nxt.xi_s, strict=True):
            assert np.all(np.isfinite(got))
            gap = np.linalg.norm(got - t)
            assert gap < np.linalg.norm(x - t)  # a contraction towards the inferred state ...
            gaps.setdefault(s.name, []).append(gap)
    for name, g in gaps.items():  # ... that reaches it as the gains grow
        assert g[0] > g[1] > g[2] and g[2] < 1e-2 * g[0], (name, g)


def test_a_state_from_another_model_is_checked_again(model):
    from cds_service.bench.cds_step import random_cds

    params = CouplingParams(dt=0.02)
    state = step(model, CDSState.initial([0.1], [[0.0]]), params)  # trusted by `model` only
    with pytest.raises(ShapeError, match=r"xi_m must have shape \(3,\)"):
        step(random_cds(), state, params)
    with pytest.raises(DataError, match="NaN or inf"):  # a hand-made state is always checked
        step(model, CDSState(np.array([np.nan]), (np.zeros(1),)), params)


def test_an_object_away_from_the_target_drives_the_slaves(rng):
    from cds_service.bench.cds_step import random_cds

    model = random_cds(5)
    state = CDSState.initial([0.05, 0.0, 0.02], [rng.normal(size=9) * 0.3, rng.normal(size=3) * 0.3])
    params = CouplingParams(alpha=1.0, beta=1.0, dt=0.005)
    plain = step(model, state, params)
    same = step(model, state, params, object_offset=np.zeros(3))
    np.testing.assert_allclose(same.xi_s[0], plain.xi_s[0], rtol=0, atol=0)
    offset = np.array([0.0, 0.0, 0.2])  # the object 20 cm above the target
    away = step(model, state, params, object_offset=offset)
    np.testing.assert_allclose(away.xi_m, plain.xi_m, rtol=0, atol=0)  # the hand still goes to the target
    for got, expected in zip(away.xi_s_tilde, model.infer(plain.xi_m - offset), strict=True):
        np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-13)
    with pytest.raises(DataError, match="object_offset must be finite with shape"):
        step(model, state, params, object_offset=[0.0, np.nan, 0.0])


def test_explicit_gains_keep_algorithm_1s_explicit_step():
    from cds_service.cds.model import EXPLICIT_STEP_LIMIT, explicit_gains, is_explicit

    dt, L = 0.01, 12.5  # 100 Hz, a finger slave's gain bound: alpha beta may be at most 4
    assert explicit_gains(1.5, 2.0, dt, L, 0.1) == (1.5, 2.0)  # already explicit: unchanged
    alpha, beta = explicit_gains(6.9, 6.2, dt, L, 0.1)
    assert beta == 6.2 and alpha == pytest.approx(4.0 / 6.2)  # the speed gives way, the amplitude stays
    assert alpha * beta * dt * L == pytest.approx(EXPLICIT_STEP_LIMIT) and is_explicit(alpha, beta * 0.999, dt, L)
    alpha, beta = explicit_gains(10.0, 80.0, dt, L, 0.1)  # alpha at its floor: beta gives way too
    assert alpha == 0.1 and beta == pytest.approx(40.0)
    assert not is_explicit(6.9, 6.2, dt, L)
