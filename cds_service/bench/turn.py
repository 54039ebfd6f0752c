"""``cds bench turn``: the shortest palm-down to palm-up turn the joint velocity limits allow.

The catch (``falling_object``) needs the palm turned over before the ball arrives. This
measures what the arm itself allows, with no CDS in the way: at a catch point of the
scenario (the power-grasp frame 3 cm above where the ball rested, randomised as the
scenario places it), the whole-body IK first settles palm down, then is asked for palm
up at the same point, one control period at a time under the joint velocity limits
(the robot's URDF, named by its profile), until the orientation error is below 0.02 rad.

Two figures per placement:

- ``ik_s``: the IK's own time (ticks x period), each tick as far as its QP and the
  velocity limits let it go;
- ``optimal_s``: the time-optimal timing of the same joint path, sum over its steps of
  max_j |dq_j| / v_max_j: no controller following that path can turn faster;

and the joint that bounds it (the one whose limit sets most steps), and the time to
within 30 deg of palm up (the scenario's "palm up" mark). Figures depend only on the
robot model and the IK's QP, not on a learned model.
"""

from __future__ import annotations

import math

import numpy as np

from ..kinematics.ik import IKSettings, WholeBodyIK
from ..kinematics.profile import load_profile

__all__ = ["run", "format_report", "palm_up"]

_BALL_R = 0.02  # the simulation's ball (cds_service.sim.world.OBJECTS)
#: Half a turn about the palm frame's x axis (along the fingers): palm down to palm up.
_TURN_OVER = np.diag([1.0, -1.0, -1.0])


def palm_up(palm_down: np.ndarray) -> np.ndarray:
    """The palm frame turned over about the fingers' axis: palm up where ``palm_down`` faces down."""
    return palm_down @ _TURN_OVER


def _palm_from_up_deg(R: np.ndarray) -> float:
    normal = -R[:, 2]  # the palm faces along the frame's -z
    return math.degrees(math.acos(max(-1.0, min(1.0, float(normal[2])))))


def run(placements: int = 10, dt: float = 0.01, random_state: int = 0, max_s: float = 4.0, profile=None) -> dict:
    """Turn the palm over at ``placements`` catch points of ``profile``'s scene; per-placement figures and their range."""
    prof = load_profile(profile)
    scene = prof.scene
    down, up = scene.palm_down, palm_up(scene.palm_down)
    ik = WholeBodyIK(IKSettings(dt=dt), profile=prof)
    names = ik.description.joint_names
    v_max = ik.description.velocity
    rng = np.random.default_rng(random_state)
    rows = []
    for _ in range(placements):
        z = scene.table_top_z + scene.stand_height + _BALL_R
        rest = np.array([rng.uniform(*scene.object_x), rng.uniform(*scene.object_y), z])
        catch = rest + np.array([0.0, rng.uniform(-0.07, 0.07), 0.03])
        ik.reset(ik.nominal)
        for _ in range(400):
            q, status = ik.tick(catch, down, "power")
        path, up_s = [q], None
        for k in range(int(max_s / dt)):
            q, status = ik.tick(catch, up, "power")
            path.append(q)
            if up_s is None and _palm_from_up_deg(ik.frame_pose(ik.frame_name("power"))[1]) <= 30.0:
                up_s = (k + 1) * dt
            if status.orientation_error < 0.02:
                break
        P = np.array(path)
        steps = np.abs(np.diff(P, axis=0)) / v_max
        bound = np.bincount(np.argmax(steps, axis=1), minlength=len(names))
        rows.append(
            {
                "catch_m": catch.round(4).tolist(),
                "ik_s": len(path[1:]) * dt,
                "optimal_s": float(steps.max(axis=1).sum()),
                "palm_up_30deg_s": up_s,
                "bound_by": names[int(np.argmax(bound))],
                "position_error_m": status.position_error,
                "orientation_error_rad": status.orientation_error,
            }
        )
    spans: dict[str, list | None] = {
        k: [min(r[k] for r in rows), max(r[k] for r in rows)] for k in ("ik_s", "optimal_s")
    }
    ups = [r["palm_up_30deg_s"] for r in rows if r["palm_up_30deg_s"] is not None]
    spans["palm_up_30deg_s"] = [min(ups), max(ups)] if ups else None
    return {"placements": rows, "range": spans, "dt": dt, "random_state": random_state}


def format_report(result: dict) -> str:
    """The figures as text: one line per placement and the range."""
    lines = [f"{'catch point [m]':<28}{'IK [s]':>8}{'optimal [s]':>13}{'30 deg [s]':>12}  bounded by"]
    for r in result["placements"]:
        up = "-" if r["palm_up_30deg_s"] is None else f"{r['palm_up_30deg_s']:.2f}"
        lines.append(f"{str(r['catch_m']):<28}{r['ik_s']:>8.2f}{r['optimal_s']:>13.2f}{up:>12}  {r['bound_by']}")
    rg = result["range"]
    up = rg["palm_up_30deg_s"]
    lines.append(
        f"palm down -> palm up: {rg['optimal_s'][0]:.2f}-{rg['optimal_s'][1]:.2f} s at the velocity limits"
        f" (the IK: {rg['ik_s'][0]:.2f}-{rg['ik_s'][1]:.2f} s"
        + (f"; within 30 deg of palm up after {up[0]:.2f}-{up[1]:.2f} s)" if up else ")")
    )
    return "\n".join(lines)
