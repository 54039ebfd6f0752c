import numpy as np
import pytest

from cds_service.cds.alpha_beta import AlphaBetaModel, LinearFit, fit_trial_alpha_beta
from cds_service.cds.grasp_set import CDSController, GraspSet, learn_grasp_set
from cds_service.cds.rotations import quat_to_matrix
from cds_service.demos.generator import generate_trial
from cds_service.errors import ModelFormatError, ParameterError, ShapeError


@pytest.fixture(scope="module")
def trials():
    out = []
    for g in ("power_palm_down", "pinch"):
        out += [generate_trial(g, random_state=100 + i, name=f"{g}_u{i}") for i in range(8)]
        out += [generate_trial(g, perturbed=True, random_state=200 + i, name=f"{g}_p{i}") for i in range(3)]
    return out


@pytest.fixture(scope="module")
def grasp_set(trials):
    return learn_grasp_set(trials, random_state=0)


def start_of(tr):
    return tr.hand_pos[0], quat_to_matrix(tr.hand_quat[0]), tr.fingers[0], tr.target_pos[0]


def run(ctrl, n):
    cmd = None
    for _ in range(n):
        cmd = ctrl.tick()
    return cmd


def test_every_mixture_of_every_grasp_is_stable(grasp_set):
    assert sorted(grasp_set.names) == ["pinch", "power_palm_down"]
    for g in grasp_set.grasps.values():
        for ds in (g.cds.master, *(s.dynamics for s in g.cds.slaves)):
            # Checked here from the matrices (not from the fit's own report): A_k + A_k^T < 0 for every k.
            sym = ds.A + np.swapaxes(ds.A, 1, 2)
            assert np.linalg.eigvalsh(sym).max() < 0
        for s in g.cds.slaves:
            # The gain ridge keeps even the 9-D finger slave integrable at control rates.
            assert s.lipschitz < 60.0, (g.name, s.name, s.lipschitz)
            assert np.abs(s.inference.predict(np.zeros((1, 1)))).max() < 1e-9


@pytest.mark.parametrize("grasp", ["power_palm_down", "pinch"])
def test_from_a_thousand_random_starts_around_the_object_the_hand_ends_at_the_grasp(grasp_set, grasp):
    """Global convergence of the learned master: every start in a 0.6 m box around the object, and on a
    1 m sphere, ends at the grasp (the attractor), and none stops anywhere else on the way."""
    master = grasp_set[grasp].cds.master
    rng = np.random.default_rng(42)
    box = rng.uniform(-0.3, 0.3, (900, 3))
    sphere = rng.normal(size=(100, 3))
    x = np.vstack([box, 0.5 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)])
    slowest_away = np.inf  # the least speed seen farther than 1 cm from the grasp
    for _ in range(3000):
        v = master.velocity(x)
        away = np.linalg.norm(x - master.attractor, axis=1) > 0.01
        if away.any():
            slowest_away = min(slowest_away, float(np.linalg.norm(v[away], axis=1).min()))
        x = x + 0.01 * v
    assert np.linalg.norm(x - master.attractor, axis=1).max() < 1e-3
    assert slowest_away > 1e-3  # no start came to rest short of the grasp


def test_reproduction_reaches_the_target_with_the_grasp_posture(grasp_set, trials):
    tr = trials[0]
    ctrl = CDSController(grasp_set, "power_palm_down", dt=0.01)
    ctrl.reset(*start_of(tr))
    cmd = run(ctrl, 600)
    g = grasp_set["power_palm_down"]
    assert np.linalg.norm(cmd.hand_pos - tr.target_pos[0]) < 2e-3
    assert np.abs(cmd.fingers - g.final_fingers).max() < 0.02
    assert np.linalg.norm(cmd.hand_rotation - g.palm_rotation) < 0.05


