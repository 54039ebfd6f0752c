#!/usr/bin/env python3
"""Build ``cds_service/kinematics/data/icub_cds.urdf`` (shipped as package data): a fixed-base iCub upper body with articulated hands.

Source: example-robot-data's ``icub.urdf`` (a run-time dependency; its meshes stay
in that package and are referenced as ``package://example-robot-data/...``, which
:mod:`cds_service.kinematics.robot_model` resolves to absolute paths at load time).

What the script changes, in order:

1. Drops the legs (everything below ``l_hip_pitch`` and ``r_hip_pitch``) and the
   Gazebo and sensor blocks; the root stays ``base_link`` (fixed base at the waist).
2. Sets every movable joint's position limits to iCub v2.5 and its velocity
   limit to the figures below (:data:`POSITION_LIMITS_DEG`, :data:`VELOCITY_LIMITS_DEG_S`, which say where each
   comes from), replacing example-robot-data's DH v1 limits and 100 rad/s placeholders.
3. Replaces each rigid hand's collision mesh by a box of the same size (a clean
   contact surface for grasping).
4. Adds, per hand, the 20 physical finger joints ``<side>_{thumb,index,middle,ring,
   little}_{0..3}`` with box phalanges (collision and visual), link lengths from the
   iCub DH tables (icub-tech-iit documentation) and joint ranges equal to the image of the
   motor ranges through the hand map of the iCub profile (``kinematics/profiles/icub.toml``).
5. Adds named frames per hand: ``<side>_palm`` (centre of the palm surface),
   ``<side>_power_grasp`` (axis of a 3 cm cylinder held in a power grasp) and
   ``<side>_pinch`` (midpoint of the thumb and index tips in the nominal pinch).

Geometry of the added parts, in the ``r_hand`` frame (the left hand is the mirror
image through the hand's xy plane): the palm is the box x in [0, 69] mm, y in
[-12, 53] mm, z in [-12, 12] mm; fingers leave its distal edge (x = 69 mm) and flex
towards +z (the palm side); the thumb is based on the -y edge at the wrist: when
open it lies along the palm, opposition swings it down to the palm side and
flexion curls it forward, so thumb and fingers close on each other under the palm.

Run ``python robots/build_icub_cds.py`` to rewrite the URDF, ``--check`` to verify
the committed file is up to date (the test suite does this).
"""

from __future__ import annotations

import argparse
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from cds_service.kinematics.profile import load_profile
from cds_service.kinematics.robot_files import example_robot_data_share

#: The iCub profile (``cds_service/kinematics/profiles/icub.toml``): its hand map and pinch posture.
PROFILE = load_profile("icub")
SIDES = tuple(PROFILE.arms)
_HAND = PROFILE.arm("r").hand
#: The 20 physical finger joints of a hand, without the side's prefix, in the hand map's order.
FINGER_JOINTS = tuple(j.partition("_")[2] for j in _HAND.joints)
motors_to_joints = _HAND.to_joints

