"""Robots other than the iCub, end to end through the service: the Panda, the SO-101, the G1, and a Z1 written from docs/robots.md alone."""

import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("placo")
pytest.importorskip("pybullet")
pytest.importorskip("zenoh")

from cds_service.cds.grasp_set import learn_grasp_set  # noqa: E402
from cds_service.demos.generator import generate_trial  # noqa: E402
from cds_service.experiments.rig import SimRig  # noqa: E402
from cds_service.kinematics.profile import load_profile  # noqa: E402
from cds_service.kinematics.robot_model import load_description  # noqa: E402
from cds_service.service.protocol import decode_reply  # noqa: E402
from cds_service.sim.robot_check import check_profile  # noqa: E402
from cds_service.sim.scenarios import ScenarioRunner  # noqa: E402
from cds_service.sim.world import OBJECTS  # noqa: E402

DOCS = Path(__file__).resolve().parents[1] / "docs" / "robots.md"
_SO101_JOINTS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
_G1_WAIST = ["waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint"]


def _z1_profile(folder: Path) -> Path:
    """The one TOML block of docs/robots.md, saved as the page says."""
    (block,) = re.findall(r"```toml\n(.*?)```", DOCS.read_text(), re.S)
    path = folder / "z1.toml"
    path.write_text(block)
    return path


def _grasp_set(profile, grasp: str = "power_palm_down", n: int = 6):
    """A grasp set of one grasp learned from ``n`` synthetic trials in the profile's motor space (no alpha/beta)."""
    trials = [generate_trial(grasp, random_state=100 + i, name=f"u{i}", profile=profile) for i in range(n)]
    return learn_grasp_set(trials, fit_alpha_beta=False, finger_stability_margin=profile.finger_stability_margin)


def _reach(grasp_set, profile_ref: str, seed: int = 1000, scenarios=("reach",)):
    """Coupled trials in the simulation through the service; (the first result, the service's models reply, all)."""
    rig = SimRig(grasp_set, "coupled", overrides={"robot.profile": profile_ref})
    try:
        robot_id = rig.config.service.robot_id
        models = [decode_reply(r.ok.payload.to_bytes()) for r in rig.client.session.get(f"cds/{robot_id}/query/models")]
        runner = ScenarioRunner(rig.client, "coupled")
        results = [runner.run(s, seed, record=True) for s in scenarios]
        return results[0], models[0], results
    finally:
        rig.close()


def test_a_profile_written_from_the_docs_reaches_through_the_service(tmp_path):
    path = _z1_profile(tmp_path)
    checks = check_profile(path)
    assert [c.name for c in checks if not c.ok] == [], [c.detail for c in checks if not c.ok]
    profile = load_profile(path)
    res, models, _ = _reach(_grasp_set(profile), str(path))
    assert models["robot"] == "z1" and models["finger_motors"] == ["gripper"]
    assert models["joints"] == list(load_description(profile).joint_names)
    log = res.log
    distance = np.linalg.norm(log["hand"] - log["object"], axis=1)
    assert distance[0] > 0.15 and distance.min() < 0.01  # the hand came from its start to the object
    # The coupled gripper opened on the way and closed as the hand arrived, as its demonstrations did.
    arrived = int(np.argmax(distance < 0.01))
    assert log["aperture"][:arrived].max() - log["aperture"][arrived:].min() > 0.03


def test_the_panda_grasps_through_the_service_and_its_gripper_is_driven_by_the_hand_map():
    profile = load_profile("panda")
    res, models, _ = _reach(_grasp_set(profile), "panda")
    assert models["robot"] == "panda" and models["joints"][:7] == [f"panda_joint{i}" for i in range(1, 8)]
    assert res.success, res.note
    log = res.log
    # Both fingers of the gripper move as one (the mimic row of the hand map): the aperture is their
    # distance, half open at the start (the profile's start), wider on the way, closed on the cylinder.
    assert abs(log["aperture"][0] - 0.05) < 0.003 and log["aperture"].max() > 0.06
    # Closed on the 3 cm cylinder and holding it: no wider than it, and not shut. (The pads can hold it on a
    # chord, off its axis: 19.9 mm with this small model, its commanded closure reached; 36 mm with the models
    # SEDS learned before the gating was fixed.)
    assert OBJECTS["cylinder"].size * 0.5 < log["aperture"][-1] < OBJECTS["cylinder"].size + 0.01