def test_a_grasp_switch_mid_run_converges_to_the_new_grasps_posture(grasp_set, trials):
    tr = trials[0]
    ctrl = CDSController(grasp_set, "power_palm_down", dt=0.01)
    ctrl.reset(*start_of(tr))
    before = run(ctrl, 40)
    ctrl.set_grasp("pinch")
    assert ctrl.grasp == "pinch"
    # The physical state is kept: the hand and fingers do not jump at the switch.
    hand, _, fingers = ctrl.physical()
    np.testing.assert_allclose(hand, before.hand_pos, atol=1e-12)
    np.testing.assert_allclose(fingers, before.fingers, atol=1e-12)
    cmd = run(ctrl, 800)
    pinch = grasp_set["pinch"]
    assert np.abs(cmd.fingers - pinch.final_fingers).max() < 0.02
    assert np.linalg.norm(cmd.hand_rotation - pinch.palm_rotation) < 0.05
    assert cmd.alpha > 0 and cmd.beta > 0 and ctrl.n_perturbations == 1


def test_a_target_jump_reopens_the_fingers_coupled_but_not_uncoupled(grasp_set, trials):
    tr = trials[0]
    reopen = {}
    for coupled in (True, False):
        ctrl = CDSController(grasp_set, "power_palm_down", dt=0.01, coupled=coupled)
        ctrl.reset(*start_of(tr))
        run(ctrl, 70)
        before = ctrl.physical()[2][4]  # index proximal
        ctrl.set_target(tr.target_pos[0] + [0.0, 0.12, 0.0])
        index = [run(ctrl, 1).fingers[4] for _ in range(40)]
        reopen[coupled] = before - min(index)
        final = run(ctrl, 800)
        assert np.linalg.norm(final.hand_pos - (tr.target_pos[0] + [0.0, 0.12, 0.0])) < 3e-3
    assert reopen[True] > 0.05 and reopen[False] <= 1e-9


def test_grasp_set_file_round_trip(tmp_path, grasp_set):
    path = grasp_set.save(tmp_path / "gs.json")
    loaded = GraspSet.load(path)
    assert loaded.names == grasp_set.names
    x = np.array([0.05, -0.02, 0.03])
    for name in grasp_set.names:
        a, b = grasp_set[name].cds, loaded[name].cds
        np.testing.assert_array_equal(a.master.velocity_one(x), b.master.velocity_one(x))
        np.testing.assert_array_equal(a.infer(x)[0], b.infer(x)[0])
    assert loaded.alpha_beta.predict(0.2) == grasp_set.alpha_beta.predict(0.2)


def test_the_inference_is_asked_no_farther_out_than_the_demonstrations_went(tmp_path, grasp_set):
    import dataclasses
    import json

    cds = grasp_set["pinch"].cds
    assert 0.15 < cds.psi_max < 0.5  # the reach starts about 0.25 m from the target
    edge = cds.infer(np.array([cds.psi_max, 0.0, 0.0]))
    for far in (1.0, 10.0):  # an object a metre away closes no finger past what the farthest demonstration did
        for got, expected in zip(cds.infer(np.array([0.0, far, 0.0])), edge, strict=True):
            np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    unbounded = dataclasses.replace(cds, psi_max=float("inf"))
    assert not np.allclose(unbounded.infer(np.array([1.0, 0.0, 0.0]))[0], edge[0], atol=1e-3)
    with pytest.raises(ParameterError, match="psi_max must be a positive number"):
        dataclasses.replace(cds, psi_max=-0.1)
    # Kept in the file; a file without it (from before the bound) loads unbounded.
    data = json.loads(grasp_set.save(tmp_path / "gs.json").read_text())
    assert data["grasps"]["pinch"]["psi_max"] == cds.psi_max
    del data["grasps"]["pinch"]["psi_max"]
    assert GraspSet.from_dict(data)["pinch"].cds.psi_max == float("inf")
    data["grasps"]["pinch"]["psi_max"] = "far"
    with pytest.raises(ModelFormatError, match="grasp 'pinch'.*psi_max must be a positive number"):
        GraspSet.from_dict(data)


def test_unknown_grasp_and_bad_files(tmp_path, grasp_set):
    with pytest.raises(
        ParameterError, match=r"unknown grasp 'lateral'; this grasp set has \['power_palm_down', 'pinch'\]"
    ):
        CDSController(grasp_set, "lateral")
    ctrl = CDSController(grasp_set, "pinch")
    with pytest.raises(ParameterError, match="call reset"):
        ctrl.tick()
    data = grasp_set.to_dict()
    data["version"] = 7
    with pytest.raises(ModelFormatError, match="unsupported version 7"):
        GraspSet.from_dict(data)


