"""Kinematics (pure numpy): the iCub hand's motor-to-joint coupling; robot model and IK to come."""

from .hand_coupling import (
    FINGER_JOINTS,
    JOINT_RANGES_RAD,
    MOTOR_NAMES,
    MOTOR_RANGES_RAD,
    joints_to_motors,
    motors_to_joints,
)

__all__ = [
    "FINGER_JOINTS",
    "JOINT_RANGES_RAD",
    "MOTOR_NAMES",
    "MOTOR_RANGES_RAD",
    "joints_to_motors",
    "motors_to_joints",
]