@pytest.mark.parametrize("robot", ["so101", "g1"])
def test_the_profile_passes_its_check(robot):
    checks = check_profile(robot)
    assert [c.name for c in checks if not c.ok] == [], [c.detail for c in checks if not c.ok]
    assert {c.name for c in checks} >= {"profile", "reach", "aperture", "body"}


def test_the_so101_closes_on_the_cylinder_through_the_service_and_its_five_joints_are_named_on_the_wire():
    profile = load_profile("so101")
    res, models, _ = _reach(_grasp_set(profile), "so101")
    assert models["robot"] == "so101" and models["joints"] == _SO101_JOINTS and models["finger_motors"] == ["gripper"]
    log = res.log
    distance = np.linalg.norm(log["hand"] - log["object"], axis=1)
    assert distance[0] > 0.1 and distance.min() < 0.015  # the hand came from its start to the cylinder
    # The jaws opened on the way and closed on the 3 cm cylinder: narrower than they opened, not shut. Whether
    # it is then lifted is the sweep's measure (sweeps/so101.toml); with this small model it is not always held.
    assert log["aperture"].max() - log["aperture"][-1] > 0.004
    assert OBJECTS["cylinder"].size * 0.5 < log["aperture"][-1] < OBJECTS["cylinder"].size + 0.015


def test_the_g1_grasps_the_cylinder_with_its_dex3_hand_through_the_service():
    profile = load_profile("g1")
    res, models, _ = _reach(_grasp_set(profile), "g1")
    motors = ["thumb_0", "thumb_1", "thumb_2", "index_0", "index_1", "middle_0", "middle_1"]
    assert models["robot"] == "g1" and models["finger_motors"] == motors
    assert models["joints"][:3] == _G1_WAIST and len(models["joints"]) == 43  # the legs ride along, not driven
    assert res.success, res.note
    log = res.log
    # The index's root closed (up) from straight (the hand's start) as the hand came: the re-opening joint.
    assert log["closure"][0] < 0.15 and log["closure"][-1] > 0.5


def test_the_g1_is_tossed_the_ball_from_in_front_and_turns_its_palm_up_for_it():
    """The catch's toss and aim follow the profile's palm-down fingers (the G1 faces +x; the iCub -x)."""
    profile = load_profile("g1")
    trials = [
        generate_trial(g, random_state=100 + i, name=f"{g}{i}", profile=profile)
        for g in ("power_palm_down", "power_palm_up")
        for i in range(4)
    ]
    grasps = learn_grasp_set(trials, fit_alpha_beta=False, finger_stability_margin=profile.finger_stability_margin)
    res, _, _ = _reach(grasps, "g1", scenarios=("falling_object",))
    log = res.log
    after = np.flatnonzero(log["t"] > res.onset_s)
    released = log["object"][after[0]]
    assert released[0] - log["hand"][after[0]][0] > 0.15  # in front of the hand, where its fingers point
    assert log["palm_deg"][0] > 150.0 and min(log["palm_deg"][after]) < 60.0


@pytest.mark.parametrize(
    ("robot", "step", "first_joints"),
    [
        ("panda", (0.1, 0.05, -0.1), [f"panda_joint{i}" for i in range(1, 8)]),
        ("so101", (0.04, 0.03, -0.05), _SO101_JOINTS),
        ("g1", (0.1, 0.03, -0.05), _G1_WAIST),
    ],
)
def test_a_ros_node_drives_the_robot_and_its_joint_states_name_the_robots_joints(robot, step, first_joints):
    pytest.importorskip("rosbags")
    from rigs import Rig, RosPeer

    from cds_service.service.bridges.ros2 import JOINT_STATE, Ros2Codec
    from cds_service.service.session import open_session, peer_of

    rig = Rig(_grasp_set(load_profile(robot)), **{"robot.profile": robot, "ros2.enabled": True})
    session = open_session(peer_of(rig.config.zenoh))
    try:
        peer = RosPeer(session, Ros2Codec(), namespace=f"/{robot}")  # the namespace is the robot's id
        for _ in range(3):
            rig.robot.step()
        peer.pose(rig.target_near_hand(step).tolist())  # a step towards the robot's own objects
        for _ in range(30):
            rig.robot.step()
        assert rig.status()["phase"] == "reaching"
        cmds = [peer.codec.decode(peer.commands.get(timeout=3.0), JOINT_STATE) for _ in range(5)]
        assert list(cmds[-1].name) == list(load_description(robot).joint_names)
        assert list(cmds[-1].name[: len(first_joints)]) == first_joints
    finally:
        session.close()
        rig.close()
