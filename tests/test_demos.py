import numpy as np
import pytest

from cds_service.demos import DEFAULT_GRASPS, DemonstrationError, load_demonstrations, load_trial, save_trial
from cds_service.demos.generator import generate_demonstrations, generate_trial


def test_generated_trials_load_and_are_marked_synthetic(tmp_path):
    paths = generate_demonstrations(tmp_path, n_unperturbed=2, n_perturbed=1, random_state=3)
    trials = load_demonstrations(tmp_path)
    assert len(trials) == len(paths) == 3 * len(DEFAULT_GRASPS)
    assert all(t.synthetic for t in trials)
    assert {t.grasp for t in trials} == set(DEFAULT_GRASPS)
    assert (tmp_path / "session.json").read_text().count('"synthetic": true') == 1
    assert all(np.allclose(np.diff(t.t), 0.02) for t in trials)  # 50 Hz


def test_generator_is_seeded():
    a = generate_trial("pinch", random_state=11)
    b = generate_trial("pinch", random_state=11)
    np.testing.assert_array_equal(a.fingers, b.fingers)


def test_a_profiles_demo_scale_scales_the_reach_and_the_jump_not_the_timing():
    a = generate_trial("power_palm_down", perturbed=True, random_state=5)  # the iCub's: a person's reach
    b = generate_trial("power_palm_down", perturbed=True, random_state=5, profile="so101")  # scaled by 0.6
    np.testing.assert_array_equal(a.t, b.t)  # a person's timing
    np.testing.assert_allclose(b.hand_pos[0] - b.target_pos[0], 0.6 * (a.hand_pos[0] - a.target_pos[0]), atol=3e-3)
    jump_a, jump_b = (np.linalg.norm(tr.target_pos[-1] - tr.target_pos[0]) for tr in (a, b))
    assert jump_b == pytest.approx(0.6 * jump_a)
    assert 0.08 <= jump_a <= 0.14


def test_reach_has_a_bell_shaped_speed_profile_and_ends_on_target():
    tr = generate_trial("power_palm_down", random_state=1)
    speed = np.linalg.norm(np.diff(tr.hand_pos, axis=0), axis=1) / np.diff(tr.t)
    t_mid = 0.5 * (tr.t[1:] + tr.t[:-1])
    dist = np.linalg.norm(tr.hand_pos - tr.target_pos, axis=1)
    t_end = tr.t[np.argmax(dist < 0.005 * dist[0])]  # within 0.5 % of the distance
    k = int(np.argmax(speed))
    assert 0.4 < t_mid[k] / t_end < 0.65  # the speed peak sits near the middle of the movement
    smooth = np.convolve(speed, np.ones(3) / 3, mode="same")
    assert smooth[k] > 3 * smooth[2] and smooth[k] > 3 * smooth[np.argmax(tr.t >= t_end)]
    assert dist[-1] < 0.003


def test_grip_aperture_peaks_at_60_to_75_percent_and_scales_with_size():
    for seed in range(5):
        tr = generate_trial("power_palm_down", random_state=seed)
        index = tr.fingers[:, 4]  # index proximal: the smallest angle is the widest aperture
        dist = np.linalg.norm(tr.hand_pos - tr.target_pos, axis=1)
        t_end = tr.t[np.argmax(dist < 0.005 * dist[0])]  # about 0.92 of the movement time
        assert 0.55 < tr.t[np.argmin(index)] / t_end < 0.85
    # A larger object, a wider peak aperture (Marteniuk et al. 1990): the hand's widest opening, as the
    # mean over the motors of the fraction of the way from closed to open, grows with the object.
    from cds_service.demos.generator import grasp_specs

    spec = grasp_specs()["power_palm_down"]
    trs = [generate_trial("power_palm_down", random_state=seed) for seed in range(30)]
    opening = [((spec.closed - tr.fingers) / (spec.closed - spec.open)).mean(axis=1).max() for tr in trs]
    assert np.corrcoef([tr.object_size for tr in trs], opening)[0, 1] > 0.5


