import re
from pathlib import Path

import pytest

from cds_service.kinematics.robot_files import example_robot_data_share, resolve_package_uris

ICUB_URDF = ("icub_description", "robots", "icub.urdf")


def resolved_icub(tmp_path):
    """example-robot-data's own iCub URDF, the source of the package's, resolved."""
    text = resolve_package_uris(
        example_robot_data_share().joinpath("example-robot-data", "robots", *ICUB_URDF).read_text()
    )
    path = tmp_path / "icub_resolved.urdf"
    path.write_text(text)
    return text, path


def test_every_mesh_reference_resolves_to_an_existing_file(tmp_path):
    text, _ = resolved_icub(tmp_path)
    assert "package://" not in text
    meshes = re.findall(r'filename="([^"]+)"', text)
    assert len(meshes) > 20
    missing = [m for m in meshes if not Path(m).is_file()]
    assert missing == []
    assert example_robot_data_share().name == "share"


def test_pinocchio_and_pybullet_load_the_same_movable_joints(tmp_path):
    pin = pytest.importorskip("pinocchio")
    pybullet = pytest.importorskip("pybullet")
    _, path = resolved_icub(tmp_path)
    model = pin.buildModelFromUrdf(str(path))
    pin_joints = {model.names[i] for i in range(1, model.njoints)}
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = pybullet.loadURDF(str(path), useFixedBase=True, physicsClientId=client)
        bullet = {
            pybullet.getJointInfo(body, j, physicsClientId=client)[1].decode()
            for j in range(pybullet.getNumJoints(body, physicsClientId=client))
            if pybullet.getJointInfo(body, j, physicsClientId=client)[2] != pybullet.JOINT_FIXED
        }
    finally:
        pybullet.disconnect(client)
    assert pin_joints == bullet
    assert {"torso_yaw", "r_shoulder_pitch", "r_wrist_yaw", "neck_yaw"} <= pin_joints
