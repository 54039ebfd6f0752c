"""What a control tick asks of an IK and what it gets back: a hand frame's goal, the settings, the status (no placo here)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError

__all__ = ["HandGoal", "IKSettings", "IKStatus"]


@dataclass(frozen=True, eq=False)
class HandGoal:
    """The hand's goal for one IK step, in the world frame.

    Attributes:
        frame: The hand's frame kind (``palm``, ``power``, ``pinch``) or a frame name.
        position: Where the frame should be [m], shape (3,).
        rotation: Its orientation (3x3), or None to leave it free.
        limit_from: The loop's last command (canonical order), which its safety filter limits the
            next one to. Where the IK's avoidance rows are in play (the arm near the body or the
            table) and hold the step back, or the filter would clip the answer, the step is solved
            again within ``v_max dt`` of it too, or, from a start more than two steps from it, from
            it (:class:`~.ik.WholeBodyIK`; the DLS baseline has no avoidance). None: the start only.

    The fingers are not the IK's: the control tick maps the finger slave's motors to
    the finger joints through the robot profile's hand map.
    """

    frame: str
    position: np.ndarray
    rotation: np.ndarray | None = None
    limit_from: np.ndarray | None = None


@dataclass(frozen=True)
class IKSettings:
    """Weights and timing of the IK.

    Attributes:
        dt: Control period [s]; velocity limits bound each step to v_max * dt.
        position_weight: Weight of the hand position task [1/m^2].
        orientation_weight: Weight of the hand orientation task [1/rad^2]; soft against position.
        posture_weight: Weight pulling torso and arm towards the nominal posture.
        side: The arm the CDS drives, by its name in the robot profile ("": the profile's first).
        avoid: Keep the arm's parts out of the rest of the body and the table (the profile's
            ``[body]`` and scene; :mod:`~cds_service.kinematics.avoidance`): hard constraints of the QP.
        body_margin: Gap [m] kept between the arm's parts and the rest of the body.
        table_margin: Gap [m] kept between the arm's parts and the table's top.
        table: The profile's scene table is there (False: only the body is kept out of).
    """

    dt: float = 0.005
    position_weight: float = 1000.0
    orientation_weight: float = 0.1
    posture_weight: float = 1e-5
    side: str = ""
    avoid: bool = True
    body_margin: float = 0.01
    table_margin: float = 0.01
    table: bool = True

    def __post_init__(self):
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ParameterError(f"dt must be a positive number of seconds, got {self.dt!r}")
        for name in ("position_weight", "orientation_weight", "posture_weight", "body_margin", "table_margin"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ParameterError(f"{name} must be finite and >= 0, got {value!r}")
        if not isinstance(self.side, str):
            raise ParameterError(f"side must be an arm's name in the robot profile, got {self.side!r}")


@dataclass(frozen=True)
class IKStatus:
    """Outcome of one IK tick.

    Attributes:
        ok: The QP solved (False: the previous command was held).
        frame: The controlled frame.
        message: Empty, or why the command was held or adjusted.
        position_error: Distance [m] from the controlled frame to its target after the step.
        orientation_error: Angle [rad] between the frame's orientation and its target (0 if none).
        keeping_out: The pairs of the profile's body parts the step was held back by to keep its
            margins (``"<part>/<part>"``, ``"<part>/table"``): empty when nothing was in the way.
    """

    ok: bool
    frame: str
    message: str = ""
    position_error: float = 0.0
    orientation_error: float = 0.0
    keeping_out: tuple[str, ...] = ()
