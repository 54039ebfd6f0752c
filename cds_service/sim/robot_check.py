"""``cds robot --check PROFILE``: does a robot profile describe a robot this package can drive?

Each check loads the robot the way a part of the package does and reports what it
found, so that a profile written for a new robot fails here, with the file and the key,
and not in the middle of a trial:

1. the profile reads (every key present and valid);
2. the URDF has every joint and frame the profile names (plain XML, as the service reads it);
3. Pinocchio builds the model and finds the frames and the fingertip links;
4. placo builds the IK of each arm (the chain to its hand frames);
5. PyBullet loads the robot with the driven arm, finds the fingertip and held links;
6. from the home posture the IK takes the hand, palm down, to the scene's start and to
   the objects' region (its corners and centre), within :data:`REACH_TOLERANCE_M`;
7. the aperture grows as the hand opens: for every grasp, open against closed, across
   both the pinch and the power measures;
8. the body's parts (``[body]``): their frames exist, no two that do not meet at a joint
   overlap at the home posture, and the scene's objects and the hand's starts are clear of
   the body (but the default arm's own parts: the scene is that arm's) and the table by the
   service's default margins (a target there would be refused).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CDSError
from ..kinematics.profile import RobotProfile, load_profile
from ..kinematics.robot_model import load_description, resolved_urdf_text

__all__ = ["Check", "check_profile", "REACH_TOLERANCE_M"]

#: The hand must end within this distance [m] of each reach target.
REACH_TOLERANCE_M = 0.01
_REACH_TICKS = 600


@dataclass(frozen=True)
class Check:
    """One check's outcome: its name, whether it passed, and what it found."""

    name: str
    ok: bool
    detail: str


def check_profile(profile: str | Path | RobotProfile) -> list[Check]:
    """Run the checks of the module docstring on ``profile``; stops at the first that fails to load."""
    from .scenarios import scenario_params

    out: list[Check] = []
    try:
        prof = load_profile(profile)
        for scenario in prof.scene.scenarios:  # the robot's own scenario defaults, as a trial takes them
            scenario_params(scenario, prof.scene)
        out.append(Check("profile", True, f"{prof.path}: robot {prof.name!r}, arms {list(prof.arms)}"))
        desc = load_description(prof)
        out.append(Check("urdf", True, f"{prof.urdf.name}: {desc.n_joints} movable joints, frames and joints present"))
    except CDSError as exc:
        return [*out, Check("profile" if not out else "urdf", False, str(exc))]
    for name, fn in (("pinocchio", _pinocchio), ("placo", _placo), ("pybullet", _pybullet)):
        try:
            out.append(Check(name, True, fn(prof)))
        except Exception as exc:  # noqa: BLE001 - a library's failure on a user's robot is the check's finding
            out.append(Check(name, False, f"{type(exc).__name__}: {exc}"))
            return out
    for name, checks in (("reach", _reaches), ("aperture", _apertures), ("body", _body)):
        try:
            out += checks(prof)
        except Exception as exc:  # noqa: BLE001 - as above
            out.append(Check(name, False, f"{type(exc).__name__}: {exc}"))
    return out


def _pinocchio(prof: RobotProfile) -> str:
    import pinocchio as pin

    model = pin.buildModelFromXML(resolved_urdf_text(prof))
    links = [link for arm in prof.arms.values() for link in (*arm.frames.values(), *arm.aperture.tip_links())]
    missing = [link for link in links if not model.existFrame(link)]
    if missing:
        raise CDSError(f"pinocchio's model has no frames {missing}")
    return f"nq {model.nq}, {len(set(links))} hand frames and fingertip links found"


def _placo(prof: RobotProfile) -> str:
    from ..kinematics.ik import IKSettings, WholeBodyIK

    for arm in prof.arms.values():
        WholeBodyIK(IKSettings(side=arm.name), profile=prof)  # raises on a chain placo cannot load
    return "; ".join(
        f"arm {a.name!r}: {len(a.joints)} joints, {len(a.constraints)} extra constraint(s)" for a in prof.arms.values()
    )


def _pybullet(prof: RobotProfile) -> str:
    from .world import SimWorld

    world = SimWorld(profile=prof)
    try:
        links = [world.arm.held_link, *world.arm.aperture.tip_links()]
        for link in links:
            world.link_pose(link)  # KeyError names an unknown link
        return f"{len(world.joint_ids)} joints simulated, {len(links)} hand links found"
    finally:
        world.close()


