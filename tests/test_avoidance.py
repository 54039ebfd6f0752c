"""The IK keeps the reaching arm out of the rest of the body and the table (kinematics/avoidance.py, ik.py)."""

import numpy as np
import pytest

pytest.importorskip("placo")

from cds_service.config import load_config  # noqa: E402
from cds_service.kinematics.avoidance import Avoidance  # noqa: E402
from cds_service.kinematics.body import Body, nearest_candidates  # noqa: E402
from cds_service.kinematics.ik import IKSettings, WholeBodyIK  # noqa: E402
from cds_service.kinematics.profile import load_profile  # noqa: E402
from cds_service.service.control.loop import ControlLoop  # noqa: E402
from cds_service.service.protocol import encode_joint_state, encode_json  # noqa: E402

# Targets the iCub's right palm cannot take without the arm going into the body or the table (issue 43).
INTO = {
    "torso": [0.05, -0.10, 0.10],
    "chest, low": [-0.02, 0.0, -0.05],
    "table": [-0.42, 0.18, -0.1],
    "left arm": [0.05, -0.15, 0.35],
    "hips": [-0.055, -0.045, -0.2875],  # the keepout census's grid 18: the forearm onto the lap belt
}


@pytest.fixture(scope="module")
def icub_avoidance():
    prof = load_profile("icub")
    body = Body(prof)
    qp = body.description.groups(prof.arm("r"))["qp"]
    return Avoidance(body, "r", qp, 0.01, prof.scene, 0.01, trigger=10.0)  # every row active


def _all_gaps(av: Avoidance, q) -> np.ndarray:
    """Every row's gap at ``q``, from the capsules: each pair's five candidates, then five points along each arm part to the table."""
    ends = av.body.ends(q)
    out = []
    for i, j in av.pairs:
        radii = av.body.shapes[i].radius + av.body.shapes[j].radius
        out += [dist - radii for _, _, dist in nearest_candidates(*ends[i], *ends[j])]
    table = {(i, k): g for i, k, g, _ in av._table_gaps(ends)}
    out += [table[(i, k)] for i in av.mine for k in range(5)]
    return np.array(out)


def test_the_rows_are_the_gaps_first_order_change_with_the_joints(icub_avoidance):
    """Each row's gradient against finite differences of the capsules' gaps, at a posture with the hand over the table."""
    av = icub_avoidance
    desc = av.body.description
    ik = WholeBodyIK(IKSettings(dt=0.01, side="r", avoid=False))
    for _ in range(300):
        q, _ = ik.tick(np.array([-0.40, 0.16, -0.03]), None, "palm")
    q[av.joints] += np.random.default_rng(3).normal(0.0, 0.05, len(av.joints))
    q = desc.clip(q)
    rows = av.rows(q)
    G, h = rows.G, rows.h
    gaps = _all_gaps(av, q)
    assert rows.active == int(np.sum(np.isfinite(gaps))) > 5 * len(av.pairs)
    np.testing.assert_allclose(av.row_gaps(q)[np.isfinite(gaps)], gaps[np.isfinite(gaps)])
    numeric = np.zeros_like(G)
    for k, idx in enumerate(av.joints):
        q2 = q.copy()
        q2[idx] += 1e-6
        numeric[:, k] = (_all_gaps(av, q2) - gaps) / 1e-6
    rows = np.isfinite(gaps)
    assert np.all(G[~rows] == 0.0) and np.all(h[~rows] == 1.0)  # inactive: 0 <= 1
    np.testing.assert_allclose(-G[rows], numeric[rows], atol=1e-5)
    # At the posture itself a row's slack is the gap less what it asks for: the margin, or 2 mm more than a gap inside it.
    x = q[av.joints]
    wanted = np.minimum(0.01, gaps[rows] + av.recovery)
    np.testing.assert_allclose(h[rows] - G[rows] @ x, gaps[rows] - wanted, atol=1e-12)


