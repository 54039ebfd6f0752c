"""The PyBullet client: its command checks, and short lockstep runs of every scenario over Zenoh."""

import math
import time

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("zenoh")


from cds_service.errors import ProtocolError  # noqa: E402
from cds_service.experiments.rig import SimRig  # noqa: E402
from cds_service.kinematics.profile import load_profile  # noqa: E402
from cds_service.service.protocol import decode_json, encode_joint_command  # noqa: E402
from cds_service.sim.scenarios import SCENARIOS, ScenarioRunner, scenario_params  # noqa: E402
from cds_service.sim.world import OBJECTS, SimWorld  # noqa: E402

ICUB = load_profile("icub")


@pytest.fixture(scope="module")
def world():
    w = SimWorld(dt=0.01)
    yield w
    w.close()


def test_bad_commands_are_refused_and_the_robot_holds(world):
    held = world.command.copy()
    n = world.description.n_joints
    for bad, reason in (
        (np.zeros(5), "has 5 joints"),
        (np.full(n, np.nan), "NaN or inf"),
        (world.description.upper + 0.5, "outside the position limits"),
    ):
        with pytest.raises(ProtocolError, match=reason):
            world.apply_command(bad)
        np.testing.assert_array_equal(world.command, held)


def test_an_object_off_the_table_comes_to_rest_on_the_floor_and_the_scene_says_so(world):
    scene = world.scene
    edge = np.array([scene.table_centre[0], scene.table_centre[1] + scene.table_half[1] + 0.1, scene.table_top_z + 0.2])
    world.place("cylinder", edge)  # just beside the table, above it
    for _ in range(300):
        world.step()
    rest = world.object_position("cylinder")
    assert scene.floor_z < rest[2] < scene.floor_z + 0.06  # on the floor (lying or standing), not still falling
    assert not scene.on_table(rest) and scene.on_table([*scene.table_centre, scene.table_top_z + 0.05])
    assert scene.on_table(edge)  # in the air beside the table (an object held out past its edge): not fallen
    assert not world.in_contact(world.robot, world.floor)
    world.park_all()


def test_the_world_says_which_link_is_nearest_an_object_and_which_touch_it(world):
    cube = world.objects["cube"]
    link = world.arm.frame("pinch")
    at = world.link_position(link)
    world.place("cube", at + np.array([0.0, 0.0, 0.30]))  # 30 cm above the pinch frame: nothing within 5 cm
    assert world.nearest_link(cube, world.robot, 0.05) == (math.inf, None)
    assert world.contacts(cube, world.robot) == {}
    world.place("cube", at)  # at the pinch frame, between thumb and index: a finger a few cm away
    near, name = world.nearest_link(cube, world.robot, 0.10)
    assert name in world.links and 0.0 < near < 0.10
    world.place("cube", world.link_position(name))  # on that finger's own frame: overlapping it
    assert world.nearest_link(cube, world.robot, 0.10)[0] < 0.0
    for _ in range(3):
        world.step()
    touching = world.contacts(cube, world.robot)
    assert touching and set(touching) <= set(world.links) | {world._link_names[-1]}
    assert all(force >= 0.0 for force in touching.values())
    world.park_all()


def test_finger_commands_are_projected_onto_the_coupling(world):
    hand = ICUB.arm("r").hand
    idx = world.description.index(hand.joints)
    q = world.command.copy()
    rng = np.random.default_rng(0)
    lo, hi = world.description.lower[idx], world.description.upper[idx]
    q[idx] = lo + (hi - lo) * rng.uniform(size=idx.size)  # not in the coupling's image
    world.apply_command(q)
    np.testing.assert_allclose(world.command[idx], np.clip(hand.to_joints(hand.to_motors(q[idx])), lo, hi))


def test_position_control_tracks_a_command(world):
    q = world.command.copy()
    i = world.description.index(["r_elbow"])[0]
    q[i] += 0.2
    world.apply_command(q)
    for _ in range(100):
        world.step()
    measured, _ = world.joint_state()
    assert abs(measured[i] - q[i]) < 0.01


@pytest.fixture
def fresh_world():
    """A world of its own: what the module's shared world went through must not change a physics figure."""
    w = SimWorld(dt=0.01)
    yield w
    w.close()