def test_jumps_come_in_the_closing_phase_and_the_hand_reopens_to_the_objects_peak():
    # Hoff & Arbib (1993) as the generator follows it: at the onset the hand is closing (past its
    # aperture peak); after the reaction delay it opens again to about the peak aperture it had
    # before the onset (the object's).
    for seed in range(20):
        tr = generate_trial("power_palm_down", perturbed=True, random_state=seed)
        i = tr.onset_index
        idx = tr.fingers[:, 4]  # index proximal: smaller is more open
        k_peak = int(np.argmin(idx[:i]))
        assert k_peak < i and idx[i] > idx[k_peak] + 0.02, seed  # closing at the onset
        after = idx[i:]
        assert abs(after.min() - idx[k_peak]) < 0.12, seed  # re-opened to the peak again
        assert after[-1] > after.min() + 0.5, seed  # and closed on the new target


def test_a_hand_moving_faster_at_the_jump_reopens_more_slowly():
    """The synthetic demonstrator's Fig. 9 property: the re-opening's duration grows with the hand speed."""
    from cds_service.cds.alpha_beta import mean_speed_before

    speeds, durations = [], []
    for seed in range(40):
        tr = generate_trial("power_palm_down", perturbed=True, random_state=seed)
        i = tr.onset_index
        idx = tr.fingers[:, 4].copy()
        # From the reaction (0.1 s after the onset) to the most open posture after it.
        k0 = i + int(round(0.1 / (tr.t[1] - tr.t[0])))
        k_top = k0 + int(np.argmin(idx[k0:]))
        speeds.append(mean_speed_before(tr))
        durations.append(tr.t[k_top] - tr.t[k0])
    r = np.corrcoef(speeds, durations)[0, 1]
    assert r > 0.5, r  # faster before the jump, slower re-opening (so a smaller gain c = alpha beta)


def write_bad(tmp_path, name, **changes):
    tr = generate_trial("pinch", random_state=0)
    path = save_trial(tmp_path / f"{name}.npz", tr)
    data = dict(np.load(path))
    for k, v in changes.items():
        if v is None:
            data.pop(k)
        else:
            data[k] = v
    np.savez(path, **data)
    return path


def test_loader_reports_every_problem_with_file_trial_and_field(tmp_path):
    tr = generate_trial("pinch", random_state=0)
    fingers = tr.fingers.copy()
    fingers[3, 2] = np.nan
    t = tr.t.copy()
    t[5] = t[4]
    write_bad(tmp_path, "a_nan", fingers=fingers)
    write_bad(tmp_path, "b_time", t=t)
    write_bad(tmp_path, "c_missing", hand_quat=None)
    write_bad(tmp_path, "d_shape", hand_pos=tr.hand_pos[:, :2])
    write_bad(tmp_path, "e_label", grasp=np.array("lateral"))
    with pytest.raises(DemonstrationError) as info:
        load_demonstrations(tmp_path)
    text = "\n".join(info.value.problems)
    assert len(info.value.problems) == 5
    assert "a_nan.npz: trial a_nan: fingers: 1 NaN/inf value(s), first at sample 3" in text
    assert "b_time.npz: trial b_time: t: not strictly increasing (first at sample 5)" in text
    assert "c_missing.npz: trial c_missing: hand_quat: missing field" in text
    assert "d_shape.npz: trial d_shape: hand_pos: wrong shape" in text and "expected (T, 3)" in text
    assert "e_label.npz: trial e_label: grasp: unknown grasp label 'lateral'" in text


def test_single_trial_round_trip(tmp_path):
    tr = generate_trial("power_palm_up", perturbed=True, random_state=4)
    back = load_trial(save_trial(tmp_path / "x.npz", tr))
    np.testing.assert_array_equal(back.fingers, tr.fingers)
    assert back.perturbed and back.onset_time == tr.onset_time and back.grasp == "power_palm_up"


def test_palm_up_demonstrations_start_palm_down_and_turn_over_early():
    from cds_service.cds.rotations import log_so3, quat_to_matrix
    from cds_service.demos.generator import grasp_specs

    goal = grasp_specs()["power_palm_up"].palm
    for seed in range(5):
        tr = generate_trial("power_palm_up", random_state=seed)
        angle = [np.linalg.norm(log_so3(goal.T @ R)) for R in quat_to_matrix(tr.hand_quat)]
        assert 2.4 < angle[0] < 3.0  # palm down, about the forearm
        dist = np.linalg.norm(tr.hand_pos - tr.target_pos, axis=1)
        t_end = tr.t[np.argmax(dist < 0.005 * dist[0])]
        assert angle[int(np.searchsorted(tr.t, 0.85 * t_end))] < 0.1  # turned over well before the hand arrives
        assert angle[-1] < 0.05