def _reaches(prof: RobotProfile) -> list[Check]:
    """From home, palm down, to the scene's start and to the corners and centre of the objects' region."""
    from ..kinematics.ik import IKSettings, WholeBodyIK

    scene = prof.scene
    z = scene.table_top_z + scene.stand_height + 0.02
    xs, ys = scene.object_x, scene.object_y
    points = [(x, y, z) for x in xs for y in ys] + [(sum(xs) / 2, sum(ys) / 2, z)]
    out = []
    for arm in prof.arms.values():
        worst, where = 0.0, None
        ik = WholeBodyIK(IKSettings(dt=0.01, side=arm.name), profile=prof)
        for p in points:
            for goal in (np.array(p) + scene.start_offset, np.array(p)):
                ik.reset(ik.nominal)  # each target from the home posture
                for _ in range(_REACH_TICKS):
                    _, status = ik.tick(goal, scene.palm_down, "power")
                if status.position_error > worst:
                    worst, where = status.position_error, goal
        ok = worst <= REACH_TOLERANCE_M
        detail = f"arm {arm.name!r}: {2 * len(points)} targets, worst {1000 * worst:.1f} mm short"
        if not ok and where is not None:
            detail += f" at {np.round(where, 3).tolist()} (tolerance {1000 * REACH_TOLERANCE_M:g} mm)"
        out.append(Check("reach", ok, detail))
    return out


def _body(prof: RobotProfile) -> list[Check]:
    """The body's parts apart at home, and the scene's targets clear of them and of the table."""
    from ..config import ServiceSection
    from ..kinematics.body import Body, below_table

    if not prof.body:
        return [Check("body", True, "no [body]: no target is refused for being inside the robot")]
    body, scene, svc = Body(prof), prof.scene, ServiceSection()
    overlaps = [f"{a} and {b} by {-1e3 * gap:.1f} mm" for a, b, gap in body.nearest_pairs() if gap <= 0.0]
    out = [
        Check(
            "body",
            not overlaps,
            f"{len(body.names)} parts; "
            + ("overlap at home: " + "; ".join(overlaps) if overlaps else "none overlaps another at home"),
        )
    ]
    z = scene.table_top_z + scene.stand_height + 0.02
    points = [np.array([x, y, z]) for x in scene.object_x for y in scene.object_y]
    points += [p + scene.start_offset for p in points]
    for arm in (prof.arm(),):  # the scene is the default arm's (the iCub's is in front of its right arm)
        inside = [
            (np.round(p, 3).tolist(), part[0])
            for p in points
            if (part := body.part_at(p, margin=svc.body_margin_m, arm=arm.name)) is not None
        ]
        low = [np.round(p, 3).tolist() for p in points if below_table(scene, p, svc.table_margin_m)]
        ok = not inside and not low
        detail = f"arm {arm.name!r}: the scene's {len(points)} targets clear of the body and the table"
        if not ok:
            detail = f"arm {arm.name!r}: scene targets refused: inside {inside}, below the table top {low}"
        out.append(Check("body", ok, detail))
    return out


def _aperture_at(model, data, arm, motors, kind: str) -> float:
    """The arm's aperture [m] of ``kind`` at finger ``motors``, everything else at Pinocchio's neutral posture."""
    import pinocchio as pin

    q = pin.neutral(model)
    q[[model.joints[model.getJointId(j)].idx_q for j in arm.hand.joints]] = arm.hand.to_joints(motors)
    pin.framesForwardKinematics(model, data, q)

    def pose(link: str):
        T = data.oMf[model.getFrameId(link, pin.BODY)]  # a joint may share a link's name
        return T.translation.copy(), T.rotation.copy()

    return arm.aperture.measure(kind, pose, pose(arm.frame("power")))


def _apertures(prof: RobotProfile) -> list[Check]:
    """Every grasp's aperture, open against closed, in both measures (Pinocchio's forward kinematics)."""
    import pinocchio as pin

    model = pin.buildModelFromXML(resolved_urdf_text(prof))
    data = model.createData()
    out = []
    for arm in prof.arms.values():
        rows, ok = [], True
        for label, g in prof.grasps.items():
            for kind in ("pinch", "power"):
                a_open, a_closed = (_aperture_at(model, data, arm, m, kind) for m in (g.open, g.closed))
                ok = ok and a_open > a_closed + 1e-3
                rows.append(f"{label} {kind} {1000 * a_closed:.0f}->{1000 * a_open:.0f} mm")
        out.append(Check("aperture", ok, f"arm {arm.name!r}, closed->open: " + ", ".join(rows)))
    return out