def _cds_made_trial(grasp_set, tr, alpha, beta):
    """A perturbed 'demonstration' made by the CDS itself, at known alpha and beta after the onset."""
    import dataclasses

    dt = float(np.mean(np.diff(tr.t)))
    ctrl = CDSController(grasp_set, "power_palm_down", dt=dt, alpha=1.0, beta=1.0, explicit_step=False)
    ctrl.reset(*start_of(tr))
    i0 = tr.onset_index
    hands, fingers = [], []
    for i in range(len(tr.t)):
        if i == i0:
            ctrl.set_target(tr.target_pos[i0])
            ctrl.params = dataclasses.replace(ctrl.params, alpha=alpha, beta=beta)
        hand, R, q = ctrl.physical()
        hands.append(hand)
        fingers.append(q)
        ctrl.tick()
    return dataclasses.replace(tr, hand_pos=np.array(hands), fingers=np.array(fingers))


def test_a_trial_made_by_the_cds_itself_gives_back_its_gain_product(grasp_set, trials):
    """The fit recovers c = alpha beta of a trial made at known gains (the recovery study: cds bench alphabeta)."""
    g = grasp_set["power_palm_down"]
    tr = next(t for t in trials if t.perturbed and t.grasp == "power_palm_down")
    fit = fit_trial_alpha_beta(g, _cds_made_trial(grasp_set, tr, 2.0, 0.5))
    assert fit["rms_error"] < 0.02
    assert fit["gain"] == pytest.approx(1.0, rel=0.3)
    assert fit["alpha"] * fit["beta"] == pytest.approx(fit["gain"])


def test_a_linear_slave_identifies_the_gain_and_not_beta():
    """Where f_s(beta z) = beta f_s(z), the fit cost is a function of alpha beta alone: beta is not identified."""
    from cds_service.cds.alpha_beta import ReactionData, cost_profile, fit_reaction
    from cds_service.cds.model import Slave
    from cds_service.learning.gmm import GaussianMixture
    from cds_service.learning.seds import StableDS
    from cds_service.learning.serialization import LabeledGMM

    d = 2
    A = np.array([[[-4.0, 1.0], [-1.0, -3.0]]])
    ds = StableDS(np.ones(1), np.zeros((1, d)), np.eye(d)[None], A, np.zeros(d), 0.01 * np.eye(d)[None])
    inference = LabeledGMM(GaussianMixture(np.ones(1), np.zeros((1, d + 1)), np.eye(d + 1)[None]), [0], [1, 2])
    slave = Slave("fingers", inference, ds)
    dt, n = 0.01, 50
    tildes = np.tile([-1.0, 0.5], (n, 1))  # the inferred posture jumped: the slave follows it
    x, rec = np.zeros(d), [np.zeros(d)]
    for tilde in tildes:
        x, _ = slave.increment(x, tilde, 1.5, 0.8, dt)  # c = 1.2
        rec.append(x)
    data = ReactionData(slave, dt, 1, tildes, np.array(rec), 0.5 / (dt * slave.lipschitz))
    grid = np.log([0.5, 1.0, 2.0])
    C = cost_profile(data, grid, grid)
    assert C[2, 0] == pytest.approx(C[0, 2], abs=1e-20)  # alpha beta = 1 both ways
    assert C[0, 0] > 1e-4 and C[1, 1] > 1e-4  # c = 0.25 and 1: both wrong
    fit = fit_reaction(data)
    assert not fit["beta_identified"] and fit["beta"] == 1.0
    assert fit["gain"] == pytest.approx(1.2, rel=0.01) and fit["rms_error"] < 1e-4
    assert data.beta_effect(1.2) < 1e-12  # beta's own effect: none on a linear slave