#: Position limits [deg] per joint name suffix (arms, both sides) or full name (torso, neck): iCub v2.5
#: software limits (icub-tech-iit documentation, "iCub joints limits"), not example-robot-data's DH v1 values.
POSITION_LIMITS_DEG: dict[str, tuple[float, float]] = {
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

#: Velocity limits [deg/s] per joint group, with the reason for each figure (example-robot-data
#: ships 100 rad/s placeholders). They are hard constraints of the IK and of the service's command
#: filter, so a lower figure only slows the robot down.
VELOCITY_LIMITS_DEG_S: dict[str, tuple[float, str]] = {
    "torso": (50.0, "ours: half the arm figure, the torso carries the upper body"),
    "arm": (100.0, "the iCub simulator's joint velocity bound (100 deg/s)"),
    "neck": (100.0, "the iCub simulator's head velocity bound (100 deg/s)"),
    "finger": (
        180.0,
        "ours: a full distal closure (180 deg of motor travel) in 1 s, as the grasp closes in under 1 s",
    ),
}


def _group(name: str) -> str:
    if name.startswith("torso_"):
        return "torso"
    if name.startswith("neck_"):
        return "neck"
    if name[2:] in FINGER_JOINTS:
        return "finger"
    return "arm"


def position_limits_rad(name: str) -> tuple[float, float]:
    """Position limits [rad] of a movable joint (arm, torso, neck, or finger: the image of the motor ranges)."""
    if name in POSITION_LIMITS_DEG:
        lo, hi = POSITION_LIMITS_DEG[name]
        return math.radians(lo), math.radians(hi)
    side, _, suffix = name.partition("_")
    if side in SIDES and suffix in POSITION_LIMITS_DEG:
        lo, hi = POSITION_LIMITS_DEG[suffix]
        return math.radians(lo), math.radians(hi)
    if side in SIDES and suffix in FINGER_JOINTS:
        lo, hi = _HAND.joint_ranges[FINGER_JOINTS.index(suffix)]
        return float(lo), float(hi)
    raise KeyError(f"no limits for joint {name!r}")


def velocity_limit_rad_s(name: str) -> float:
    """Velocity limit [rad/s] of a movable joint (see :data:`VELOCITY_LIMITS_DEG_S`)."""
    return math.radians(VELOCITY_LIMITS_DEG_S[_group(name)][0])


def icub_urdf_path() -> Path:
    """example-robot-data's iCub URDF (meshes still as package:// references)."""
    path = example_robot_data_share() / "example-robot-data" / "robots" / "icub_description" / "robots" / "icub.urdf"
    if not path.is_file():
        raise SystemExit(f"example-robot-data has no iCub URDF at {path}")
    return path


OUTPUT = Path(__file__).resolve().parents[1] / "cds_service" / "kinematics" / "data" / "icub_cds.urdf"  # package data

PALM_LENGTH = 0.069
PALM_Y = (-0.012, 0.053)
PALM_HALF_THICKNESS = 0.012
PHALANX_WIDTH = 0.013
PHALANX_THICKNESS = 0.012
PHALANX_DENSITY = 1100.0  # [kg/m^3], plastic-like
#: Finger link lengths [m] (icub-tech-iit documentation, "iCub hand"): spread offset (or thumb offset), then phalanges.
LENGTHS = {
    "thumb": (0.0210, 0.0260, 0.0220, 0.0168),
    "index": (0.0148, 0.0259, 0.0220, 0.0168),
    "middle": (0.0, 0.0285, 0.0240, 0.0168),
    "ring": (0.0148, 0.0259, 0.0220, 0.0168),
    "little": (0.0148, 0.0219, 0.0190, 0.0168),
}
FINGER_Y = {"index": -0.0045, "middle": 0.0115, "ring": 0.0275, "little": 0.0435}
THUMB_BASE = np.array([-0.010, -0.016, 0.006])
#: The power-grasp frame: the axis of a cylinder of this radius [m] resting against the palm, centred
#: between the thumb root and the finger roots (so the thumb closes behind it, the fingers in front).
POWER_CYLINDER_RADIUS = 0.015
POWER_GAP = 0.006
#: Nominal pinch posture (9 motors [rad]) used to place the pinch frame: the index flexed at its root to
#: point down (index proximal 1.45 rad, further than the power grasp's 1.35: the pinch has the smaller
#: aperture, paper Fig. 13), the opposed thumb's tip 2.2 cm behind the index tip at the same depth
#: (a 2.2 cm cube between the pads is held with 1.2 cm of squeeze). The demonstrations' pinch
#: (the profile's ``[grasps.pinch]``) closes to the same posture.
PINCH_MOTORS = PROFILE.grasps["pinch"].closed

_MIRROR = np.diag([1.0, 1.0, -1.0])


def _fmt(x: float) -> str:
    x = float(x)
    return "0" if abs(x) < 1e-15 else f"{x:.9g}"


def _vec(v) -> str:
    return " ".join(_fmt(x) for x in v)


def _side_point(side: str, p) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    return p if side == "r" else _MIRROR @ p


def _side_axis(side: str, a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a if side == "r" else -_MIRROR @ a


def _drop_legs(robot: ET.Element) -> None:
    joints = robot.findall("joint")
    children: dict[str, list[ET.Element]] = {}
    for j in joints:
        children.setdefault(j.find("parent").get("link"), []).append(j)
    removed_links: set[str] = set()
    stack = [j.find("child").get("link") for j in joints if j.get("name") in ("l_hip_pitch", "r_hip_pitch")]
    while stack:
        link = stack.pop()
        removed_links.add(link)
        stack.extend(j.find("child").get("link") for j in children.get(link, []))
    for j in joints:
        if j.find("child").get("link") in removed_links:
            robot.remove(j)
    for link in robot.findall("link"):
        if link.get("name") in removed_links:
            robot.remove(link)
    for tag in ("gazebo", "sensor", "transmission"):
        for el in robot.findall(tag):
            robot.remove(el)


def _set_limits(robot: ET.Element) -> None:
    for j in robot.findall("joint"):
        if j.get("type") not in ("revolute", "prismatic", "continuous"):
            continue
        lo, hi = position_limits_rad(j.get("name"))
        limit = j.find("limit")
        limit.set("lower", _fmt(lo))
        limit.set("upper", _fmt(hi))
        limit.set("velocity", _fmt(velocity_limit_rad_s(j.get("name"))))


def _box_inertial(parent: ET.Element, size, centre) -> None:
    sx, sy, sz = size
    mass = PHALANX_DENSITY * sx * sy * sz
    inertial = ET.SubElement(parent, "inertial")
    ET.SubElement(inertial, "mass", value=_fmt(mass))
    ET.SubElement(inertial, "origin", xyz=_vec(centre), rpy="0 0 0")
    ixx = mass * (sy * sy + sz * sz) / 12.0
    iyy = mass * (sx * sx + sz * sz) / 12.0
    izz = mass * (sx * sx + sy * sy) / 12.0
    ET.SubElement(inertial, "inertia", ixx=_fmt(ixx), ixy="0", ixz="0", iyy=_fmt(iyy), iyz="0", izz=_fmt(izz))


def _box_geometry(parent: ET.Element, tag: str, size, centre, rgba=None) -> None:
    el = ET.SubElement(parent, tag)
    ET.SubElement(el, "origin", xyz=_vec(centre), rpy="0 0 0")
    geometry = ET.SubElement(el, "geometry")
    ET.SubElement(geometry, "box", size=_vec(size))
    if rgba is not None:
        material = ET.SubElement(el, "material", name="finger")
        ET.SubElement(material, "color", rgba=rgba)


def _empty_link(robot: ET.Element, name: str) -> None:
    link = ET.SubElement(robot, "link", name=name)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "mass", value="0")
    ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
    ET.SubElement(inertial, "inertia", ixx="0", ixy="0", ixz="0", iyy="0", iyz="0", izz="0")


def _joint(robot, name, kind, parent, child, xyz, axis=None, rpy=(0.0, 0.0, 0.0)) -> None:
    j = ET.SubElement(robot, "joint", name=name, type=kind)
    ET.SubElement(j, "origin", xyz=_vec(xyz), rpy=_vec(rpy))
    if axis is not None:
        ET.SubElement(j, "axis", xyz=_vec(axis))
    ET.SubElement(j, "parent", link=parent)
    ET.SubElement(j, "child", link=child)
    if kind == "revolute":
        ET.SubElement(j, "dynamics", damping="0.01", friction="0")
        lo, hi = position_limits_rad(name)
        ET.SubElement(j, "limit", effort="2", velocity=_fmt(velocity_limit_rad_s(name)), lower=_fmt(lo), upper=_fmt(hi))


def _phalanx(robot, name: str, length: float, collide: bool) -> None:
    link = ET.SubElement(robot, "link", name=name)
    if length <= 0.0:
        size, centre = (0.004, 0.004, 0.004), (0.0, 0.0, 0.0)
    else:
        size = (length, PHALANX_WIDTH, PHALANX_THICKNESS)
        centre = (length / 2.0, 0.0, 0.0)
    _box_inertial(link, size, centre)
    if length > 0.0:
        _box_geometry(link, "visual", size, centre, rgba="0.85 0.75 0.6 1")
        if collide:
            _box_geometry(link, "collision", size, centre)


def _finger_chain(finger: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Per joint of one right-hand finger: (joint suffix, origin in parent link [m], axis)."""
    lengths = LENGTHS[finger]
    flex = np.array([0.0, -1.0, 0.0])
    if finger == "thumb":
        # Opposition swings the thumb from the palm plane (pointing along the fingers) down to
        # the palm side; flexion then curls it forward, under the palm, towards the fingers.
        return [
            ("thumb_0", THUMB_BASE, np.array([0.0, -1.0, 0.0])),
            ("thumb_1", np.array([lengths[0], 0.0, 0.0]), np.array([0.0, 1.0, 0.0])),
            ("thumb_2", np.array([lengths[1], 0.0, 0.0]), np.array([0.0, 1.0, 0.0])),
            ("thumb_3", np.array([lengths[2], 0.0, 0.0]), np.array([0.0, 1.0, 0.0])),
        ]
    root = np.array([PALM_LENGTH - lengths[0], FINGER_Y[finger], 0.0])
    return [
        (f"{finger}_0", root, np.array([0.0, 0.0, 1.0])),
        (f"{finger}_1", np.array([lengths[0], 0.0, 0.0]), flex),
        (f"{finger}_2", np.array([lengths[1], 0.0, 0.0]), flex),
        (f"{finger}_3", np.array([lengths[2], 0.0, 0.0]), flex),
    ]


def _rotation(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def fingertip(finger: str, joint_angles: dict[str, float]) -> np.ndarray:
    """Tip of a right-hand finger in the ``r_hand`` frame [m] for the given joint angles [rad]."""
    R, p = np.eye(3), np.zeros(3)
    for suffix, origin, axis in _finger_chain(finger):
        p = p + R @ origin
        R = R @ _rotation(axis, joint_angles[suffix])
    return p + R @ np.array([LENGTHS[finger][3], 0.0, 0.0])


def named_frames_right() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Named frames of the right hand: suffix -> (position in ``r_hand`` [m], rpy)."""
    palm_rpy = np.array([np.pi, 0.0, 0.0])  # x along the fingers, -z out of the palm (+z of r_hand)
    palm = np.array([PALM_LENGTH / 2.0, sum(PALM_Y) / 2.0, PALM_HALF_THICKNESS])
    thumb_root_x = THUMB_BASE[0] + LENGTHS["thumb"][0]
    power = np.array(
        [(thumb_root_x + PALM_LENGTH) / 2.0, palm[1], PALM_HALF_THICKNESS + POWER_CYLINDER_RADIUS + POWER_GAP]
    )
    q = dict(zip(FINGER_JOINTS, motors_to_joints(PINCH_MOTORS), strict=True))
    pinch = 0.5 * (fingertip("thumb", q) + fingertip("index", q))
    return {"palm": (palm, palm_rpy), "power_grasp": (power, palm_rpy), "pinch": (pinch, palm_rpy)}


def _add_hand(robot: ET.Element, side: str) -> None:
    hand = f"{side}_hand"
    for link in robot.findall("link"):
        if link.get("name") == hand:
            for collision in link.findall("collision"):
                link.remove(collision)
            size = (PALM_LENGTH, PALM_Y[1] - PALM_Y[0], 2 * PALM_HALF_THICKNESS)
            _box_geometry(link, "collision", size, (PALM_LENGTH / 2.0, sum(PALM_Y) / 2.0, 0.0))
    for finger in LENGTHS:
        parent = hand
        for k, (suffix, origin, axis) in enumerate(_finger_chain(finger)):
            child = f"{side}_{suffix}_link"
            # The spread/oppose link sits inside the palm, so it carries no collision box.
            _phalanx(robot, child, LENGTHS[finger][k], collide=k > 0)
            _joint(
                robot, f"{side}_{suffix}", "revolute", parent, child, _side_point(side, origin), _side_axis(side, axis)
            )
            parent = child
    for name, (pos, rpy) in named_frames_right().items():
        frame = f"{side}_{name}"
        _empty_link(robot, frame)
        frame_rpy = rpy if side == "r" else np.zeros(3)
        _joint(robot, f"{frame}_fixed_joint", "fixed", hand, frame, _side_point(side, pos), rpy=frame_rpy)


def build_urdf(source: str | None = None) -> str:
    """The robot's URDF text, built from example-robot-data's ``icub.urdf`` (or ``source`` text)."""
    text = icub_urdf_path().read_text() if source is None else source
    robot = ET.fromstring(text)
    robot.set("name", "icub_cds")
    _drop_legs(robot)
    _set_limits(robot)
    for side in SIDES:
        _add_hand(robot, side)
    ET.indent(robot, space="  ")
    header = (
        '<?xml version="1.0" ?>\n'
        "<!-- Generated by robots/build_icub_cds.py from example-robot-data's icub.urdf: do not edit by hand. -->\n"
    )
    return header + ET.tostring(robot, encoding="unicode") + "\n"


def main(argv: list[str] | None = None) -> int:
    """Write (or ``--check``) the generated URDF."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", type=Path, default=OUTPUT)
    parser.add_argument("--check", action="store_true", help="fail if the file on disk differs from a fresh build")
    args = parser.parse_args(argv)
    text = build_urdf()
    if args.check:
        current = args.output.read_text() if args.output.is_file() else ""
        if current != text:
            print(f"{args.output} is out of date: run python robots/build_icub_cds.py", file=sys.stderr)
            return 1
        print(f"{args.output} is up to date")
        return 0
    args.output.write_text(text)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
