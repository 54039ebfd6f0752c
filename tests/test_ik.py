import numpy as np
import pytest

pytest.importorskip("placo")

from cds_service.bench.ik import reachable_targets  # noqa: E402
from cds_service.errors import CDSError, ParameterError, ShapeError  # noqa: E402
from cds_service.kinematics.goal import HandGoal  # noqa: E402
from cds_service.kinematics.ik import IKSettings, WholeBodyIK  # noqa: E402
from cds_service.kinematics.profile import ProfileError, load_profile  # noqa: E402

TOL = 1e-9
ICUB = load_profile("icub")
#: The right shoulder's tendon constraints as the profile gives them: G q <= h.
TENDONS = ICUB.arm("r").constraints[0]


@pytest.fixture(scope="module")
def ik():
    return WholeBodyIK(IKSettings(dt=0.005))


def _check_command(ik, q_prev, q):
    d = ik.description
    assert np.all(np.isfinite(q))
    assert np.all(q >= d.lower - TOL) and np.all(q <= d.upper + TOL)
    assert np.all(np.abs(q - q_prev) <= d.velocity * ik.settings.dt + TOL)


def _tracked(ik, p, R, ticks=600):
    """``ticks`` steps of ``ik`` (either IK) from its home towards the palm pose (p, R), each command checked."""
    ik.reset(ik.nominal)
    for _ in range(ticks):
        q_prev = ik.q
        q, status = ik.tick(p, R, frame=ik.frame_name("palm"))
        _check_command(ik, q_prev, q)
    return status


def test_reachable_targets_are_tracked_to_a_millimetre(ik):
    for p, R in reachable_targets(ik, 5, random_state=3):
        status = _tracked(ik, p, R)
        assert status.ok and status.message == ""
        assert status.position_error <= 1e-3
        assert status.orientation_error <= 0.02


def test_random_targets_reachable_or_not_from_starts_at_the_limits(ik):
    d = ik.description
    rng = np.random.default_rng(0)
    shoulder = d.index(TENDONS.joints)
    for trial in range(12):
        start = np.where(rng.uniform(size=d.n_joints) < 0.5, d.lower, d.upper)
        ik.reset(start)
        centre = np.array([-0.25, 0.15, 0.05])
        target = centre + rng.normal(size=3) * (0.15 if trial % 2 else 1.5)  # odd: near; even: mostly out of reach
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        R *= np.sign(np.linalg.det(R))
        violation = np.maximum(0.0, TENDONS.G @ ik.q[shoulder] - TENDONS.h)
        for _ in range(150):
            q_prev = ik.q
            q, status = ik.tick(target, R)
            _check_command(ik, q_prev, q)
            assert status.ok and np.isfinite(status.position_error) and status.position_error >= 0
            # Shoulder tendon constraints: a start that breaks them (box limits allow it) recovers
            # row by row, and a satisfied row stays satisfied.
            now = np.maximum(0.0, TENDONS.G @ q[shoulder] - TENDONS.h)
            assert np.all(now <= np.maximum(0.0, violation - 0.9 * ik.constraint_recovery(TENDONS.name)) + 1e-6)
            violation = now
        palm, _ = ik.frame_pose(ik.frame_name("palm"))
        assert status.position_error == pytest.approx(np.linalg.norm(palm - target))


def test_unreachable_target_gives_the_closest_pose_and_reports_the_residual(ik):
    ik.reset(ik.nominal)
    far = np.array([-3.0, 0.5, 0.2])
    for _ in range(800):
        _, status = ik.tick(far)
    assert status.ok
    palm, _ = ik.frame_pose(ik.frame_name("palm"))
    # The arm is stretched towards the target: the residual is the distance minus the reach.
    assert status.position_error == pytest.approx(np.linalg.norm(palm - far))
    assert 2.0 < status.position_error < 3.0
    before = status.position_error
    for _ in range(50):
        _, status = ik.tick(far)
    assert status.position_error == pytest.approx(before, abs=1e-4)