def _bending_slave():
    """A 1-D finger slave whose gain is -1 near its attractor and -12 from about 0.5 on."""
    from cds_service.cds.model import Slave
    from cds_service.learning.gmm import GaussianMixture
    from cds_service.learning.seds import StableDS
    from cds_service.learning.serialization import LabeledGMM

    ds = StableDS(
        np.array([0.5, 0.5]), np.array([[0.0], [0.8]]), np.array([[[0.02]], [[0.02]]]),
        np.array([[[-1.0]], [[-12.0]]]), np.zeros(1), 0.01 * np.ones((2, 1, 1)),
    )  # fmt: skip
    inference = LabeledGMM(GaussianMixture(np.ones(1), np.zeros((1, 2)), np.eye(2)[None]), [0], [1])
    return Slave("fingers", inference, ds)


def test_where_the_slave_bends_beta_has_its_own_effect_and_is_identified():
    from cds_service.cds.alpha_beta import ReactionData, fit_reaction

    slave = _bending_slave()
    dt, n = 0.01, 50
    tildes = np.full((n, 1), -0.6)  # the inferred posture jumped open: the error reaches the bend
    x, rec = np.zeros(1), [np.zeros(1)]
    for tilde in tildes:
        # c = 0.3, beta = 1.5: a smaller beta needs up to 12 times the gain, still an explicit step
        x, _ = slave.increment(x, tilde, 0.2, 1.5, dt)
        rec.append(x)
    data = ReactionData(slave, dt, 1, tildes, np.array(rec), 0.5 / (dt * slave.lipschitz))
    assert data.beta_effect(0.3) > 0.02  # beta 0.3 against 1.6 at the same c: reactions apart
    fit = fit_reaction(data)
    assert fit["beta_identified"] and fit["beta"] == pytest.approx(1.5, rel=0.1)
    assert fit["gain"] == pytest.approx(0.3, rel=0.05)


def test_beta_relation_only_where_most_trials_identify_beta():
    """A line through the few trials that identify beta would select them on the outcome."""
    from cds_service.cds.alpha_beta import BETA_IDENTIFIED_SHARE, fit_relations

    def rows(identified):
        return [
            {"mean_speed": 0.2 + 0.05 * i, "gain": 2.0 - i * 0.1, "beta": 1.5 - 0.1 * i, "alpha": 1.0,
             "beta_identified": i < identified}
            for i in range(12)
        ]  # fmt: skip

    few = int(BETA_IDENTIFIED_SHARE * 12) - 1
    assert fit_relations(rows(few))[1] is None
    gain, beta, _ = fit_relations(rows(12))
    assert beta is not None and beta.slope == pytest.approx(-2.0) and gain.slope == pytest.approx(-2.0)


def test_linear_fits_and_prediction():
    fit = LinearFit.fit([0.1, 0.2, 0.3], [3.0, 2.0, 1.0])
    assert fit.slope == pytest.approx(-10.0) and fit.r2 == pytest.approx(1.0)
    assert fit.p_value < 1e-6 and (fit.x_min, fit.x_max, fit.y_mean) == (0.1, 0.3, 2.0)
    model = AlphaBetaModel(fit, LinearFit(0.0, 2.0, 0.0, 3))  # gain c from the speed, beta = 2
    assert model.predict(0.2) == pytest.approx((1.0, 2.0))  # alpha = c / beta
    assert model.predict(5.0) == pytest.approx((0.5, 2.0))  # no extrapolation: the fitted range's edge
    steep = AlphaBetaModel(LinearFit.fit([0.1, 0.2, 0.3], [30.0, 20.0, 10.0]))  # beta not identified: 1
    assert steep.predict(0.1) == (10.0, 1.0)  # clipped to the valid range
    with pytest.raises(ParameterError, match="mean hand speed"):
        model.predict(float("nan"))
    flat = LinearFit.fit([0.2, 0.2, 0.2], [1.0, 2.0, 3.0])
    assert (flat.slope, flat.intercept, flat.r2) == (0.0, 2.0, 0.0)


def test_a_file_from_before_the_gain_parametrisation_is_refused_by_name():
    with pytest.raises(ModelFormatError, match="gain_vs_speed"):
        AlphaBetaModel.from_dict({"beta_vs_speed": vars(LinearFit(0.0, 1.0, 0.0, 3)), "alpha_vs_beta": None})
    back = AlphaBetaModel.from_dict(AlphaBetaModel(LinearFit(0.0, 2.0, 0.0, 3)).to_dict())
    assert back.predict(0.3) == (2.0, 1.0) and back.beta_vs_speed is None