def test_finger_links_get_the_armature_floor_and_do_not_chatter(fresh_world):
    import pybullet as pb

    world = fresh_world

    floor = world.settings.finger_armature_kgm2
    for name, j in world.links.items():
        if "_index_" in name or "_thumb_" in name:
            inertia = pb.getDynamicsInfo(world.robot, j, physicsClientId=world.client)[2]
            assert min(inertia) >= floor * (1 - 1e-9), (name, inertia)
    # Swing the torso and the right arm; the fingers are commanded to stay where they are.
    # Without the floor the light phalanges chatter at the 100 rad/s velocity cap (measured);
    # with it they stay below 20 rad/s.
    d = world.description
    world.reset_robot(world.command)
    q0 = world.command.copy()
    moving = d.index(["torso_yaw", "torso_pitch", "r_shoulder_pitch", "r_elbow"])
    fingers = d.index(ICUB.finger_joints)
    worst = 0.0
    for k in range(100):
        q = q0.copy()
        q[moving] += 0.15 * np.sin(0.2 * k)
        world.apply_command(d.clip(q))
        world.step()
        worst = max(worst, float(np.abs(world.joint_state()[1][fingers]).max()))
    world.reset_robot(q0)
    assert worst < 50.0, f"finger joints chattered at {worst:.1f} rad/s"


@pytest.fixture(scope="module")
def rig(small_grasp_set):
    r = SimRig(small_grasp_set)
    yield r
    r.close()


def test_the_sim_reports_a_command_it_refuses(rig):
    c = rig.client
    sub_errors = []
    sub = c.session.declare_subscriber(c.keys.sim_errors, lambda s: sub_errors.append(s.payload.to_bytes()))
    try:
        from cds_service.service.protocol import decode_joint_command

        bad = np.full(rig.loop.desc.n_joints, 10.0)  # far outside the limits
        before = c.world.command.copy()
        assert c.apply(decode_joint_command(encode_joint_command(999, 1, c.t, bad))) is None
        np.testing.assert_array_equal(c.world.command, before)
        assert c.rejected == 1
        import time

        deadline = time.monotonic() + 2.0
        while not sub_errors and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sub_errors and "outside the position limits" in decode_json(sub_errors[0])["reason"]
    finally:
        sub.undeclare()


def test_a_stop_ends_a_real_time_run_at_its_next_tick_and_makes_the_next_exchange_raise(small_grasp_set):
    """What cds sim does on SIGINT or SIGTERM: a flag, read at a tick, never an exception inside a lock."""
    rig = SimRig(small_grasp_set)  # its own: a stopped client stays stopped
    c = rig.client
    try:
        t, ticks = [0.0], []

        def sleep(s):  # the run's clock; the stop comes during the fourth tick's sleep
            t[0] += s
            ticks.append(t[0])
            if len(ticks) == 4:
                c.stop()

        t_before = c.t
        c.run_realtime(clock=lambda: t[0], sleep=sleep)  # no duration: it runs until stopped
        assert c.stopping and len(ticks) == 4 and c.t == pytest.approx(t_before + 4 * c.dt)
        with pytest.raises(KeyboardInterrupt, match="asked to stop"):
            c.exchange()
        with pytest.raises(KeyboardInterrupt, match="asked to stop"):  # not a timeout: it does not wait for 30 s
            c.wait_for_service(timeout_s=30.0)
        assert c.t == pytest.approx(t_before + 4 * c.dt)  # no period was run after the stop
    finally:
        rig.close()


def _rest_and_held(runner, scenario):
    """Where the scenario's object rested (its centre height [m]), and whether it is now off table and stand."""
    name = {"falling_object": "ball"}.get(scenario, "cylinder")  # pinch_to_power ends on the cylinder
    rest_z = ICUB.scene.table_top_z + ICUB.scene.stand_height + OBJECTS[name].size / 2
    w = runner.world  # off the table and every stand, read from the world, not from the runner's own judgement
    body = w.objects[name]
    held = not w.in_contact(body, w.table) and not any(w.in_contact(body, stand) for stand in w.stands)
    return name, rest_z, held


