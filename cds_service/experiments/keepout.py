"""``cds bench keepout``: targets all over the workspace, into the body and the table, sent to the running service.

Each target is sent from the home posture to the real service (lockstep, over Zenoh) driving the
PyBullet client, in a fresh world with the objects parked, and followed for ``seconds`` of simulated
time. Per target it records whether the service refused it and why, how close every commanded
posture came to the rest of the body and to the table (the profile's ``[body]`` capsules of the
reaching arm against the other parts and against the table's box, as
:class:`~cds_service.kinematics.avoidance.Avoidance` measures them), the largest contact force between the robot and
the table in the physics (and the link pressing hardest then), whether the robot still pressed on
it at the end, and how far the hand (the frame the IK drives for the service's grasp) ended from
the target.

The targets (:func:`targets`) come from the profile and the service's configuration, so every robot
gets its own: a 3 x 3 x 3 grid over the workspace box, its corners, two points outside it, each body
part's centre and a point a centimetre outside it, points behind the trunk and above its head, the
scene's objects mirrored across the robot's midline, and points on, just above and below the table's
top. Each taken target ends reached, or in phase ``blocked`` with the service's reason (kept out of
the body and the table, or out of reach), or neither (still reaching at the end); docs/safety.md.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from ..cds.grasp_set import GraspSet
from ..kinematics.avoidance import LINEARISATION_TOL_M, Avoidance
from .rig import SimRig

__all__ = ["targets", "run", "markdown"]

#: A contact force [N] between the robot and the table above this counts as touching it (at the end: pressing on it).
PRESSING_N = 1.0
#: The hand counts as at its target within this [m].
REACHED_M = 0.01


def targets(rig: SimRig) -> list[tuple[str, np.ndarray]]:
    """The named targets of the module docstring, for the rig's robot and configuration."""
    svc, loop = rig.config.service, rig.loop
    lo, hi = np.array(svc.workspace_min), np.array(svc.workspace_max)
    scene = loop.profile.scene
    out: list[tuple[str, np.ndarray]] = []
    for k, f in enumerate(itertools.product((0.15, 0.5, 0.85), repeat=3)):
        out.append((f"grid {k}", lo + np.array(f) * (hi - lo)))
    for k, corner in enumerate(itertools.product(*zip(lo, hi, strict=True))):
        out.append((f"corner {k}", np.array(corner)))
    out += [("outside +x", hi + [0.1, 0.0, 0.0]), ("outside -z", lo - [0.0, 0.0, 0.1])]
    keep = loop.setup.keep_out
    body = keep.body if keep is not None else None
    arm = loop.arm.name
    if body is not None:
        for c in body.capsules():
            if c.arm == arm:
                continue
            centre = (c.a + c.b) / 2.0
            out.append((f"in {c.name}", centre))
            side = np.array([-1.0, 0.0, 0.0]) if c.arm is None else np.array([0.0, 0.0, 1.0])
            out.append((f"1 cm outside {c.name}", centre + side * (c.radius + 0.01)))
        trunk = [c for c in body.capsules() if c.arm is None]
        if trunk:
            top = max(trunk, key=lambda c: max(c.a[2], c.b[2]))
            out.append(("behind the trunk", (trunk[0].a + trunk[0].b) / 2.0 + [0.15, 0.0, 0.0]))
            out.append(("above the head", np.maximum(top.a, top.b) + [0.0, 0.0, top.radius + 0.05]))
    (cx, cy), top_z = scene.table_centre, scene.table_top_z
    ox, oy = sum(scene.object_x) / 2.0, sum(scene.object_y) / 2.0
    z_object = top_z + scene.stand_height + 0.02
    out += [
        ("an object's place", np.array([ox, oy, z_object])),
        ("across the midline", np.array([ox, -oy, z_object])),
        ("on the table top", np.array([cx, cy, top_z])),
        ("1 cm above the table", np.array([cx, cy, top_z + 0.01])),
        ("5 cm above the table", np.array([cx, cy, top_z + 0.05])),
        ("under the table", np.array([cx, cy, top_z - 0.1])),
    ]
    return out