def test_the_pairs_leave_out_parts_that_meet_at_a_joint_and_the_other_arms_own_pairs(icub_avoidance):
    pairs = {tuple(sorted(n.split("/"))) for n in icub_avoidance.row_names if not n.endswith("/table")}
    assert ("r_forearm", "torso") in pairs and ("r_hand", "r_upper_arm") in pairs and ("head", "r_hand") in pairs
    assert ("r_upper_arm", "torso") in pairs  # from 5 cm down its shoulder's centre: it swings in front of the chest
    assert ("r_forearm", "waist") in pairs and ("torso", "waist") not in pairs  # the waist meets the torso
    assert ("r_forearm", "r_hand") not in pairs and ("l_forearm", "l_hand") not in pairs
    # One hand's parts close on each other: the palm, the phalanges and the forearm that carries them.
    hand = [
        ("r_hand", "r_thumb_3"),
        ("r_index_3", "r_thumb_3"),
        ("r_forearm", "r_little_1"),
        ("r_index_1", "r_index_3"),
    ]
    assert not [p for p in hand if tuple(sorted(p)) in pairs]
    assert ("r_index_3", "r_upper_arm") in pairs and ("l_hand", "r_thumb_3") in pairs


@pytest.mark.parametrize("name", list(INTO))
def test_no_command_comes_closer_than_the_margins_and_the_status_names_what_held_it(name):
    target = np.array(INTO[name])
    free = WholeBodyIK(IKSettings(dt=0.005, side="r", avoid=False))
    ik = WholeBodyIK(IKSettings(dt=0.005, side="r"))
    assert free.avoidance is None and ik.avoidance is not None
    check = ik.avoidance
    closest_free = closest = np.inf
    held: set[str] = set()
    for _ in range(500):
        q_free, _ = free.tick(target, None, "palm")
        q, status = ik.tick(target, None, "palm")
        assert status.ok, status.message
        g = check.gaps(q_free)
        closest_free = min(closest_free, g.body, g.table)
        g = check.gaps(q)
        closest = min(closest, g.body, g.table)
        held |= set(status.keeping_out)
    assert closest_free < 0.005  # without avoidance this target takes the arm within 5 mm or into them
    assert closest >= 0.01 - 5e-4, closest  # the rows' linearisation: within half a millimetre
    assert held and all("/" in n for n in held)


def test_away_from_the_body_and_the_table_the_commands_are_those_without_avoidance():
    free = WholeBodyIK(IKSettings(dt=0.005, side="r", avoid=False))
    ik = WholeBodyIK(IKSettings(dt=0.005, side="r"))
    target = np.array([-0.3, 0.2, 0.05])
    for _ in range(300):
        q_free, _ = free.tick(target, None, "palm")
        q, status = ik.tick(target, None, "palm")
        np.testing.assert_array_equal(q, q_free)
        assert status.keeping_out == ()
    assert status.position_error < 1e-3


@pytest.mark.parametrize("name", ["table", "torso"])
def test_from_a_measured_posture_lagging_the_last_command_what_the_filter_sends_keeps_the_margins(name):
    """The loop's case: the IK steps from the measured posture, the safety filter from the last command."""
    from cds_service.kinematics.goal import HandGoal

    target = np.array(INTO[name])
    ik = WholeBodyIK(IKSettings(dt=0.005, side="r"))
    desc, idx, step = ik.description, ik._qp_idx, ik._step
    sent = [ik.q]
    rng = np.random.default_rng(7)
    lagging = clipped = 0
    for k in range(400):
        last = sent[-1]
        measured = sent[-1 - min(len(sent) - 1, int(rng.integers(0, 4)))]  # the arm 0 to 3 ticks behind its commands
        start = ik.avoidance.gaps(measured)
        q, status = ik.solve(measured, HandGoal("palm", target, None, last))
        assert status.ok, status.message
        sent.append(desc.limited(q, (last, step)))  # the loop's safety filter clips it joint by joint
        if min(start.body, start.table) < 0.04:  # the rows in play (within their 3 cm trigger of a 1 cm margin)
            lagging += 1
            clipped += bool(np.any(np.abs(q[idx] - last[idx]) > step[idx] + 1e-9))
            g = ik.avoidance.gaps(sent[-1])  # what is sent keeps out of the margins, clipped or not
            assert min(g.body, g.table) >= 0.01 - 5e-4, (k, g)
    assert lagging > 50 and clipped > 0  # the arm spent most of the run near what it keeps out of, clipped at times