def test_a_new_scenario_is_one_class(rig, monkeypatch):
    """A scenario written outside the package, registered by name, runs through the runner unchanged."""
    from cds_service.sim.perturbations import SCENARIO_TYPES, Scenario

    class Nudge(Scenario):
        """The object slides 1.5 cm towards the robot as the hand comes within 6 cm; the target follows."""

        name = "nudge"
        defaults = {"onset_m": (0.06, 0.06)}

        def __init__(self, params, draws, jump_sign=1.0):
            super().__init__(params, draws, jump_sign)
            self.slide = float(draws.uniform("slide_m", 0.015, 0.015))

        def perturb(self, run, tr):
            tr.target = tr.rest + np.array([self.slide, 0.0, 0.0])
            run.world.set_stands(tr.name, tr.target)
            run.world.place(tr.name, tr.target)
            run.client.send_target(tr.target.tolist())

    monkeypatch.setitem(SCENARIO_TYPES, "nudge", Nudge)
    runner = ScenarioRunner(rig.client, coupled=True)
    res = runner.run("nudge", seed=1, record=True, params=scenario_params("nudge"))
    assert res.scenario == "nudge" and res.onset_m == pytest.approx(0.06)
    i = int(np.searchsorted(res.log["t"], res.onset_s))
    moved = res.log["object"][i + 1] - res.log["object"][i - 1]  # where the world's object went at the onset
    assert moved[0] == pytest.approx(0.015, abs=2e-3) and abs(moved[1]) < 2e-3
    assert res.success and res.converged, res.note


def test_a_jump_into_the_hand_is_refused_and_the_object_stays_where_it_rested(rig):
    """At 2 cm the jump along the cylinder's axis leaves its body between the open fingers: with a clearance, refused."""
    runner = ScenarioRunner(rig.client, coupled=True)
    late = {"onset_m": 0.02, "jump_m": 0.04}
    made = runner.run("target_jump", seed=1, params=scenario_params("target_jump", clearance_m=0.0, **late))
    assert not made.refused and made.jump_clearance_m is not None  # without a clearance the jump is made
    clearance = made.jump_clearance_m + 0.005  # the same trial, asked to keep 5 mm more than it had
    res = runner.run(
        "target_jump", seed=1, record=True, params=scenario_params("target_jump", clearance_m=clearance, **late)
    )
    assert res.refused and not res.success and res.onset_s is not None
    assert res.jump_clearance_m == pytest.approx(made.jump_clearance_m, abs=1e-4)
    assert res.jump_clearance_link in res.note and "refused" in res.note
    assert res.log["t"][-1] == pytest.approx(res.onset_s)  # the trial ended at the onset: nothing was tested
    w = runner.world  # the object was put back on its stands, where it rested before the onset, and stays
    assert np.allclose(w.object_position("cylinder"), res.log["object"][-1], atol=1e-3)
    for _ in range(20):
        w.step()
    assert np.allclose(w.object_position("cylinder"), res.log["object"][-1], atol=1e-3)
    assert all(w.in_contact(w.objects["cylinder"], stand) for stand in w.stands)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_short_lockstep_run_of_each_scenario(rig, scenario):
    runner = ScenarioRunner(rig.client, coupled=True)
    res = runner.run(scenario, seed=1, record=True)
    log = res.log
    assert (res.onset_s is None) == (scenario == "reach"), res.note
    assert len(log["t"]) > 10 and np.all(np.diff(log["t"]) > 0)
    assert np.all(np.isfinite(log["aperture"]))
    # (The catch used to hinge on the small model's details: with the models two other OpenBLAS
    # kernels learned, its palm-up slave started on the far side of a half turn, the palm turned
    # late and the ball was missed. Checked by hand with Haswell, Prescott and SkylakeX kernels.)
    assert not res.premature_closure
    # The runner's verdict against the world as the trial left it: the object held up in the hand,
    # 5 cm above where it rested, clear of table and stand.
    name, rest_z, held = _rest_and_held(runner, scenario)
    assert res.success == (held and rig.client.world.object_position(name)[2] > rest_z + 0.05)
    if scenario == "reach":  # coupled, the reach grasps and lifts on this seed
        assert res.success and res.converged, res.note
    # (The held hand's success is measured by the demo and the sweeps on the demo's grasp set, 19 of
    # 20 held-out seeds; on this small test model it grasped on 3 of seeds 1-5, not on seed 1.)
    if scenario == "held_hand":  # held is held: the hand stays where it was while the arm pushes on
        held = (log["t"] >= res.onset_s) & (log["t"] < res.onset_s + res.hold_s)
        assert held.sum() > 50 and np.ptp(log["hand"][held], axis=0).max() < 0.003
    # The aperture is one formula all trial: no tick moves it further than the fingers can (a
    # switch of grasp that changed the formula made it jump by 9-12 cm in one tick).
    assert np.abs(np.diff(log["aperture"])).max() < 0.02
    assert res.converged == (res.converged_s is not None)
    # The time to grasp is the physics': a held object, gripped on both sides of the hand from then on.
    assert (res.time_to_grasp_s is not None) == res.success
    if res.success:
        gripped = log["t"] >= res.time_to_grasp_s
        assert log["gripped"][gripped].mean() > 0.9 and not (res.onset_s and res.time_to_grasp_s < res.onset_s)
    # The first touch after the onset names a link of the robot, with the force of that step's contacts.
    links = set(rig.client.world.links) | {rig.client.world._link_names[-1]}
    touched = res.first_contact_s is not None
    assert touched == (res.first_contact_link is not None) == (res.first_contact_force_n is not None)
    if touched:
        assert res.first_contact_link in links and res.first_contact_force_n >= 0.0
        assert res.first_contact_s >= res.onset_s
    assert touched or scenario == "reach"  # every perturbed trial's hand reached its object
    if scenario == "target_jump":  # the jump says how near the robot was to the object's new place
        assert (res.jump_clearance_m is None) == (res.jump_clearance_link is None)
        assert res.jump_clearance_link is None or res.jump_clearance_link in links
    if res.onset_s is not None:
        assert not res.converged or res.converged_s > res.onset_s
        assert res.explicit_ticks == res.ticks_after_onset > 0  # Algorithm 1's explicit slave step throughout
    if scenario == "target_jump":  # the jump comes in the closing phase: the coupled fingers re-open
        assert res.reopen_mm >= 5.0 and res.reopen_rad > 0.02 and res.reopen_delay_s < 0.2
    if scenario == "pinch_to_power":  # the power grasp asks for the larger aperture: the index joint opens
        assert res.reopen_rad > 0.05
    if scenario == "falling_object":  # the palm turns from facing down to facing up
        assert log["palm_deg"][0] > 150.0 and min(log["palm_deg"]) < 60.0
        # ... smoothly (the arm turns it; nothing teleports), and the commanded orientation is one
        # the IK can follow: it never runs more than a third of a radian ahead of the palm (a slave
        # pulled across the sphere, the bug of a hand a half turn from its goal, gave 3 rad here).
        assert np.abs(np.diff(log["palm_deg"])).max() < 15.0
        assert res.ik_orientation_error_peak_rad < 0.35, res.ik_orientation_error_peak_rad


