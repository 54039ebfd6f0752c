import importlib.util
import math
import re
from pathlib import Path

import numpy as np
import pytest

from cds_service.errors import ShapeError
from cds_service.kinematics.profile import load_profile
from cds_service.kinematics.robot_model import load_description, resolved_urdf_file, resolved_urdf_text, robot_urdf_path

ROOT = Path(__file__).resolve().parents[1]
ICUB = load_profile("icub")
HAND = ICUB.arm("r").hand
#: The 20 finger joints of a hand without the side's prefix (the builder's names).
FINGER_JOINTS = tuple(j.partition("_")[2] for j in HAND.joints)


def _builder():
    spec = importlib.util.spec_from_file_location("build_icub_cds", ROOT / "robots" / "build_icub_cds.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def description():
    return load_description()


def test_regenerating_the_urdf_gives_the_committed_file():
    assert _builder().build_urdf() == robot_urdf_path().read_text()


def test_the_robot_is_a_fixed_base_upper_body_with_articulated_hands(description):
    names = set(description.joint_names)
    assert names == set(ICUB.canonical_order)
    assert description.joint_names == ICUB.canonical_order  # the profile's groups give the wire order
    assert description.n_joints == 3 + 3 + 2 * (7 + 20)
    assert not any(re.search(r"hip|knee|ankle", n) for n in names)
    assert description.joint_names[:6] == (*ICUB.groups["torso"], *ICUB.groups["neck"])


def test_limits_are_icub_v2_5_and_velocities_are_not_placeholders(description):
    i = description.index(["r_elbow", "torso_pitch", "l_wrist_pitch", "r_shoulder_pitch"])
    np.testing.assert_allclose(np.rad2deg(description.lower[i]), [15.0, -20.0, -80.0, -95.5])
    np.testing.assert_allclose(np.rad2deg(description.upper[i]), [106.0, 70.0, 25.0, 8.0])
    assert np.all(description.velocity < 10.0) and np.all(description.velocity > 0.5)
    fingers = description.index(HAND.joints)
    np.testing.assert_allclose(description.lower[fingers], HAND.joint_ranges[:, 0], atol=1e-9)
    np.testing.assert_allclose(description.upper[fingers], HAND.joint_ranges[:, 1], atol=1e-9)


def test_clip_and_neutral(description):
    q = description.neutral()
    assert np.all((q >= description.lower) & (q <= description.upper))
    with pytest.raises(ShapeError, match=r"shape \(60,\)"):
        description.clip(np.zeros(5))
    with pytest.raises(KeyError, match="unknown joints"):
        description.index(["r_knee"])


def test_position_limits_lookup_names_the_unknown_joint():
    builder = _builder()
    with pytest.raises(KeyError, match="r_knee"):
        builder.position_limits_rad("r_knee")
    assert builder.position_limits_rad("l_elbow") == (math.radians(15.0), math.radians(106.0))


def test_the_home_posture_is_the_profiles(description):
    home = description.home()
    for name, value in ICUB.home.items():
        assert home[description.index([name])[0]] == value
    assert np.all((home >= description.lower) & (home <= description.upper))


def test_mesh_paths_resolve_without_environment_variables():
    text = resolved_urdf_text()
    assert "package://" not in text
    meshes = re.findall(r'filename="([^"]+)"', text)
    assert meshes and all(Path(m).is_file() for m in meshes)


def test_a_link_without_inertia_is_massless_in_every_reader_not_the_1_kg_pybullet_would_give_it():
    """The G1's sensor links have no <inertial>: each is given a massless one, the URDF's meaning."""
    pybullet = pytest.importorskip("pybullet")
    raw = load_profile("g1").urdf.read_text()
    bare = {"imu_in_torso", "imu_in_pelvis", "d435_link", "mid360_link"}
    assert all(re.search(rf'<link name="{n}">\s*</link>|<link name="{n}"\s*/>', raw) for n in bare)
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = pybullet.loadURDF(str(resolved_urdf_file("g1")), useFixedBase=True, physicsClientId=client)
        links = {
            pybullet.getJointInfo(body, j, physicsClientId=client)[12].decode(): j
            for j in range(pybullet.getNumJoints(body, physicsClientId=client))
        }
        assert {n: pybullet.getDynamicsInfo(body, links[n], physicsClientId=client)[0] for n in bare} == dict.fromkeys(
            bare, 0.0
        )
    finally:
        pybullet.disconnect(client)


def _pybullet_robot(client, pybullet):
    body = pybullet.loadURDF(str(resolved_urdf_file()), useFixedBase=True, physicsClientId=client)
    joints, links = {}, {}
    for j in range(pybullet.getNumJoints(body, physicsClientId=client)):
        info = pybullet.getJointInfo(body, j, physicsClientId=client)
        links[info[12].decode()] = j
        if info[2] != pybullet.JOINT_FIXED:
            joints[info[1].decode()] = (j, info[8], info[9], info[11])
    return body, joints, links


def test_pinocchio_placo_and_pybullet_load_the_same_joints_and_limits(description):
    pin = pytest.importorskip("pinocchio")
    pytest.importorskip("placo")
    from cds_service.kinematics.ik import load_placo_robot

    pybullet = pytest.importorskip("pybullet")
    path = str(resolved_urdf_file())
    model = pin.buildModelFromUrdf(path)
    pin_limits = {}
    for n in description.joint_names:
        jid = model.getJointId(n)
        iq = model.joints[jid].idx_q
        pin_limits[n] = (model.lowerPositionLimit[iq], model.upperPositionLimit[iq], model.velocityLimit[iq])
    assert {model.names[i] for i in range(1, model.njoints)} == set(description.joint_names)
    robot = load_placo_robot()
    assert set(robot.joint_names()) == set(description.joint_names)
    client = pybullet.connect(pybullet.DIRECT)
    try:
        _, joints, _ = _pybullet_robot(client, pybullet)
    finally:
        pybullet.disconnect(client)
    assert set(joints) == set(description.joint_names)
    for k, n in enumerate(description.joint_names):
        lo, hi, vel = description.lower[k], description.upper[k], description.velocity[k]
        np.testing.assert_allclose(pin_limits[n], (lo, hi, vel), atol=1e-9)
        np.testing.assert_allclose(robot.get_joint_limits(n), (lo, hi), atol=1e-9)
        np.testing.assert_allclose(joints[n][1:], (lo, hi, vel), atol=1e-9)


def test_hand_frames_agree_between_pinocchio_and_pybullet_over_50_configurations(description):
    pin = pytest.importorskip("pinocchio")
    pybullet = pytest.importorskip("pybullet")
    path = str(resolved_urdf_file())
    model = pin.buildModelFromUrdf(path)
    data = model.createData()
    frames = [f for side in ("r", "l") for f in ICUB.arm(side).frames.values()] + ["r_index_3_link", "l_thumb_3_link"]
    rng = np.random.default_rng(0)
    client = pybullet.connect(pybullet.DIRECT)
    worst = 0.0
    try:
        body, joints, links = _pybullet_robot(client, pybullet)
        for _ in range(50):
            q = description.lower + (description.upper - description.lower) * rng.uniform(size=description.n_joints)
            qp = np.zeros(model.nq)
            for k, n in enumerate(description.joint_names):
                qp[model.joints[model.getJointId(n)].idx_q] = q[k]
                pybullet.resetJointState(body, joints[n][0], q[k], physicsClientId=client)
            pin.framesForwardKinematics(model, data, qp)
            for f in frames:
                state = pybullet.getLinkState(body, links[f], computeForwardKinematics=True, physicsClientId=client)
                worst = max(
                    worst, float(np.linalg.norm(np.array(state[4]) - data.oMf[model.getFrameId(f)].translation))
                )
                R_bullet = np.array(pybullet.getMatrixFromQuaternion(state[5])).reshape(3, 3)
                np.testing.assert_allclose(R_bullet, data.oMf[model.getFrameId(f)].rotation, atol=1e-6)
    finally:
        pybullet.disconnect(client)
    assert worst <= 1e-6


def test_fingers_close_over_the_palm_and_the_pinch_frame_sits_between_thumb_and_index():
    builder = _builder()
    open_q = dict(zip(FINGER_JOINTS, HAND.to_joints(np.zeros(9)), strict=True))
    closed = dict(zip(FINGER_JOINTS, HAND.to_joints(HAND.ranges[:, 1] * 0.6), strict=True))
    for finger in ("index", "middle", "ring", "little"):
        assert builder.fingertip(finger, open_q)[2] == pytest.approx(0.0, abs=1e-9)  # straight, in the palm plane
        assert builder.fingertip(finger, closed)[2] > 0.02  # flexed towards the palm side (+z of r_hand)
    frames = builder.named_frames_right()
    pinch = dict(zip(FINGER_JOINTS, HAND.to_joints(builder.PINCH_MOTORS), strict=True))
    tips = builder.fingertip("thumb", pinch), builder.fingertip("index", pinch)
    np.testing.assert_allclose(frames["pinch"][0], 0.5 * (tips[0] + tips[1]))
    assert np.linalg.norm(tips[0] - tips[1]) < 0.04
