"""What a control tick asks of the whole-body IK: a hand frame's goal (no placo here)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["HandGoal"]


@dataclass(frozen=True, eq=False)
class HandGoal:
    """The hand's goal for one IK step, in the world frame.

    Attributes:
        frame: The hand's frame kind (``palm``, ``power``, ``pinch``) or a frame name.
        position: Where the frame should be [m], shape (3,).
        rotation: Its orientation (3x3), or None to leave it free.

    The fingers are not the IK's: the control tick maps the finger slave's motors to
    the finger joints through the robot profile's hand map.
    """

    frame: str
    position: np.ndarray
    rotation: np.ndarray | None = None