def test_from_a_posture_inside_the_margins_each_tick_widens_the_gap_without_a_failed_qp():
    free = WholeBodyIK(IKSettings(dt=0.005, side="r", avoid=False))
    target = np.array(INTO["torso"])
    for _ in range(500):
        q_in, _ = free.tick(target, None, "palm")
    ik = WholeBodyIK(IKSettings(dt=0.005, side="r"), q0=q_in)
    gap = ik.avoidance.gaps(q_in).body
    assert gap < -0.02  # the hand deep in the other arm, the forearm in the torso
    widened = []
    for _ in range(100):
        q, status = ik.tick(target, None, "palm")
        assert status.ok, status.message
        new = ik.avoidance.gaps(q).body
        assert new > gap or new >= 0.01 - 5e-4, (gap, new)
        widened.append(new - gap)
        gap = new
    assert gap >= 0.01 - 5e-4
    # 2 mm a tick where the joints allow it (the hand, far from the shoulder), less by the upper arm's start.
    assert max(widened) >= 0.0015


def test_a_gap_inside_its_margin_is_asked_to_widen_only_by_what_the_joints_steps_allow():
    prof = load_profile("icub")
    body = Body(prof)
    qp = body.description.groups(prof.arm("r"))["qp"]
    free = WholeBodyIK(IKSettings(dt=0.005, side="r", avoid=False))
    for _ in range(300):
        q, _ = free.tick(np.array(INTO["torso"]), None, "palm")
    unbounded = Avoidance(body, "r", qp, 0.01)
    step = np.full(len(qp), 2e-3)  # [rad] a step
    bounded = Avoidance(body, "r", qp, 0.01, step=step)
    gaps = unbounded.row_gaps(q)
    before, after = unbounded.rows(q), bounded.rows(q)
    inside = np.flatnonzero(np.isfinite(before.wanted) & (before.wanted > gaps))  # the rows asked to widen
    assert inside.size
    g = gaps[inside]
    np.testing.assert_allclose(before.wanted[inside], np.minimum(0.01, g + unbounded.recovery))  # 2 mm, to the margin
    allowed = 0.5 * np.abs(after.G[inside]) @ step  # half of what the steps can do, each row alone
    np.testing.assert_allclose(after.wanted[inside], np.minimum(0.01, g + np.minimum(allowed, bounded.recovery)))
    assert np.any(allowed < bounded.recovery)  # a row these steps cannot widen by 2 mm is asked less
    with pytest.raises(ValueError, match="step: one bound per joint"):
        Avoidance(body, "r", qp, 0.01, step=[0.1])


def test_the_panda_keeps_out_of_its_own_base():
    ik = WholeBodyIK(IKSettings(dt=0.005), profile="panda")
    free = WholeBodyIK(IKSettings(dt=0.005, avoid=False), profile="panda")
    base = ik.avoidance.body.capsules()[0]
    assert base.name == "base"
    target = (base.a + base.b) / 2.0 + [0.12, 0.0, 0.0]
    closest, closest_free = np.inf, np.inf
    for _ in range(500):
        q, status = ik.tick(target, None, "palm")
        q_free, _ = free.tick(target, None, "palm")
        assert status.ok, status.message
        closest = min(closest, ik.avoidance.gaps(q).body)
        closest_free = min(closest_free, ik.avoidance.gaps(q_free).body)
    assert closest_free < 0.005 and closest >= 0.01 - 5e-4, (closest_free, closest)


# -- the loop: a reach held back ends in phase blocked ---------------------------------------------------
def _loop(grasp_set, **overrides):
    config = load_config(overrides={"service.rate_hz": 100.0, "service.clock": "lockstep", **overrides}, environ={})
    loop = ControlLoop(grasp_set, config)
    return loop


def _run(loop, q, t, seq, seconds):
    """Tick ``seconds`` with the robot at each command (a kinematic robot); the last (q, t, seq) and the phases seen."""
    phases = []
    for _ in range(int(round(seconds / 0.01))):
        seq += 1
        t += 0.01
        loop.on_joint_state(encode_joint_state(seq, t, q), t)
        out = loop.tick(t)
        if out.command is not None:
            q = out.command
        phases.append(loop.phase)
    return q, t, seq, phases


