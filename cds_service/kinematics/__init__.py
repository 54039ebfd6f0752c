"""Kinematics (pure numpy): the iCub hand's motor-to-joint coupling and robot-file lookup; robot model and IK to come."""

from .hand_coupling import (
    FINGER_JOINTS,
    JOINT_RANGES_RAD,
    MOTOR_NAMES,
    MOTOR_RANGES_RAD,
    joints_to_motors,
    motors_to_joints,
)
from .robot_files import example_robot_data_share, icub_urdf_path, resolve_package_uris

__all__ = [
    "FINGER_JOINTS",
    "JOINT_RANGES_RAD",
    "MOTOR_NAMES",
    "MOTOR_RANGES_RAD",
    "example_robot_data_share",
    "icub_urdf_path",
    "joints_to_motors",
    "motors_to_joints",
    "resolve_package_uris",
]