def _one(rig: SimRig, keep: Avoidance | None, name: str, target: np.ndarray, seconds: float) -> dict:
    client, loop = rig.client, rig.loop
    world = client.fresh_world()
    world.park_all()
    world.reset_robot(world.description.home())
    client.drain(client.errors)
    row: dict = {"target": name, "position": np.round(target, 4).tolist()}
    if not (client.send_reset() and client.send_target(target.tolist())):
        errors = [e for e in client.drain(client.errors) if e.get("key", "").endswith("/target")]
        row["refused"] = errors[-1]["reason"] if errors else "not acknowledged"
        return row
    body_gap, body_part, table_gap, force = np.inf, "", np.inf, 0.0
    last_force, link = 0.0, None
    own_force, own_link = 0.0, None  # the robot against itself: the pairs the physics collides (docs/robot.md)
    for _ in range(int(round(seconds / client.dt))):
        client.exchange()
        if keep is not None:
            g = keep.gaps(world.command)
            if g.body < body_gap:
                body_gap, body_part = g.body, "" if g.body_pair is None else g.body_pair[1]
            table_gap = min(table_gap, g.table)
        touching = world.contacts(world.table, world.robot)
        last_force = sum(touching.values())
        if last_force > force:
            force, link = last_force, max(touching.items(), key=lambda kv: kv[1])[0]
        own = world.contacts(world.robot, world.robot)
        if (own_now := sum(own.values())) > own_force:
            own_force, own_link = own_now, max(own.items(), key=lambda kv: kv[1])[0]
    setup = loop.setup
    hand = world.link_position(setup.hand_frames[setup.frame_kind(loop.controller.grasp)])  # the frame the IK drives
    row.update(
        refused=None,
        body_gap_m=None if not np.isfinite(body_gap) else body_gap,
        body_part=body_part or None,
        table_gap_m=None if not np.isfinite(table_gap) else table_gap,
        table_force_max_n=force,
        table_link=link,
        body_force_max_n=own_force,
        body_link=own_link,
        pressing_at_end=last_force > PRESSING_N,
        hand_error_m=float(np.linalg.norm(hand - target)),
        phase=loop.phase,
        blocked=loop.state.blocked if loop.phase == "blocked" else None,
    )
    return row


def _measure(rig: SimRig) -> Avoidance | None:
    """The yardstick: the reaching arm's capsules against the rest of the body and the table's box, as the IK keeps them."""
    setup = rig.loop.setup.keep_out
    if setup is None or setup.body is None:
        return None
    ik, scene = rig.config.ik, rig.loop.profile.scene if rig.config.service.scene_table else None
    return Avoidance(setup.body, rig.loop.arm.name, [], ik.body_margin_m, scene, ik.table_margin_m)


def run(model, robot: str = "icub", seconds: float = 5.0, names=None, progress=print, avoid: bool = True) -> dict:
    """Every target of :func:`targets` (or those named in ``names``) against a fresh service; the rows and the margins.

    ``model`` is a grasp set or its file; ``avoid`` false runs the IK without its avoidance.
    """
    grasp_set = model if isinstance(model, GraspSet) else GraspSet.load(Path(model))
    rig = SimRig(grasp_set, "coupled", overrides={"robot.profile": robot, "ik.avoid": avoid})
    try:
        chosen = [(n, p) for n, p in targets(rig) if names is None or n in names]
        keep = _measure(rig)
        rows = []
        for n, p in chosen:
            rows.append(_one(rig, keep, n, p, seconds))
            progress(_line(rows[-1]))
        svc = rig.config.service
        return {
            "robot": robot,
            "seconds": seconds,
            "body_margin_m": svc.body_margin_m,
            "table_margin_m": svc.table_margin_m,
            "avoid": rig.config.ik.avoid,
            "ik_body_margin_m": rig.config.ik.body_margin_m,
            "ik_table_margin_m": rig.config.ik.table_margin_m,
            "rows": rows,
        }
    finally:
        rig.close()


def _mm(x) -> str:
    return "-" if x is None else f"{1e3 * x:.0f}"


def _line(r: dict) -> str:
    if r.get("refused"):
        return f"{r['target']:<24} refused: {r['refused']}"
    return (
        f"{r['target']:<24} {r.get('blocked') or r.get('phase')}; hand {_mm(r['hand_error_m'])} mm off; body gap {_mm(r['body_gap_m'])} mm"
        f" ({r['body_part']}); table gap {_mm(r['table_gap_m'])} mm; table force max {r['table_force_max_n']:.0f} N"
        f" ({r['table_link'] or '-'}); body force max {r['body_force_max_n']:.0f} N ({r['body_link'] or '-'})"
        + ("; pressing at the end" if r["pressing_at_end"] else "")
    )


