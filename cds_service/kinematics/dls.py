"""Damped least squares on Pinocchio: an IK of the loop's shape (``pose``, ``solve``), and ``cds bench ik``'s baseline.

What a user would otherwise write: per step, Pinocchio forward kinematics and the hand
frame's Jacobian over the arm's IK joints (the profile's), a damped least-squares step on
the 6D error (orientation weighted by ``orientation_weight``, against position), the
joints outside the arm towards the home posture, and every joint rate-limited to v_max
dt and clipped into its limits (:meth:`~cds_service.kinematics.robot_model.RobotDescription.limited`).
It knows nothing of the profile's extra constraints (the iCub's shoulder tendons): the
benchmark counts the steps that break them. ``[ik] solver = "dls"`` serves with it.

Pinocchio is imported by this module only.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .._numeric import all_finite
from ..errors import ParameterError
from .goal import HandGoal, IKSettings, IKStatus
from .profile import RobotProfile, load_profile
from .robot_model import load_description, resolved_urdf_text

try:
    import pinocchio as pin
except ImportError as exc:  # pragma: no cover - depends on the installed extras
    raise ImportError("the DLS IK needs pinocchio: pip install 'cds_service[robot]'") from exc

__all__ = ["DLSIK"]


class DLSIK:
    """Damped least squares for one hand of the profile's robot (see the module docstring).

    Args:
        settings: Period, orientation weight and side (the weights of the QP do not apply).
        profile: The robot profile (default: the iCub).
        damping: The damping of the least squares [1].
    """

    def __init__(
        self, settings: IKSettings | None = None, profile: str | Path | RobotProfile | None = None, damping=1e-2
    ):
        self.settings = IKSettings() if settings is None else settings
        self.profile = load_profile(profile)
        self.arm = self.profile.arm(self.settings.side)
        self.description = d = load_description(self.profile)
        self.nominal = d.home()
        self.model = pin.buildModelFromXML(resolved_urdf_text(self.profile))
        self.data = self.model.createData()
        self._q_index = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in d.joint_names])
        self._arm_idx = d.groups(self.arm)["qp"]
        self._v_cols = np.array(
            [self.model.joints[self.model.getJointId(d.joint_names[i])].idx_v for i in self._arm_idx]
        )
        self._step = d.velocity * self.settings.dt
        self._damping = float(damping)
        w = self.settings.orientation_weight
        self._w = np.array([1.0, 1.0, 1.0, w, w, w])
        self._q = self.nominal.copy()

    # -- the loop's shape ----------------------------------------------------------------------------
    def frame_name(self, kind: str) -> str:
        """The link of the controlled hand's frame kind (``palm``, ``power``, ``pinch``)."""
        if kind not in self.arm.frames:
            raise ParameterError(f"unknown frame kind {kind!r}; choose one of {list(self.arm.frames)}")
        return self.arm.frames[kind]

    def pose(self, q, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """World position [m] and rotation of ``frame`` (a link, or a frame kind) at joint positions ``q``."""
        self.reset(q)
        return self.frame_pose(frame)

    def solve(self, q_start, goal: HandGoal) -> tuple[np.ndarray, IKStatus]:
        """One step from ``q_start`` towards ``goal``: (joint positions [rad], status)."""
        self.reset(q_start)
        return self.tick(goal.position, goal.rotation, goal.frame)

    # -- state ---------------------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """The last command (canonical order)."""
        return self._q.copy()

    def reset(self, q) -> None:
        """Start from joint positions ``q`` [rad] (canonical order), clipped into the limits."""
        self._q = self.description.checked(q)

    def frame_pose(self, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """Position [m] and rotation of ``frame`` at the current command."""
        T = self._placement(self.arm.frames.get(frame, frame))
        return T.translation.copy(), T.rotation.copy()

    def _placement(self, link: str):
        fid = self.model.getFrameId(link, pin.BODY)
        if fid >= self.model.nframes:
            raise ParameterError(f"unknown frame {link!r}")
        q = pin.neutral(self.model)
        q[self._q_index] = self._q
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, fid)
        return self.data.oMf[fid]

    # -- one step ------------------------------------------------------------------------------------
    def tick(self, position, rotation=None, frame: str = "palm") -> tuple[np.ndarray, IKStatus]:
        """One DLS step from the current command towards the frame's target; (joint command, status).

        A bad target (wrong shape, NaN, unknown frame) holds the command and says why.
        """
        name = self.arm.frames.get(frame, frame)
        try:
            p = np.asarray(position, dtype=float).reshape(3)
            R = None if rotation is None else np.asarray(rotation, dtype=float).reshape(3, 3)
            if not all_finite(p) or (R is not None and not all_finite(R)):
                raise ValueError("the target holds NaN or inf")
            fid = self.model.getFrameId(name, pin.BODY)
            if fid >= self.model.nframes:
                raise ValueError(f"unknown frame {frame!r}; hand frames: {list(self.arm.frames)}")
        except (ValueError, TypeError) as exc:
            return self.q, IKStatus(False, name, f"target rejected: {exc}")
        q_prev = self._q
        oMf = self._placement(name)
        err = np.zeros(6)
        err[:3] = p - oMf.translation
        if R is not None:
            err[3:] = oMf.rotation @ pin.log3(oMf.rotation.T @ R)
        q_full = pin.neutral(self.model)
        q_full[self._q_index] = q_prev
        J = pin.computeFrameJacobian(self.model, self.data, q_full, fid, pin.LOCAL_WORLD_ALIGNED)[:, self._v_cols]
        w = self._w if R is not None else np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
        Jw = J * w[:, None]
        dq = Jw.T @ np.linalg.solve(Jw @ Jw.T + self._damping**2 * np.eye(6), err * w)
        q_new = self.nominal.copy()  # the joints outside the arm go home
        q_new[self._arm_idx] = q_prev[self._arm_idx] + dq
        self._q = self.description.limited(q_new, (q_prev, self._step))
        return self.q, self._status(name, p, R)

    def _status(self, frame: str, p: np.ndarray, R: np.ndarray | None) -> IKStatus:
        T = self._placement(frame)
        d = T.translation - p
        ori = 0.0
        if R is not None:
            ori = math.acos(max(-1.0, min(1.0, (float((T.rotation * R).sum()) - 1.0) / 2.0)))
        return IKStatus(True, frame, "", math.sqrt(float(d @ d)), ori)