@pytest.fixture(scope="module")
def uncoupled_rig(small_grasp_set):
    r = SimRig(small_grasp_set, "uncoupled")
    yield r
    r.close()


def test_uncoupled_fingers_close_on_their_own_clock_and_do_not_reopen(rig, uncoupled_rig):
    """The paper's baseline, unperturbed and perturbed: its fingers ignore the hand (Sec. III-B, Fig. 7)."""
    runs = {}
    for mode, r in (("coupled", rig), ("uncoupled", uncoupled_rig)):
        runner = ScenarioRunner(r.client, mode)
        runs[mode] = {s: runner.run(s, seed=2, record=True) for s in ("reach", "pinch_to_power")}
        # The uncoupled jump comes 6 cm out: on most seeds its fingers, closed early, knock the
        # object off before the hand is 2-3.5 cm from it, and the jump never comes.
        jump = scenario_params("target_jump", onset_m=0.06) if mode == "uncoupled" else None
        runs[mode]["target_jump"] = runner.run("target_jump", seed=2, record=True, params=jump)
    for mode, by in runs.items():
        log = by["reach"].log
        d = np.linalg.norm(np.array(log["hand"]) - np.array(log["object"]), axis=1)
        runs[mode]["aperture_at_10cm"] = np.array(log["aperture"])[np.argmax(d < 0.10)]
    # With the hand still 10 cm away the coupled hand is open, the uncoupled one has closed a good deal.
    assert runs["uncoupled"]["aperture_at_10cm"] < runs["coupled"]["aperture_at_10cm"] - 0.01
    assert runs["uncoupled"]["reach"].premature_closure and not runs["coupled"]["reach"].premature_closure
    # After the jump the coupled fingers open again; the uncoupled ones keep closing.
    jumped = {mode: by["target_jump"] for mode, by in runs.items()}
    assert all(r.onset_s is not None for r in jumped.values()), {m: r.note for m, r in jumped.items()}
    assert jumped["coupled"].reopen_rad > 0.05 and jumped["uncoupled"].reopen_rad < 0.01
    # At the switch to power the coupled fingers follow the new grasp's more open posture; the
    # uncoupled ones, on their own clock, do not (what their joints did: about nothing).
    p2p = {mode: by["pinch_to_power"] for mode, by in runs.items()}
    assert p2p["coupled"].reopen_rad > p2p["uncoupled"].reopen_rad + 0.05


