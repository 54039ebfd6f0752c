"""A demonstration in its grasp's goal frame: the states the CDS of that grasp is learned on.

For a trial with hand position p, hand rotation R_h, fingers q, target position p_T and
target rotation R_T, and a grasp with final fingers q_final and palm rotation R_rel:

    xi_m = p - p_T                        (master: the hand relative to the target)
    xi_f = q - q_final                    (finger slave)
    xi_o = log((R_T R_rel)^T R_h)         (orientation slave, a rotation vector)

All three are 0 at the grasp (``docs/demonstrations.md``).
"""

from __future__ import annotations

import numpy as np

from .rotations import log_so3, quat_to_matrix

__all__ = ["goal_frame_trial"]


def goal_frame_trial(trial, final_fingers, palm_rotation, upto=None):
    """(t, xi_m, xi_f, xi_o) of ``trial`` (its first ``upto`` samples; all by default)."""
    sl = slice(None, upto)
    Rt = quat_to_matrix(trial.target_quat[sl])
    Rh = quat_to_matrix(trial.hand_quat[sl])
    xi_m = trial.hand_pos[sl] - trial.target_pos[sl]
    xi_f = trial.fingers[sl] - final_fingers
    xi_o = np.array([log_so3((rt @ palm_rotation).T @ rh) for rt, rh in zip(Rt, Rh, strict=True)])
    return trial.t[sl], xi_m, xi_f, xi_o
