"""iCub hand coupling: 9 motors (axes 7..15) <-> 20 physical finger joints.

From the iCub documentation (anchors.md section 3), per hand, angles in the
motors' own units (the formulas are linear, so they hold in radians):

    axis 7  hand_finger (spread) a: index_0 = -(20 deg - a/3); ring_0 = little_0 = 20 deg - a/3; middle_0 = 0
    axis 8  thumb_oppose:           thumb_0 = a
    axis 9  thumb_proximal:         thumb_1 = a
    axis 10 thumb_distal:           thumb_2 = thumb_3 = a/2   (one tendon over two joints)
    axis 11 index_proximal:         index_1 = a
    axis 12 index_distal:           index_2 = index_3 = a/2
    axis 13 middle_proximal:        middle_1 = a
    axis 14 middle_distal:          middle_2 = middle_3 = a/2
    axis 15 pinky:                  ring_1..3 = little_1..3 = a/3

so q = C m + d with a constant 20 x 9 matrix C and offset d. The inverse map is
the least-squares solution, exact for any q in the image of the coupling.
"""

from __future__ import annotations

import numpy as np

from .._numeric import all_finite
from ..errors import DataError, ShapeError

__all__ = [
    "FINGER_MOTORS",
    "FINGER_RANGES_RAD",
    "MOTOR_NAMES",
    "MOTOR_RANGES_RAD",
    "FINGER_JOINTS",
    "JOINT_RANGES_RAD",
    "COUPLING_MATRIX",
    "COUPLING_OFFSET",
    "motors_to_joints",
    "joints_to_motors",
]

#: iCub hand motor axes 7..15, in order (anchors.md section 3).
FINGER_MOTORS = (
    "hand_finger",
    "thumb_oppose",
    "thumb_proximal",
    "thumb_distal",
    "index_proximal",
    "index_distal",
    "middle_proximal",
    "middle_distal",
    "pinky",
)
#: Motor ranges [rad] (simulator ranges in degrees: 0..60, 0..90, 0..90, 0..180, 0..90, 0..180, 0..90, 0..180, 0..270).
FINGER_RANGES_RAD = np.deg2rad(
    np.array([[0, 60], [0, 90], [0, 90], [0, 180], [0, 90], [0, 180], [0, 90], [0, 180], [0, 270]], dtype=float)
)
#: The same names and ranges under the coupling's own names.
MOTOR_NAMES = FINGER_MOTORS
MOTOR_RANGES_RAD = FINGER_RANGES_RAD
#: The 20 physical joints, in order.
FINGER_JOINTS = tuple(f"{f}_{i}" for f in ("thumb", "index", "middle", "ring", "little") for i in range(4))

_SPREAD_OFFSET = np.deg2rad(20.0)


def _coupling() -> tuple[np.ndarray, np.ndarray]:
    C = np.zeros((20, 9))
    d = np.zeros(20)
    j = {name: i for i, name in enumerate(FINGER_JOINTS)}
    C[j["index_0"], 0], d[j["index_0"]] = 1.0 / 3.0, -_SPREAD_OFFSET
    for name in ("ring_0", "little_0"):
        C[j[name], 0], d[j[name]] = -1.0 / 3.0, _SPREAD_OFFSET
    C[j["thumb_0"], 1] = 1.0
    C[j["thumb_1"], 2] = 1.0
    C[j["thumb_2"], 3] = C[j["thumb_3"], 3] = 0.5
    C[j["index_1"], 4] = 1.0
    C[j["index_2"], 5] = C[j["index_3"], 5] = 0.5
    C[j["middle_1"], 6] = 1.0
    C[j["middle_2"], 7] = C[j["middle_3"], 7] = 0.5
    for f in ("ring", "little"):
        for i in (1, 2, 3):
            C[j[f"{f}_{i}"], 8] = 1.0 / 3.0
    return C, d


COUPLING_MATRIX, COUPLING_OFFSET = _coupling()
_PINV = np.linalg.pinv(COUPLING_MATRIX)

#: Joint ranges [rad], shape (20, 2): the image of the motor ranges (middle_0 is fixed at 0).
JOINT_RANGES_RAD = np.sort(
    np.stack([COUPLING_MATRIX @ MOTOR_RANGES_RAD[:, 0], COUPLING_MATRIX @ MOTOR_RANGES_RAD[:, 1]], axis=1)
    + COUPLING_OFFSET[:, None],
    axis=1,
)


def _check(x, n: int, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.shape[-1:] != (n,):
        raise ShapeError(f"{name} must have {n} entries in its last axis, got shape {arr.shape}")
    if not all_finite(arr):
        raise DataError(f"{name} holds NaN or inf")
    return arr


def motors_to_joints(motors) -> np.ndarray:
    """Joint angles [rad] of the 20 finger joints from the 9 motor angles [rad]; batched over leading axes."""
    m = _check(motors, 9, "motors")
    return m @ COUPLING_MATRIX.T + COUPLING_OFFSET


def joints_to_motors(joints) -> np.ndarray:
    """Motor angles [rad] that best explain 20 joint angles [rad] (least squares; exact in the coupling's image)."""
    q = _check(joints, 20, "joints")
    return (q - COUPLING_OFFSET) @ _PINV.T