def test_held_out_trials_score_thefit_relations(grasp_set):
    rep = grasp_set.alpha_beta
    assert len(rep.trials) == 6 and sum(r["held_out"] for r in rep.trials) == 2  # every third of six
    h = rep.held_out
    assert h["trials"] == 2 and 0 < h["rms_fitted"] <= h["rms_predicted"] + 1e-12
    assert all(r["samples"] == 25 for r in rep.trials)  # 0.5 s of a 50 Hz recording
    text = "\n".join(rep.describe())
    assert "fitted at 100 Hz" in text and "held out (2 trials)" in text and "c = alpha beta" in text


def test_fig5_on_the_robot_the_reopening_is_faster_with_alpha_and_larger_with_beta(grasp_set, trials):
    from cds_service.experiments.robot_figures import INDEX_PROXIMAL, kinematic_jump, sweep_top

    tr = next(t for t in trials if not t.perturbed and t.grasp == "power_palm_down")

    def reopening(alpha, beta):
        t, f = kinematic_jump(grasp_set, tr, alpha, beta)
        idx = f[:, INDEX_PROXIMAL]
        k0 = int(np.argmin(np.abs(t)))
        win = idx[k0 : k0 + 50] - idx[k0]  # 0.5 s after the jump; opening lowers the angle
        drop = -win.min()
        t_half = t[k0 + int(np.argmax(win <= -drop / 2))]
        return drop, t_half

    top = sweep_top(grasp_set)  # 4, or the explicit step's limit
    slow, fast = reopening(top / 8, 1.0), reopening(top, 1.0)
    small, large = reopening(1.0, top / 8), reopening(1.0, top)
    assert fast[0] > 0.01 and fast[1] < slow[1]  # alpha: the re-opening comes sooner
    assert large[0] > small[0] + 0.01  # beta: it is larger


def test_a_slope_the_trials_do_not_support_is_not_used_for_prediction():
    # Six trials over a narrow speed range with scattered gains, as the fits give: the least-squares
    # slope is steep (and flips sign with the scatter), so its extrapolation would decide the gains.
    speeds = [0.278, 0.296, 0.300, 0.296, 0.300, 0.278]
    betas = [10.0, 10.0, 10.0, 3.3, 10.0, 9.5]
    fit = LinearFit.fit(speeds, betas)
    assert abs(fit.slope) > 20 and fit.p_value > 0.5
    assert fit.predict(0.35) == pytest.approx(np.mean(betas))
    assert abs(fit(0.35) - np.mean(betas)) > 1.0  # what the unsupported line would have said
    # Older model files carry no p-value: their line keeps being used.
    old = LinearFit(-10.0, 5.0, 0.9, 6)
    assert old.predict(0.2) == pytest.approx(3.0)


def test_bad_targets_and_measurements_leave_the_controller_untouched(grasp_set, trials):
    ctrl = CDSController(grasp_set, "power_palm_down", dt=0.01)
    ctrl.reset(*start_of(trials[0]))
    run(ctrl, 20)
    before = ctrl.state
    with pytest.raises(ParameterError, match=r"target_pos holds NaN or inf"):
        ctrl.set_target([0.3, float("nan"), 0.0])
    with pytest.raises(ShapeError, match="target_pos must have 3 entries"):
        ctrl.set_target([0.3, 0.1])
    with pytest.raises(ParameterError, match="not a rotation"):
        ctrl.set_target([0.3, 0.1, 0.0], 2.0 * np.eye(3))
    with pytest.raises(ParameterError, match="measured_hand_pos holds NaN"):
        ctrl.tick([float("inf"), 0.0, 0.0])
    with pytest.raises(ParameterError, match="unknown grasp"):
        ctrl.set_grasp("lateral")
    assert ctrl.state is before and ctrl.grasp == "power_palm_down" and ctrl.n_perturbations == 0
    cmd = ctrl.tick()
    assert np.all(np.isfinite(cmd.hand_pos)) and np.all(np.isfinite(cmd.fingers))