def test_a_reach_the_body_holds_back_ends_blocked_holding_the_posture_and_a_new_target_goes_on(small_grasp_set):
    loop = _loop(small_grasp_set, **{"ik.body_margin_m": 0.08})  # the arm kept 8 cm from the body
    q, t, seq = loop.ik.nominal, 0.0, 0
    q, t, seq, _ = _run(loop, q, t, seq, 0.02)
    # Taken (3 cm in front of the torso, outside the 2 cm target margin), but the hand cannot get there.
    assert loop.on_target(encode_json({"position": [-0.105, 0.0, 0.1]}), t) is None
    q, t, seq, phases = _run(loop, q, t, seq, 6.0)
    assert "blocked" in phases, phases[-5:]
    first = phases.index("blocked")
    assert all(p == "reaching" for p in phases[:first])
    assert all(p == "blocked" for p in phases[first:])
    held = q.copy()
    q2, t, seq, phases = _run(loop, q, t, seq, 0.2)
    np.testing.assert_array_equal(q2, held)  # nothing pushes on
    held_by = loop.state.last_ik.keeping_out
    assert held_by and all("/" in n for n in held_by)
    assert loop.state.blocked.startswith(f"kept out of the body and the table ({held_by[0]}"), loop.state.blocked
    assert loop.on_target(encode_json({"position": [-0.37, 0.1, -0.03]}), t) is None
    q, t, seq, phases = _run(loop, q2, t, seq, 0.3)
    assert phases[-1] == "reaching" and not np.array_equal(q, held)


def test_a_reach_that_only_passes_near_the_table_is_not_blocked(small_grasp_set):
    loop = _loop(small_grasp_set, **{"service.blocked_after_s": 0.05})
    q, t, seq, _ = _run(loop, loop.ik.nominal, 0.0, 0, 0.02)
    assert loop.on_target(encode_json({"position": [-0.37, 0.1, -0.03]}), t) is None
    q, t, seq, phases = _run(loop, q, t, seq, 4.0)
    assert "blocked" not in phases and phases[-1] in ("reaching", "converged")


def test_a_target_out_of_the_arms_reach_ends_blocked_saying_how_far_short_the_hand_stops(small_grasp_set):
    loop = _loop(small_grasp_set)
    q, t, seq, _ = _run(loop, loop.ik.nominal, 0.0, 0, 0.02)
    # High above the table, within the arm's length of the torso (so taken) but not within its joints' limits.
    target = np.array([-0.545, -0.045, 0.2375])
    assert loop.setup.keep_out.reach and min(r.short(target) for r in loop.setup.keep_out.reach) < 0.0
    assert loop.on_target(encode_json({"position": target.tolist()}), t) is None
    q, t, seq, phases = _run(loop, q, t, seq, 4.0)
    assert phases[-1] == "blocked", phases[-5:]
    reason = loop.state.blocked
    assert reason.startswith("out of reach: the hand stops ") and " mm short of the target" in reason, reason
    hand = loop.ik.pose(q, loop.setup.hand_frames[loop.setup.frame_kind(loop.controller.grasp)])[0]
    stated = float(reason.split("stops ")[1].split(" mm")[0])
    assert abs(stated - 1e3 * np.linalg.norm(hand - target)) < 10.0  # the figure is the hand's distance (at the block)
    status = loop.tick(t + 0.01).status
    assert status["phase"] == "blocked" and status["blocked"] == reason


def test_a_target_the_hand_reaches_only_turned_away_from_the_grasp_ends_blocked_saying_how_far_it_turned(
    small_grasp_set,
):
    """Far out in front, low: the IK cannot hold the grasp's orientation there; the reach ends saying by how much."""
    loop = _loop(small_grasp_set)
    q, t, seq, _ = _run(loop, loop.ik.nominal, 0.0, 0, 0.02)
    target = np.array([-0.545, -0.045, -0.025])
    assert loop.on_target(encode_json({"position": target.tolist()}), t) is None
    q, t, seq, phases = _run(loop, q, t, seq, 4.0)
    assert phases[-1] == "blocked", phases[-5:]
    report = loop.state.last_ik
    assert report.orientation_error > loop.setup.config.service.blocked_ik_orientation_rad
    reason = loop.state.blocked
    assert reason.startswith("out of reach: the hand stops ") and reason.endswith(" deg off the grasp's orientation")
    stated = float(reason.split(", ")[-1].split(" deg")[0])
    assert abs(stated - np.degrees(report.orientation_error)) <= 0.5  # the figure is the IK's, at the block


