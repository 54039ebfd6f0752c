"""The status record of a state: what a monitor, a client or a recording reads of the loop."""

from __future__ import annotations

from typing import Any

from .state import LoopState

__all__ = ["status_record"]


def status_record(s: LoopState, compute_ms: float, recomputed: bool = False, advanced: bool = False) -> dict:
    """The status record of state ``s``; ``compute_ms`` is the previous tick's compute time, as documented.

    Plain Python values, as the published JSON has them (vectors are lists), so a caller of
    :meth:`~.loop.ControlLoop.tick` reads the same record a subscriber decodes.
    """
    ctrl = s.controller
    robot = s.robot
    status: dict[str, Any] = {
        "tick": s.tick_count,
        "time": robot.time if robot else None,
        "phase": s.phase,
        "grasp": ctrl.grasp,
        "coupled": ctrl.mode == "coupled",
        "mode": ctrl.mode,
        "alpha": s.alpha_beta[0],
        "beta": s.alpha_beta[1],
        "explicit_step": ctrl.explicit if ctrl.mode == "coupled" else None,
        "perturbations": ctrl.n_perturbations,
        "watchdog": s.phase == "holding",
        "rejected": s.rejected,
        "compute_ms": compute_ms,
        "recomputed": recomputed,
        "advanced": advanced,
        "target": None if s.target_world is None else s.target_world.tolist(),
        "target_seq": s.applied_seqs[0],
        "grasp_seq": s.applied_seqs[1],
        "state_seq": robot.seq if robot else None,
        "state_epoch": robot.epoch if robot else None,
        "restarts": s.restarts,
        "faults": s.faults,
        "blocked": s.blocked if s.phase == "blocked" else None,
        "stalled": s.stalled if s.phase == "reaching" else None,
        "teleop": None
        if s.teleop is None
        else {"closure": s.teleop.closure, "stale": s.teleop.stale, "position": s.teleop.position.tolist()},
    }
    if ctrl.started:
        cds = ctrl.state
        status.update(
            xi_m=cds.xi_m.tolist(),
            xi_s={"fingers": cds.xi_s[0].tolist(), "orientation": cds.xi_s[1].tolist()},
            converged=cds.converged,
            hand_speed=ctrl.mean_hand_speed,
        )
    if s.last_ik is not None:
        ik = s.last_ik
        status["ik"] = {
            "ok": ik.ok,
            "position_error_m": ik.position_error,
            "orientation_error_rad": ik.orientation_error,
            "message": ik.message,
            "keeping_out": list(getattr(ik, "keeping_out", ())),
        }
    return status