def test_fingers_wait_for_an_object_that_is_not_at_the_target_yet(grasp_set, trials):
    tr = trials[0]
    ctrl = CDSController(grasp_set, "power_palm_down", dt=0.01)
    ctrl.reset(*start_of(tr))
    target = tr.target_pos[0]
    above = target + [0.0, 0.0, 0.25]
    ctrl.set_target(target, object_pos=above)  # the same target: only the object is new
    assert ctrl.n_perturbations == 0
    cmd = run(ctrl, 600)
    assert np.linalg.norm(cmd.hand_pos - target) < 3e-3  # the hand waits at the interception point
    final = grasp_set["power_palm_down"].final_fingers
    waiting = np.abs(cmd.fingers - final).max()
    assert waiting > 0.3  # far from the grasp posture: the object is 25 cm away
    ctrl.set_target(target, object_pos=target)  # the object arrives
    cmd = run(ctrl, 600)
    assert np.abs(cmd.fingers - final).max() < 0.02 and ctrl.n_perturbations == 0


def test_a_ticks_physical_state_is_its_own_and_is_what_a_perturbation_starts_from(grasp_set, trials):
    import copy

    tr = trials[0]
    ctrl = CDSController(grasp_set, "power_palm_down", dt=0.01)
    ctrl.reset(*start_of(tr))
    cmd = run(ctrl, 30)
    scribbled = cmd.hand_pos.copy()
    scribbled[0] += 1.0  # what a caller does with its command is its own business
    np.testing.assert_array_equal(ctrl.physical()[0], cmd.hand_pos)
    twin = copy.copy(ctrl)  # the copy the service keeps to recompute a tick: independent from here on
    ctrl.set_target(tr.target_pos[0] + [0.0, 0.1, 0.0])
    hand, _, fingers = ctrl.physical()
    np.testing.assert_allclose(hand, cmd.hand_pos, atol=1e-12)  # re-expressed in the new target's frame, not moved
    np.testing.assert_allclose(fingers, cmd.fingers, atol=1e-12)
    assert twin.n_perturbations == 0 and ctrl.n_perturbations == 1
    np.testing.assert_array_equal(twin.physical()[0], cmd.hand_pos)


def test_a_perturbation_keeps_the_slave_step_explicit_unless_told_otherwise(grasp_set, trials):
    tr = trials[0]
    big = AlphaBetaModel(LinearFit(0.0, 6.9 * 6.2, 0.0, 6), LinearFit(0.0, 6.2, 0.0, 6))  # alpha 6.9, beta 6.2
    gs = GraspSet(grasp_set.grasps, big, grasp_set.report)
    for explicit_step in (True, False):
        ctrl = CDSController(gs, "power_palm_down", dt=0.01, explicit_step=explicit_step)
        ctrl.reset(*start_of(tr))
        run(ctrl, 50)
        ctrl.set_target(tr.target_pos[0] + [0.0, 0.1, 0.0])
        cmd = ctrl.tick()
        assert ctrl.explicit is explicit_step
        if explicit_step:
            assert cmd.beta == 6.2 and cmd.alpha < 6.9  # the speed gave way, the amplitude stayed
        else:
            assert (cmd.alpha, cmd.beta) == (6.9, 6.2)
        final = run(ctrl, 800)
        assert np.abs(final.fingers - gs["power_palm_down"].final_fingers).max() < 0.02