# -- the physics: fitted shapes, self-collision ----------------------------------------------------------
def test_a_links_collision_capsule_replaces_its_urdf_meshes_in_the_urdf_every_reader_gets():
    import xml.etree.ElementTree as ET

    from cds_service.kinematics.robot_model import urdf_text

    root = ET.fromstring(urdf_text("icub"))
    links = {link.get("name"): link for link in root.findall("link")}
    shapes = [c.find("geometry")[0] for c in links["r_forearm"].findall("collision")]
    assert [s.tag for s in shapes] == ["cylinder", "sphere", "sphere"]
    assert float(shapes[0].get("length")) == pytest.approx(0.1073) and float(shapes[1].get("radius")) == 0.03
    assert links["r_hand"].findall("collision"), "a link the profile does not name keeps its own"
    assert not any(
        c.find("geometry/mesh") is not None for n in ("r_upper_arm", "chest") for c in links[n].findall("collision")
    )


def test_the_physics_collides_the_arm_with_the_trunk_and_leaves_out_what_touches_at_home():
    pb = pytest.importorskip("pybullet")
    from cds_service.sim.world import SimWorld

    config = load_config(environ={})
    world = SimWorld(config.sim, dt=0.01, profile="icub", side="r")
    try:
        pairs = set(world.self_pairs)
        assert ("chest", "r_forearm") in pairs and ("chest", "r_hand") in pairs
        assert ("chest", "r_shoulder_1") not in pairs  # it sits in the chest at home
        within = {(a, b) for a, b in pairs if a.startswith("r_") and b.startswith("r_")}
        hand = {"r_hand"} | {
            f"r_{f}_{k}_link" for f in ("thumb", "index", "middle", "ring", "little") for k in range(4)
        }
        # within the arm only the hand against the links above its wrist and elbow: the shoulder's, the upper arm's
        assert ("r_shoulder_3", "r_hand") in within and ("r_shoulder_3", "r_thumb_3_link") in within
        assert all(
            (a in hand) != (b in hand) and {a, b} - hand <= {f"r_shoulder_{k}" for k in (1, 2, 3)} for a, b in within
        )
        c, r = world.client, world.robot
        pb.performCollisionDetection(physicsClientId=c)
        assert not [p for p in pb.getContactPoints(r, r, physicsClientId=c)], "no contact at home"
        free = WholeBodyIK(IKSettings(dt=0.005, side="r", avoid=False))
        for _ in range(500):
            q_in, _ = free.tick(np.array(INTO["torso"]), None, "palm")
        world.reset_robot(q_in)
        pb.performCollisionDetection(physicsClientId=c)
        touching = {
            (world._link_names[p[3]], world._link_names[p[4]]) for p in pb.getContactPoints(r, r, physicsClientId=c)
        }
        assert ("chest", "r_forearm") in touching, touching
    finally:
        world.close()
    off = SimWorld(
        load_config(overrides={"sim.self_collision": False}, environ={}).sim, dt=0.01, profile="icub", side="r"
    )
    try:
        assert off.self_pairs == []
    finally:
        off.close()


# -- from outside: the service and its physics, driven through the client -----------------------------
#: A contact force [N] between the robot and the table above which the test calls it pressing (a
#: fingertip brushing the top is a few newtons; the forearm's old mesh pressed at hundreds).
TABLE_FORCE_BOUND_N = 20.0


def test_from_outside_no_commanded_posture_comes_within_the_margins_and_every_refusal_says_why(small_grasp_set):
    """The keepout census on a few of its targets: into the body, under the table and beyond the arm's
    reach (refused), down past the table's edge and into a corner under it (taken, held back), an
    object's place (reached)."""
    pytest.importorskip("pybullet")
    from cds_service.experiments.keepout import run

    names = {"in torso", "under the table", "corner 3", "grid 15", "corner 4", "an object's place"}
    result = run(small_grasp_set, seconds=2.5, names=names, progress=lambda _: None)
    rows = {r["target"]: r for r in result["rows"]}
    assert set(rows) == names
    assert "is inside the robot's body (torso)" in rows["in torso"]["refused"]
    assert "is below the table top" in rows["under the table"]["refused"]
    assert "is out of reach: the hand stops at least" in rows["corner 3"]["refused"]
    margin = result["ik_body_margin_m"] - 5e-4, result["ik_table_margin_m"] - 5e-4
    for name in ("grid 15", "corner 4", "an object's place"):
        r = rows[name]
        assert r["refused"] is None, r
        assert r["body_gap_m"] >= margin[0] and r["table_gap_m"] >= margin[1], r
        assert r["table_force_max_n"] <= TABLE_FORCE_BOUND_N and not r["pressing_at_end"], r
    assert rows["an object's place"]["hand_error_m"] < 0.05
