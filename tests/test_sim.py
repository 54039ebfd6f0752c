"""The PyBullet client: its command checks, and short lockstep runs of every scenario over Zenoh."""

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("zenoh")


from cds_service.errors import ProtocolError  # noqa: E402
from cds_service.service.protocol import decode_json, encode_joint_command  # noqa: E402
from cds_service.sim.rig import SimRig  # noqa: E402
from cds_service.sim.scenarios import SCENARIOS, ScenarioRunner  # noqa: E402
from cds_service.sim.world import SimWorld  # noqa: E402


@pytest.fixture(scope="module")
def world():
    w = SimWorld(dt=0.01)
    yield w
    w.close()


def test_bad_commands_are_refused_and_the_robot_holds(world):
    held = world.command.copy()
    n = world.description.n_joints
    for bad, reason in (
        (np.zeros(5), "has 5 joints"),
        (np.full(n, np.nan), "NaN or inf"),
        (world.description.upper + 0.5, "outside the position limits"),
    ):
        with pytest.raises(ProtocolError, match=reason):
            world.apply_command(bad)
        np.testing.assert_array_equal(world.command, held)


def test_finger_commands_are_projected_onto_the_coupling(world):
    from cds_service.kinematics.hand_coupling import joints_to_motors, motors_to_joints
    from cds_service.kinematics.icub import finger_joints

    idx = world.description.index(finger_joints("r"))
    q = world.command.copy()
    rng = np.random.default_rng(0)
    lo, hi = world.description.lower[idx], world.description.upper[idx]
    q[idx] = lo + (hi - lo) * rng.uniform(size=idx.size)  # not in the coupling's image
    world.apply_command(q)
    np.testing.assert_allclose(world.command[idx], np.clip(motors_to_joints(joints_to_motors(q[idx])), lo, hi))


def test_position_control_tracks_a_command(world):
    q = world.command.copy()
    i = world.description.index(["r_elbow"])[0]
    q[i] += 0.2
    world.apply_command(q)
    for _ in range(100):
        world.step()
    measured, _ = world.joint_state()
    assert abs(measured[i] - q[i]) < 0.01


def test_finger_links_get_the_armature_floor_and_do_not_chatter(world):
    import pybullet as pb

    floor = world.settings.finger_armature_kgm2
    for name, j in world.links.items():
        if "_index_" in name or "_thumb_" in name:
            inertia = pb.getDynamicsInfo(world.robot, j, physicsClientId=world.client)[2]
            assert min(inertia) >= floor * (1 - 1e-9), (name, inertia)
    # Swing the torso and the right arm; the fingers are commanded to stay where they are.
    # Without the floor the light phalanges chatter at the 100 rad/s velocity cap (measured);
    # with it they stay below 20 rad/s.
    d = world.description
    world.reset_robot(world.command)
    q0 = world.command.copy()
    moving = d.index(["torso_yaw", "torso_pitch", "r_shoulder_pitch", "r_elbow"])
    fingers = np.concatenate([world._finger_idx["l"], world._finger_idx["r"]])
    worst = 0.0
    for k in range(100):
        q = q0.copy()
        q[moving] += 0.15 * np.sin(0.2 * k)
        world.apply_command(d.clip(q))
        world.step()
        worst = max(worst, float(np.abs(world.joint_state()[1][fingers]).max()))
    world.reset_robot(q0)
    assert worst < 50.0, f"finger joints chattered at {worst:.1f} rad/s"


@pytest.fixture(scope="module")
def rig(small_grasp_set):
    r = SimRig(small_grasp_set)
    yield r
    r.close()


def test_the_sim_reports_a_command_it_refuses(rig):
    c = rig.client
    sub_errors = []
    sub = c.session.declare_subscriber(c.keys.sim_errors, lambda s: sub_errors.append(s.payload.to_bytes()))
    try:
        from cds_service.service.protocol import decode_joint_command

        bad = np.full(rig.loop.desc.n_joints, 10.0)  # far outside the limits
        before = c.world.command.copy()
        assert c.apply(decode_joint_command(encode_joint_command(999, 1, c.t, bad))) is None
        np.testing.assert_array_equal(c.world.command, before)
        assert c.rejected == 1
        import time

        deadline = time.monotonic() + 2.0
        while not sub_errors and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sub_errors and "outside the position limits" in decode_json(sub_errors[0])["reason"]
    finally:
        sub.undeclare()


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_short_lockstep_run_of_each_scenario(rig, scenario):
    runner = ScenarioRunner(rig.client, coupled=True)
    res = runner.run(scenario, seed=1, record=True)
    log = res.log
    assert res.onset_s is not None, res.note
    assert len(log["t"]) > 10 and np.all(np.diff(log["t"]) > 0)
    assert np.all(np.isfinite(log["aperture"]))
    assert not res.premature_closure
    if res.success:
        assert res.lifted_m >= 0.05
    if res.converged:
        assert res.time_to_grasp_s is not None and res.time_to_grasp_s > res.onset_s
    if scenario != "falling_object":
        # Coupled, these grasp and lift (20/20 each in the last make demo). The catch does not
        # always hold (12/20 there: the closing fingers can squeeze the ball out of the palm).
        assert res.success and res.converged, res.note
    else:  # the hand went to the interception point and the ball came down into it
        d_ball = np.linalg.norm(np.array(log["hand"]) - np.array(log["object"]), axis=1)
        assert d_ball.min() < 0.02
    # The reach went on after the perturbation (which fires 8-12 cm out): the grasp frame got closer.
    d = np.linalg.norm(np.array(log["hand"]) - np.array(log["object"]), axis=1)
    assert d.min() < 0.07
