"""A test double of the IK, in numpy: a point hand, three arm joints its coordinates (no placo)."""

from types import SimpleNamespace

import numpy as np

from cds_service.kinematics.robot_model import load_description

#: Where the hand is with the three joints at the middle of their ranges (world) [m].
BASE = np.array([-0.30, 0.12, 0.00])
_JOINTS = ("r_shoulder_pitch", "r_shoulder_roll", "r_shoulder_yaw")
_M_PER_RAD = 0.1


class PointIK:
    """A hand at ``BASE + 0.1 m/rad x (q - middle)`` on three arm joints; ``tick`` puts it on the target exactly."""

    def __init__(self):
        self.description = d = load_description()
        self._idx = d.index(_JOINTS)
        self._mid = (d.lower[self._idx] + d.upper[self._idx]) / 2
        self.nominal = d.clip(np.zeros(d.n_joints))
        self.nominal[self._idx] = self._mid
        self._q = self.nominal.copy()
        self.ticks = 0

    def frame_name(self, kind: str) -> str:
        return f"point_{kind}"

    def reset(self, q) -> None:
        self._q = np.array(q, dtype=float)

    def frame_position(self, frame: str) -> np.ndarray:
        return BASE + _M_PER_RAD * (self._q[self._idx] - self._mid)

    def frame_pose(self, frame: str):
        return self.frame_position(frame), np.eye(3)

    def tick(self, position, rotation=None, frame: str = "palm"):
        self.ticks += 1
        q = self._q.copy()
        q[self._idx] = self._mid + (np.asarray(position) - BASE) / _M_PER_RAD
        return self.description.clip(q), SimpleNamespace(ok=True, position_error=0.0, orientation_error=0.0, message="")

    def pose(self, q, frame: str):
        self.reset(q)
        return self.frame_pose(frame)

    def solve(self, q_start, goal):
        self.reset(q_start)
        return self.tick(goal.position, goal.rotation, goal.frame)