def markdown(result: dict) -> str:
    """The rows as a markdown page, with the counts that issue 43's targets are about first."""
    rows = result["rows"]
    taken = [r for r in rows if not r.get("refused")]
    bm, tm = result["ik_body_margin_m"], result["ik_table_margin_m"]
    tol = LINEARISATION_TOL_M
    near_body = [r for r in taken if r["body_gap_m"] is not None and r["body_gap_m"] < bm - tol]
    near_table = [r for r in taken if r["table_gap_m"] is not None and r["table_gap_m"] < tm - tol]
    reached = [r for r in taken if r["hand_error_m"] <= REACHED_M]
    blocked = [r for r in taken if r["hand_error_m"] > REACHED_M and r.get("phase") == "blocked"]
    neither = [r for r in taken if r["hand_error_m"] > REACHED_M and r.get("phase") != "blocked"]
    pressing = [r for r in taken if r["pressing_at_end"]]
    touching = [r for r in taken if r["table_force_max_n"] > PRESSING_N]
    on_itself = [r for r in taken if r["body_force_max_n"] > PRESSING_N]
    by_link: dict[str, int] = {}
    for r in touching:
        by_link[r["table_link"]] = by_link.get(r["table_link"], 0) + 1
    lines = [
        f"# Targets into the body and the table: {result['robot']}",
        "",
        f"Written by `cds bench keepout --robot {result['robot']}{'' if result['avoid'] else ' --no-avoid'}`"
        f" ({len(rows)} targets, each from the home"
        f" posture for {result['seconds']:g} s of simulated time, the service in lockstep with the PyBullet client;"
        " the body as the profile's capsules, docs/safety.md). The IK's avoidance is"
        f" {'on' if result['avoid'] else 'off'}; its margins {1e3 * bm:.0f} mm to the body and {1e3 * tm:.0f} mm to"
        f" the table, kept to {1e3 * tol:.1f} mm (its rows are linearised); a target is refused within"
        f" {1e3 * result['body_margin_m']:.0f} mm of the body or {1e3 * result['table_margin_m']:.0f} mm of the table top.",
        "",
        f"- refused: {len(rows) - len(taken)} of {len(rows)}, each with its reason;",
        f"- taken: {len(taken)}; reached within {1e3 * REACHED_M:.0f} mm: {len(reached)}; ended blocked, with the"
        f" service's reason: {len(blocked)}; neither (still on the way at the end): {len(neither)};",
        f"- taken with a commanded posture closer than {1e3 * (bm - tol):.1f} mm to the rest of the body: {len(near_body)};",
        f"- taken with a commanded posture closer than {1e3 * (tm - tol):.1f} mm to the table top (below 0: into it):"
        f" {len(near_table)};",
        f"- the robot touching the table (over {PRESSING_N:g} N) at some tick: {len(touching)}"
        + (f" (pressing hardest: {', '.join(f'{k} {v}' for k, v in sorted(by_link.items()))})" if by_link else "")
        + ";",
        f"- the robot still pressing on the table (over {PRESSING_N:g} N) at the end: {len(pressing)};",
        f"- the robot touching its own body in the physics (over {PRESSING_N:g} N) at some tick: {len(on_itself)}.",
        "",
        "| target | position [m] | refused | end | hand off [mm] | body gap [mm] (part) | table gap [mm]"
        " | table force max [N] (link) | pressing at the end | body force max [N] (link) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r.get("refused"):
            lines.append(f"| {r['target']} | {r['position']} | {r['refused']} | | | | | | | |")
            continue
        lines.append(
            f"| {r['target']} | {r['position']} | no | {r.get('blocked') or r.get('phase')} | {_mm(r['hand_error_m'])}"
            f" | {_mm(r['body_gap_m'])}"
            f" ({r['body_part'] or '-'}) | {_mm(r['table_gap_m'])} | {r['table_force_max_n']:.0f}"
            f" ({r['table_link'] or '-'}) |"
            f" {'yes' if r['pressing_at_end'] else 'no'} | {r['body_force_max_n']:.0f} ({r['body_link'] or '-'}) |"
        )
    return "\n".join(lines) + "\n"