def test_the_joints_outside_the_qp_go_home_at_the_velocity_limit(ik):
    """The fingers are the caller's (the tick maps the motors); the IK drives every joint outside its QP home."""
    d = ik.description
    idx = d.index(ICUB.finger_joints)
    start = ik.nominal.copy()
    start[idx] = d.upper[idx]
    ik.reset(start)
    p, _ = ik.frame_pose(ik.frame_name("palm"))
    q, _ = ik.tick(p)
    step = d.velocity[idx] * ik.settings.dt
    assert np.all(np.abs(q[idx] - start[idx]) <= step + TOL) and np.any(q[idx] < start[idx])
    for _ in range(400):
        q, _ = ik.tick(p)
    np.testing.assert_allclose(q[idx], ik.nominal[idx], atol=1e-9)


def test_measured_state_reset_is_used_as_the_start(ik):
    q = ik.nominal.copy()
    q[ik.description.index(["r_elbow"])] = 1.4
    ik.reset(q)
    np.testing.assert_allclose(ik.q, q)
    p, _ = ik.frame_pose(ik.frame_name("palm"))
    q1, status = ik.tick(p)
    assert status.position_error < 1e-4
    assert np.abs(q1 - q).max() <= ik.description.velocity.max() * ik.settings.dt + TOL


def test_bad_targets_hold_the_command_and_say_why(ik):
    ik.reset(ik.nominal)
    held = ik.q
    for args, reason in (
        (([np.nan, 0, 0],), "position hold NaN"),
        (([0.0, 0.0],), "target rejected"),
        (([0, 0, 0], np.full((3, 3), np.inf)), "rotation hold NaN"),
    ):
        q, status = ik.tick(*args)
        assert not status.ok and reason in status.message
        np.testing.assert_array_equal(q, held)
    q, status = ik.tick([0, 0, 0], frame="elbow")
    assert not status.ok and "unknown frame 'elbow'" in status.message
    with pytest.raises(ShapeError, match=r"shape \(60,\)"):
        ik.reset(np.zeros(3))
    with pytest.raises(ParameterError, match="NaN"):
        ik.reset(np.full(ik.description.n_joints, np.nan))


def test_settings_are_validated():
    with pytest.raises(ParameterError, match="dt must be a positive"):
        IKSettings(dt=0.0)
    with pytest.raises(ParameterError, match="side must be"):
        IKSettings(side=3)  # type: ignore[arg-type]
    with pytest.raises(ProfileError, match=r"icub.toml: robot 'icub' has no arm 'x'; its arms: \['r', 'l'\]"):
        WholeBodyIK(IKSettings(side="x"))
    with pytest.raises(ParameterError, match="orientation_weight"):
        IKSettings(orientation_weight=-1.0)


def test_the_other_frames_can_be_controlled(ik):
    for kind in ("power", "pinch"):
        ik.reset(ik.nominal)
        p, _ = ik.frame_pose(ik.frame_name(kind))
        target = p + np.array([-0.05, -0.03, 0.05])
        for _ in range(300):
            _, status = ik.tick(target, frame=kind)
        assert status.frame == ik.frame_name(kind)
        assert status.position_error < 1e-3


def test_a_status_read_late_still_measures_its_own_command():
    """The errors are measured on first access; a status read after the next reset must not see the new state."""
    ik, twin = WholeBodyIK(IKSettings(dt=0.005)), WholeBodyIK(IKSettings(dt=0.005))
    p, R = ik.frame_pose(ik.frame_name("power"))
    target = p + np.array([0.03, -0.02, 0.01])
    late = None
    for _ in range(6):
        _, late = ik.tick(target, R, "power")
        _, now = twin.tick(target, R, "power")
        expected = (now.position_error, now.orientation_error)  # read at once
    ik.reset(ik.nominal)  # what the loop does at the next tick's start
    assert (late.position_error, late.orientation_error) == pytest.approx(expected, abs=1e-12)
    assert expected[0] > 1e-4  # a step short of the target: the check compares something
    # and the late read left the robot where the reset put it
    np.testing.assert_allclose(ik.frame_pose(ik.frame_name("power"))[0], p, atol=1e-12)


