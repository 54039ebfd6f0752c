"""Kinematics: the robot (its profile, joints, limits, frames, hand map) and whole-body IK.

Importing this package loads no kinematics library: a robot profile is TOML and the
robot description plain XML and numpy. :class:`WholeBodyIK` (placo) is imported on first use.
"""

from .profile import (
    DEFAULT_PROFILE,
    Aperture,
    ArmProfile,
    GraspPosture,
    HandMap,
    JointHalfSpaces,
    ProfileError,
    RobotProfile,
    Scene,
    load_profile,
    shipped_profiles,
)
from .robot_files import example_robot_data_share, resolve_package_uris
from .robot_model import (
    RobotDescription,
    load_description,
    resolved_urdf_file,
    resolved_urdf_text,
    robot_urdf_path,
    urdf_text,
)

__all__ = [
    "DEFAULT_PROFILE",
    "Aperture",
    "ArmProfile",
    "DLSIK",
    "GraspPosture",
    "HandMap",
    "IKSettings",
    "IKStatus",
    "JointHalfSpaces",
    "ProfileError",
    "RobotDescription",
    "RobotProfile",
    "Scene",
    "WholeBodyIK",
    "example_robot_data_share",
    "load_description",
    "load_profile",
    "resolve_package_uris",
    "resolved_urdf_file",
    "resolved_urdf_text",
    "robot_urdf_path",
    "shipped_profiles",
    "urdf_text",
]

_LAZY = {"WholeBodyIK": "ik", "DLSIK": "dls", "IKSettings": "goal", "IKStatus": "goal"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
