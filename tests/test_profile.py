"""Robot profiles: the shipped ones read, the iCub's hand map is the documented coupling, bad ones are refused by key."""

import numpy as np
import pytest

from cds_service.errors import DataError, ShapeError
from cds_service.kinematics.profile import ProfileError, load_profile, shipped_profiles
from cds_service.kinematics.robot_model import load_description

ICUB = load_profile("icub")


def test_the_shipped_profiles_read_and_name_their_robots():
    shipped = shipped_profiles()
    assert {"icub", "panda"} <= set(shipped)
    for name, path in shipped.items():
        prof = load_profile(path)
        assert prof.name == name and prof.summary
        desc = load_description(prof)
        for arm in prof.arms.values():
            desc.index(arm.joints)  # every joint the profile names is a movable joint of its URDF
            desc.index(arm.hand.joints)
            assert all(g.open.shape == (arm.hand.n_motors,) for g in prof.grasps.values())


def test_the_icub_hand_map_is_the_documented_coupling():
    """icub-tech-iit's hand: spread a/3 about 20 deg, distal tendons over two joints, the pinky over six."""
    hand = ICUB.arm("r").hand
    assert hand.n_motors == 9 and len(hand.joints) == 20
    m = np.deg2rad([30, 40, 50, 60, 70, 80, 20, 100, 90])
    q = {j.partition("_")[2]: v for j, v in zip(hand.joints, np.rad2deg(hand.to_joints(m)), strict=True)}
    assert q["index_0"] == pytest.approx(-(20 - 30 / 3))
    assert q["ring_0"] == pytest.approx(20 - 30 / 3) and q["little_0"] == pytest.approx(20 - 30 / 3)
    assert q["middle_0"] == 0.0
    assert q["thumb_0"] == pytest.approx(40) and q["thumb_1"] == pytest.approx(50)
    assert q["thumb_2"] == q["thumb_3"] == pytest.approx(30)
    assert q["index_1"] == pytest.approx(70) and q["index_2"] == q["index_3"] == pytest.approx(40)
    assert q["middle_1"] == pytest.approx(20) and q["middle_2"] == q["middle_3"] == pytest.approx(50)
    for f in ("ring", "little"):
        for i in (1, 2, 3):
            assert q[f"{f}_{i}"] == pytest.approx(30)
    assert ICUB.arm("r").reopen_motor == hand.motors.index("index_proximal")


def test_a_hand_map_round_trips_and_refuses_bad_input(rng):
    for prof in (ICUB, load_profile("panda")):
        hand = prof.arm().hand
        m = rng.uniform(hand.ranges[:, 0], hand.ranges[:, 1], size=(50, hand.n_motors))
        q = hand.to_joints(m)
        np.testing.assert_allclose(hand.to_motors(q), m, atol=1e-12)
        ranges = hand.joint_ranges
        assert np.all(q >= ranges[:, 0] - 1e-12) and np.all(q <= ranges[:, 1] + 1e-12)
    hand = ICUB.arm().hand
    with pytest.raises(ShapeError, match="motors must have 9 entries"):
        hand.to_joints(np.zeros(8))
    with pytest.raises(DataError, match="joints holds NaN"):
        hand.to_motors(np.full(20, np.nan))


def test_the_so101_is_a_five_joint_arm_with_a_jaw_gripper_and_its_own_scenario_scale():
    prof = load_profile("so101")
    arm = prof.arm()
    assert len(arm.joints) == 5 and arm.hand.motors == ("gripper",)
    # It cannot turn its gripper about the closing direction (its frame's x): the IK leaves that turn free.
    assert arm.orientation_axes == "yz"
    # A fixed jaw and a moving one: the power measure is their distance, as the pinch's.
    assert arm.aperture.power == ("fixed", "moving") == arm.aperture.pinch
    assert prof.scene.demo_scale == 0.6 and prof.scene.scenarios["target_jump"]["jump_m"] == (0.06, 0.07)
    assert ICUB.scene.demo_scale == 1.0 and ICUB.scene.scenarios == {} and ICUB.arm().orientation_axes == "xyz"


def test_a_two_tip_power_measure_is_their_distance_and_a_one_tip_one_twice_its_distance_from_the_axis():
    aperture = load_profile("so101").arm().aperture
    poses = {
        "gripper_frame_link": ([0.0, 0.0, 0.0], np.eye(3)),
        "moving_jaw_so101_v1_link": ([0.0, 0.0, 0.0], np.eye(3)),
    }
    a = aperture.measure("power", poses.__getitem__)
    tips = [np.asarray(off) for _, off in (aperture.tips["fixed"], aperture.tips["moving"])]
    assert a == pytest.approx(np.linalg.norm(tips[0] - tips[1])) == aperture.measure("pinch", poses.__getitem__)
    panda = load_profile("panda").arm().aperture  # one tip: twice its distance from the power frame's y axis
    link = panda.tips[panda.power][0]
    at = {link: ([0.0, 0.0, 0.0], np.eye(3))}
    frame = (np.asarray(panda.tips[panda.power][1]) + [0.01, 0.0, 0.0], np.eye(3))
    assert panda.measure("power", at.__getitem__, frame) == pytest.approx(0.02)


