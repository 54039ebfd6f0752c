"""Facts about the iCub-style upper body this project drives (pure data, no I/O).

Joint limits are iCub v2.5 software limits (icub-tech-iit documentation, "iCub
joints limits"; anchors.md section 3), not example-robot-data's older DH v1
values. The shoulder tendon constraints are the reduced set A* q + b* > 0 that the
iCub Cartesian controller enforces (icub-tech-iit documentation, "Range of motion
of the iCub shoulders"), with q = (shoulder_pitch, shoulder_roll, shoulder_yaw).

Velocity limits: example-robot-data ships 100 rad/s placeholders. The figures
below are ours, chosen to sit inside what iCub's position controllers track; the
source of each is given next to it in :data:`VELOCITY_LIMITS_DEG_S`. They are hard
constraints of the IK and of the service's command filter, so a lower figure only
slows the robot down.

Frame convention of the hands (both sides): in the ``<side>_palm`` frame, x runs
along the fingers, -z points out of the palm (so "palm down" means the palm
frame's z axis points up), and y points towards the thumb for the right hand and
away from it for the left (the two hands are mirror images).
"""

from __future__ import annotations

import math

import numpy as np

from .hand_coupling import FINGER_JOINTS, JOINT_RANGES_RAD

__all__ = [
    "FINGERTIP_OFFSET_M",
    "SIDES",
    "TORSO_JOINTS",
    "NECK_JOINTS",
    "ARM_JOINT_SUFFIXES",
    "arm_joints",
    "finger_joints",
    "POSITION_LIMITS_DEG",
    "VELOCITY_LIMITS_DEG_S",
    "SHOULDER_A",
    "SHOULDER_B_RAD",
    "hand_frames",
    "position_limits_rad",
    "velocity_limit_rad_s",
]

SIDES = ("r", "l")
#: A finger's tip in its distal phalanx link frame [m] (the end of the phalanx box).
FINGERTIP_OFFSET_M = (0.0168, 0.0, 0.0)
TORSO_JOINTS = ("torso_pitch", "torso_roll", "torso_yaw")
NECK_JOINTS = ("neck_pitch", "neck_roll", "neck_yaw")
ARM_JOINT_SUFFIXES = (
    "shoulder_pitch",
    "shoulder_roll",
    "shoulder_yaw",
    "elbow",
    "wrist_prosup",
    "wrist_pitch",
    "wrist_yaw",
)


def arm_joints(side: str) -> tuple[str, ...]:
    """The 7 arm joint names of ``side`` ("r" or "l"), shoulder to wrist."""
    return tuple(f"{side}_{s}" for s in ARM_JOINT_SUFFIXES)


def finger_joints(side: str) -> tuple[str, ...]:
    """The 20 physical finger joint names of ``side``, in :data:`FINGER_JOINTS` order."""
    return tuple(f"{side}_{j}" for j in FINGER_JOINTS)


def hand_frames(side: str) -> dict[str, str]:
    """Named frames of one hand: ``palm``, ``power`` (power-grasp centre), ``pinch`` (thumb-index)."""
    return {"palm": f"{side}_palm", "power": f"{side}_power_grasp", "pinch": f"{side}_pinch"}


#: Position limits [deg] per joint name suffix (arms, both sides) or full name (torso, neck).
POSITION_LIMITS_DEG: dict[str, tuple[float, float]] = {
    # iCub v2.5 software limits (anchors.md section 3).
    "torso_yaw": (-50.0, 50.0),
    "torso_roll": (-30.0, 30.0),
    "torso_pitch": (-20.0, 70.0),
    "shoulder_pitch": (-95.5, 8.0),
    "shoulder_roll": (0.0, 160.0),
    "shoulder_yaw": (-32.0, 80.0),
    "elbow": (15.0, 106.0),
    "wrist_prosup": (-60.0, 60.0),
    "wrist_pitch": (-80.0, 25.0),
    "wrist_yaw": (-20.0, 25.0),
    # The neck keeps example-robot-data's limits (no v2.5 figure in our sources).
    "neck_pitch": (-40.0, 30.0),
    "neck_roll": (-70.0, 60.0),
    "neck_yaw": (-55.0, 55.0),
}

#: Velocity limits [deg/s] per joint group, with the reason for each figure.
VELOCITY_LIMITS_DEG_S: dict[str, tuple[float, str]] = {
    "torso": (50.0, "ours: half the arm figure, the torso carries the upper body"),
    "arm": (100.0, "the iCub simulator's joint velocity bound (100 deg/s)"),
    "neck": (100.0, "the iCub simulator's head velocity bound (100 deg/s)"),
    "finger": (
        180.0,
        "ours: a full distal closure (180 deg of motor travel) in 1 s, as the grasp closes in under 1 s",
    ),
}

#: Shoulder tendon constraints A* q + b* > 0 (rows of A*: c=1.71; q in rad, b* in rad).
SHOULDER_A = np.array(
    [
        [1.71, -1.71, 0.0],
        [1.71, -1.71, -1.71],
        [0.0, 1.0, 1.0],
        [-1.71, 1.71, 1.71],
        [0.0, -1.0, -1.0],
    ]
)
SHOULDER_B_RAD = np.deg2rad(np.array([347.0, 366.57, 66.6, 112.42, 213.3]))


def _group(name: str) -> str:
    if name.startswith("torso_"):
        return "torso"
    if name.startswith("neck_"):
        return "neck"
    if name[2:] in FINGER_JOINTS:
        return "finger"
    return "arm"


def position_limits_rad(name: str) -> tuple[float, float]:
    """Position limits [rad] of a movable joint of the robot (arm, torso, neck or finger)."""
    if name in POSITION_LIMITS_DEG:
        lo, hi = POSITION_LIMITS_DEG[name]
        return math.radians(lo), math.radians(hi)
    side, _, suffix = name.partition("_")
    if side in SIDES and suffix in POSITION_LIMITS_DEG:
        lo, hi = POSITION_LIMITS_DEG[suffix]
        return math.radians(lo), math.radians(hi)
    if side in SIDES and suffix in FINGER_JOINTS:
        lo, hi = JOINT_RANGES_RAD[FINGER_JOINTS.index(suffix)]
        return float(lo), float(hi)
    raise KeyError(f"no limits for joint {name!r}")


def velocity_limit_rad_s(name: str) -> float:
    """Velocity limit [rad/s] of a movable joint (see :data:`VELOCITY_LIMITS_DEG_S`)."""
    return math.radians(VELOCITY_LIMITS_DEG_S[_group(name)][0])