def test_welded_joints_hold_the_nominal_posture_where_the_full_robot_would(world):
    free = SimWorld(dt=0.01, side=None)  # every joint movable
    try:
        assert world.moving.sum() == 3 + 7 + 20 and free.moving.all()
        q = world.command.copy()
        for w in (world, free):
            w.reset_robot(q)
        # Merged into their parents or not, every link of the URDF is where the full robot has it.
        for link in ("l_hand", "l_index_3_link", "r_hand", "r_power_grasp", "r_pinch", "head"):
            for a, b in zip(world.link_pose(link), free.link_pose(link), strict=True):
                np.testing.assert_allclose(a, b, atol=1e-6, err_msg=link)  # PyBullet composes in float32
        from cds_service.kinematics.ik import nominal_posture

        welded_at = nominal_posture(world.description)[~world.moving]  # welded joints keep the nominal posture
        measured, _ = world.joint_state()
        np.testing.assert_allclose(measured[~world.moving], welded_at)
        bad = world.description.clip(q + 0.3 * ~world.moving)
        world.apply_command(bad)  # a command to a welded joint is checked, and has no effect
        np.testing.assert_allclose(world.command[~world.moving], welded_at)
    finally:
        free.close()


def _containers(root, depth: int = 6) -> dict[int, int]:
    """The containers reachable from ``root`` (lists, dicts, sets, deques, tuples): {id: items held}.

    Walked through the objects' attributes and containers (not into modules, classes or
    functions), each object once: a backlog kept anywhere in the client's own state is one of them.
    """
    import collections
    import gc
    import types

    skip = (type, types.ModuleType, types.FunctionType, types.BuiltinFunctionType, types.MethodType, str, bytes)
    kinds = (list, dict, set, frozenset, collections.deque, tuple)
    seen, frontier, sizes = {id(root)}, [root], {}
    for _ in range(depth):
        nxt = []
        for obj in frontier:
            if isinstance(obj, kinds):
                sizes[id(obj)] = len(obj)
            for ref in gc.get_referents(obj):
                if id(ref) not in seen and not isinstance(ref, skip):
                    seen.add(id(ref))
                    nxt.append(ref)
        frontier = nxt
    return sizes


def test_a_real_time_client_stays_the_same_size_however_long_it_runs(small_grasp_set):
    """The client's messaging path (states out, commands in, statuses it never reads) holds no growing backlog.

    The client runs on a fake clock as fast as its physics steps; the service answers
    every state with a command and a status. Once its mailboxes are full, 1,500 more ticks
    must leave no container reachable from the client fuller by more than a few items (the
    mailboxes at their size, nothing else kept per message); a backlog of the statuses
    that come meanwhile (at least 200) would add one item each to one container. (A measure of the client's traced bytes
    was tried first: in CI it moved by 156-162 KB between two equal states of a loaded
    run, as much as a backlog of the few hundred statuses a loaded service sends.)
    """
    rig = SimRig(small_grasp_set)
    t = [0.0]

    def sleep(s):
        t[0] += s

    boxes = (rig.client.statuses, rig.client.commands, rig.client.errors, rig.client.accepted)

    def statuses_so_far():
        return rig.client.statuses.qsize() + rig.client.statuses.dropped

    try:
        rig.client.run_realtime(1500 * rig.client.dt, clock=lambda: t[0], sleep=sleep)
        # The statuses come on Zenoh's thread: on a loaded machine the service lags and fewer than the
        # mailbox's 1,024 have come after 1,500 ticks. So the client runs on, 300 ticks at a time, until it is full.
        for _ in range(20):
            deadline = time.monotonic() + 2.0
            while not rig.client.statuses.full() and time.monotonic() < deadline:
                time.sleep(0.01)
            if rig.client.statuses.full():
                break
            rig.client.run_realtime(300 * rig.client.dt, clock=lambda: t[0], sleep=sleep)
        assert rig.client.statuses.full()  # the measure's premise: every status mailbox full before it
        first, came = _containers(rig.client), statuses_so_far()
        rig.client.run_realtime(1500 * rig.client.dt, clock=lambda: t[0], sleep=sleep)
        deadline = time.monotonic() + 5.0  # the last ones are still on their way on Zenoh's thread
        while statuses_so_far() - came < 200 and time.monotonic() < deadline:
            time.sleep(0.01)
        second, came = _containers(rig.client), statuses_so_far() - came
        assert all(box.qsize() <= box.maxsize for box in boxes)
    finally:
        rig.close()
    assert came >= 200  # statuses did come meanwhile (and were not read)
    grown = max(n - first.get(k, 0) for k, n in second.items())  # the most any one container gained
    assert grown < 100, (grown, came)