def test_the_panda_gripper_is_one_motor_on_two_fingers():
    arm = load_profile("panda").arm()
    np.testing.assert_allclose(arm.hand.to_joints([0.06]), [0.03, 0.03])
    assert arm.reopen_sign == -1.0  # its finger joint shrinks as the gripper closes


def _write(tmp_path, text: str):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


def _icub_text() -> str:
    return ICUB.path.read_text()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("[urdf]\npackage", "[urdf]\nfile"), r"urdf.file: no URDF at .*icub_cds.urdf"),
        (('held_link = "r_hand"', ""), r"arms.r.held_link: missing"),
        (('closes = "up",', 'closes = "sideways",'), r"arms.r.reopen.closes: must be 'up' or 'down'"),
        (("jump_sign = -1", "jump_sign = 2"), r"scene.jump_sign: must be 1 or -1, got 2"),
        (
            ("{ thumb_oppose = 1.0 }", "{ thumb_opose = 1.0 }"),
            r"arms.r.hand.joints\[0\].motors.thumb_opose: unknown motor",
        ),
        (('power = "index"', 'power = "pinky"'), r"arms.r.aperture.power: unknown fingertip 'pinky'"),
        (("at_least = 0.05 }", "at_least = -0.05 }"), r"arms.r.reopen.at_least: must be > 0"),
        (("jump_sign = -1", "jump_sign = -1\nfloor_z = 0.0"), r"scene.floor_z: must lie below the table top"),
        (
            ("jump_direction = [1.0, 0.0]", "jump_direction = [1.0, 1.0]"),
            r"scene.jump_direction: must be of unit length, got \[1, 1\]",
        ),
        (("[urdf]\n", "[learning]\nfinger_margin = 3.0\n\n[urdf]\n"), r"learning.finger_margin: unknown key"),
        (("[urdf]\n", "[learning]\nfinger_stability_margin = 0\n\n[urdf]\n"), r"finger_stability_margin: must lie in"),
        (('power = "index"', 'power = ["index"]'), r"arms.r.aperture.power: must name one fingertip, or two"),
        (('held_link = "r_hand"', 'held_link = "r_hand"\norientation_axes = "xw"'), r"orientation_axes: must name"),
        (("jump_sign = -1", "jump_sign = -1\ndemo_scale = 0"), r"scene.demo_scale: must be > 0"),
        (
            ("jump_sign = -1", "jump_sign = -1\nscenarios.catch = { onset_m = 0.1 }"),
            r"scene.scenarios.catch: unknown scenario 'catch'",
        ),
        (
            ("jump_sign = -1", "jump_sign = -1\nscenarios.reach = { onset_m = [0.1, 0.2, 0.3] }"),
            r"scene.scenarios.reach.onset_m: ",
        ),
    ],
)
def test_a_bad_profile_is_refused_naming_the_file_and_the_key(tmp_path, edit, message):
    old, new = edit
    text = _icub_text()
    assert old in text
    path = _write(tmp_path, text.replace(old, new, 1))
    with pytest.raises(ProfileError, match=message) as err:
        load_profile(path)
    assert str(path) in str(err.value)


def test_a_profile_naming_what_its_urdf_lacks_is_refused(tmp_path):
    text = _icub_text().replace("[urdf]\npackage", "[urdf]\nfile").replace('"icub_cds.urdf"', f'"{ICUB.urdf}"')
    path = _write(tmp_path, text.replace('pinch = "r_pinch"', 'pinch = "r_nose"', 1))
    with pytest.raises(Exception, match=r"arms.r.frames.pinch: .* has no link 'r_nose'"):
        load_description(path)
    with pytest.raises(ProfileError, match=r"no robot profile 'nao': not a file, nor a shipped profile \[.*'icub'"):
        load_profile("nao")
    with pytest.raises(ProfileError, match="not valid TOML"):
        load_profile(_write(tmp_path, "name = "))


def test_a_profile_replaces_placeholder_velocity_limits(tmp_path):
    text = (
        load_profile("panda").path.read_text().replace("[home]", "[velocity_limits]\npanda_joint7 = 1.0\n\n[home]", 1)
    )
    path = _write(tmp_path, text)
    desc, stock = load_description(path), load_description("panda")
    i = desc.index(["panda_joint7"])[0]
    assert desc.velocity[i] == 1.0 and stock.velocity[i] == pytest.approx(2.61)
    assert np.array_equal(np.delete(desc.velocity, i), np.delete(stock.velocity, i))
    with pytest.raises(Exception, match=r"velocity_limits: .* has no movable joints \['panda_joint9'\]"):
        load_description(_write(tmp_path, text.replace("panda_joint7 = 1.0", "panda_joint9 = 1.0")))