def test_the_robot_figures_are_written(grasp_set, trials, tmp_path):
    from cds_service.experiments.robot_figures import write_robot_figures

    paths = write_robot_figures(grasp_set, trials, tmp_path)
    names = sorted(p.name for p in paths)
    assert names == ["alpha_beta_profile.png", "fig5_robot.png", "fig8_robot.png", "fig9_robot.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)


def test_a_hand_past_a_half_turn_from_the_goal_turns_the_way_the_demonstrations_turned(small_grasp_set):
    """Near a half turn a rotation has two rotation vectors; the chart nearer the inference is taken.

    The palm-up demonstrations turn the palm about the forearm (-x), 2.5-2.9 rad. A hand a little
    past the half turn that way is, by the principal logarithm, a little short of it the other
    way (+x): started there, the coupling would pull the slave across the sphere towards the
    demonstrations' side, a commanded orientation that jumps by nearly pi.
    """
    from cds_service.cds.rotations import exp_so3

    model = small_grasp_set["power_palm_up"]
    R_goal = model.goal_rotation(np.eye(3))
    target = np.zeros(3)
    hand = np.array([0.12, 0.10, 0.12])  # where the catch demonstrations start from, about
    fingers = model.final_fingers + 0.5
    for angle, sign in ((np.pi + 0.15, -1.0), (np.pi - 0.15, -1.0), (1.0, -1.0), (1.0, 1.0)):
        R_hand = R_goal @ exp_so3(sign * angle * np.array([1.0, 0.0, 0.0]))
        xi_m, (xi_f, xi_o) = model.to_goal(hand, R_hand, fingers, target, np.eye(3))
        np.testing.assert_allclose(exp_so3(xi_o), R_goal.T @ R_hand, atol=1e-9)  # the same rotation
        if angle > np.pi / 2:  # about -x, as demonstrated, even past the half turn (norm > pi)
            assert xi_o[0] < 0 and np.linalg.norm(xi_o) == pytest.approx(angle)
        else:  # far from a half turn there is one sensible chart: the principal one
            assert np.sign(xi_o[0]) == sign and np.linalg.norm(xi_o) == pytest.approx(angle)
    np.testing.assert_allclose(xi_m, hand - target)


def test_a_finger_margin_of_its_own_makes_only_the_finger_slave_faster():
    """``finger_stability_margin`` (a profile's ``[learning]``): the finger slave contracts faster, the rest as before."""
    from cds_service.kinematics.profile import load_profile

    panda = load_profile("panda")
    trs = [generate_trial("pinch", random_state=100 + i, name=f"u{i}", profile=panda) for i in range(6)]
    base, fast = (
        learn_grasp_set(trs, fit_alpha_beta=False, finger_stability_margin=m)["pinch"].cds for m in (None, 6.0)
    )

    def rate(ds):  # the slowest contraction of any component: -max eigenvalue of (A + A^T) / 2
        return -np.linalg.eigvalsh((ds.A + np.swapaxes(ds.A, 1, 2)) / 2).max()

    assert rate(fast.slave("fingers").dynamics) > 3.0 * rate(base.slave("fingers").dynamics)
    np.testing.assert_array_equal(fast.master.A, base.master.A)
    np.testing.assert_array_equal(fast.slave("orientation").dynamics.A, base.slave("orientation").dynamics.A)
    from cds_service.cds.learn import learn_cds

    with pytest.raises(ShapeError, match="slave_margins names no slave of this model: \\['thumb'\\]"):
        learn_cds([trs[0].t], [trs[0].hand_pos], {"fingers": [trs[0].fingers]}, slave_margins={"thumb": 2.0})


def test_where_beta_is_not_identified_the_gain_is_the_best_at_beta_one():
    """beta = 1 is what runs then, so the gain is fitted there, to well past the figures' precision."""
    from cds_service.cds.alpha_beta import ReactionData, fit_reaction

    slave = _bending_slave()
    dt, n = 0.01, 50
    tildes = np.full((n, 1), -0.08)  # a small jump: the error stays where the slave is nearly linear
    x, rec = np.zeros(1), [np.zeros(1)]
    for tilde in tildes:
        x, _ = slave.increment(x, tilde, 1.0, 0.7, dt)
        rec.append(x)
    data = ReactionData(slave, dt, 1, tildes, np.array(rec), 0.5 / (dt * slave.lipschitz))
    fit = fit_reaction(data)
    assert not fit["beta_identified"] and fit["beta"] == 1.0 and fit["alpha"] == fit["gain"]
    at_fit = data.cost(fit["gain"], 1.0)
    assert fit["rms_error"] == pytest.approx(at_fit**0.5, rel=1e-12)
    for factor in (1 - 1e-4, 1 + 1e-4):
        assert data.cost(fit["gain"] * factor, 1.0) >= at_fit