def test_a_held_link_stays_where_it_was_held_merged_into_its_parent_or_not():
    """PyBullet places a constraint in the link's centre-of-mass frame; the hold puts it at the link's own frame."""
    for profile in ("icub", "panda"):
        w = SimWorld(dt=0.01, profile=profile)
        try:
            link = w.arm.held_link
            before = w.link_position(link)
            w.hold(link)
            for _ in range(30):
                w.apply_command(w.command)
                w.step()
            assert np.linalg.norm(w.link_position(link) - before) < 1e-3, profile
        finally:
            w.close()


def test_the_sim_publishes_what_happens_to_a_placed_object_as_the_physics_has_it(small_grasp_set):
    """Placed, touched, lifted, dropped: each said once on cds/<id>/sim/events, beside the object's positions."""
    from cds_service.service.protocol import decode_reply
    from cds_service.service.session import open_session, peer_of

    rig = SimRig(small_grasp_set, overrides={"service.initial_grasp": "power_palm_down"})
    c = rig.client
    watcher = open_session(peer_of(rig.config.zenoh))
    events, poses = [], []
    subs = [
        watcher.declare_subscriber(c.keys.sim_events, lambda s: events.append(decode_reply(s.payload.to_bytes()))),
        watcher.declare_subscriber(c.keys.objects, lambda s: poses.append(decode_reply(s.payload.to_bytes()))),
    ]
    try:
        time.sleep(0.3)  # the subscriptions reach the sim's session
        w = c.fresh_world()
        w.park_all()
        w.reset_robot(w.description.home())
        at = [-0.37, 0.10, w.resting_height(OBJECTS["cylinder"].size)]
        assert c.place_object("cylinder", at)["event"] == "placed"
        c.send_reset()
        c.send_target(at)
        for _ in range(800):
            c.exchange()
            if rig.loop.phase == "converged":
                break
        c.send_target([at[0], at[1], at[2] + 0.10], hold=True)  # the lift
        for _ in range(300):
            c.exchange()
        lifted_z = w.object_position("cylinder")[2]
        c.send_target([at[0] + 0.05, at[1] - 0.12, at[2] + 0.15])  # a new reach: the hand opens, away
        for _ in range(300):
            c.exchange()
        end_z = w.object_position("cylinder")[2]
        deadline = time.monotonic() + 3.0
        while [e["event"] for e in events][-1:] != ["dropped"] and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        for s in subs:
            s.undeclare()
        watcher.close()
        rig.close()
    assert lifted_z > at[2] + 0.05 and end_z < at[2] - 0.05  # what the physics did: up in the hand, then down
    assert [e["event"] for e in events] == ["placed", "contact", "lifted", "dropped"], events
    contact, lifted, dropped = events[1:]
    assert contact["links"] and lifted["height_m"] >= 0.01 and lifted["position"][2] >= at[2] + 0.01
    assert contact["time"] < lifted["time"] < dropped["time"]
    assert poses and set(poses[-1]["objects"]) == {"cylinder"}  # the placed object only, not the parked ones
    assert poses[-1]["objects"]["cylinder"][2] == pytest.approx(end_z, abs=0.05)


def test_an_object_knocked_off_its_stand_is_said_to_have_fallen_once():
    from cds_service.sim.outcome import ObjectWatch

    w = SimWorld(dt=0.01)
    try:
        watch = ObjectWatch(w)
        rest = [-0.37, 0.10, w.resting_height(OBJECTS["cube"].size)]
        watch.place("cube", rest, 0.0)

        def run(ticks, t0):
            said = []
            for k in range(ticks):
                w.step()
                said += watch.update(t0 + 0.01 * (k + 1))
            return said

        assert run(20, 0.0) == []  # resting on its stand: nothing happens
        w.place("cube", [rest[0] + 0.1, rest[1], rest[2]])  # beside the stand: it drops onto the table
        said = run(100, 0.2)
        assert [e["event"] for e in said] == ["fell"]
        assert said[0]["position"][2] < rest[2] - 0.02 and w.object_position("cube")[2] < rest[2] - 0.02
    finally:
        w.close()