def test_the_ik_loads_the_one_arm_chain_whose_hand_frames_match_the_whole_robot():
    from cds_service.kinematics.ik import load_placo_robot
    from cds_service.kinematics.robot_model import chain_urdf_text, load_description

    d = load_description()
    full = load_placo_robot(description=d)
    for side in ("r", "l"):
        frames = list(ICUB.arm(side).frames.values())
        chain = load_placo_robot(description=d, frames=frames)
        assert set(chain.joint_names()) == set(ICUB.arm(side).joints)  # no fingers, neck, other arm
        rng = np.random.default_rng(1)
        for _ in range(20):  # random postures of every joint: the frames agree to rounding
            q = rng.uniform(d.lower, d.upper)
            for robot in (full, chain):
                for name, value in zip(d.joint_names, q, strict=True):
                    if name in robot.joint_names():
                        robot.set_joint(name, float(value))
                robot.update_kinematics()
            for f in frames:
                np.testing.assert_allclose(chain.get_T_world_frame(f), full.get_T_world_frame(f), atol=1e-12)
    with pytest.raises(CDSError, match="has no link 'r_nose'"):
        chain_urdf_text(["r_nose"])


def test_the_dls_ik_tracks_reachable_targets_within_the_limits(ik):
    from cds_service.kinematics.dls import DLSIK

    dls = DLSIK(ik.settings)
    for p, R in reachable_targets(ik, 3, random_state=5):
        status = _tracked(dls, p, R)
        assert status.ok and status.position_error <= 1e-3
    # the loop's shape: solve is one step from the given start, pose its forward kinematics
    q, status = dls.solve(dls.nominal, HandGoal("power", p, R))
    assert np.allclose(dls.pose(q, "power")[0], dls.frame_pose(dls.frame_name("power"))[0])
    _, bad = dls.tick([np.nan, 0, 0])
    assert not bad.ok and "NaN" in bad.message


def test_an_arm_that_cannot_take_every_orientation_is_turned_only_about_the_axes_its_profile_names():
    """The SO-101 (5 joints) cannot turn its gripper about the closing direction (its frame's x): the IK leaves it."""
    import dataclasses

    from cds_service.cds.rotations import exp_so3

    so101 = load_profile("so101")
    every = dataclasses.replace(so101, arms={"arm": dataclasses.replace(so101.arm(), orientation_axes="xyz")})
    results = {}
    for name, prof in (("yz", so101), ("xyz", every)):
        ik = WholeBodyIK(IKSettings(dt=0.01, side="arm"), profile=prof)
        p0, R0 = ik.pose(ik.nominal, ik.frame_name("power"))
        for axis in range(3):
            ik.reset(ik.nominal)
            R = R0 @ exp_so3(0.3 * np.eye(3)[axis])
            for _ in range(200):
                q, status = ik.tick(p0, R, "power")
            results[name, axis] = (q.copy(), status)
    # Asked to turn about x: with every axis the arm leaves most of the turn undone (it cannot make it) and
    # moves to get a little of it; with the profile's axes the turn is not asked for, the posture stays home.
    assert results["xyz", 0][1].orientation_error > 0.25
    assert results["yz", 0][1].orientation_error < 1e-6 and results["yz", 0][1].position_error < 1e-4
    ik = WholeBodyIK(IKSettings(dt=0.01, side="arm"), profile=so101)
    np.testing.assert_allclose(results["yz", 0][0], ik.nominal, atol=1e-3)
    # Turns about y and z, which it can make, are made either way.
    for axis in (1, 2):
        for name in ("yz", "xyz"):
            assert results[name, axis][1].orientation_error < 0.02, (name, axis)
            assert results[name, axis][1].position_error < 1e-3


def test_the_qp_plans_within_the_profiles_velocity_limits_not_the_urdfs_placeholders():
    """The SO-101's URDF says 10 rad/s; its profile 4. A QP planning at 10 had its step cut by the rate limit
    after it, and the cut step broke the rows that keep the arm out of the table (its gripper 12 mm in)."""
    ik = WholeBodyIK(IKSettings(dt=0.005), profile="so101")
    robot, d = ik._robot, ik.description
    for name in ik.arm.joints:
        assert robot.model.velocityLimit[robot.get_joint_v_offset(name)] == d.velocity[d.index([name])[0]] == 4.0
    icub = WholeBodyIK(IKSettings(dt=0.005))  # the iCub's URDF carries its own: the same figures
    for name in icub.arm.joints:
        i = icub.description.index([name])[0]
        assert icub._robot.model.velocityLimit[icub._robot.get_joint_v_offset(name)] == icub.description.velocity[i]
