"""The body's capsules and the table as targets keep out of them: geometry, profiles, the loop's refusals."""

import math

import numpy as np
import pytest

from cds_service.kinematics.body import below_table, clear_of, point_segment_distance, segment_distance
from cds_service.kinematics.profile import ProfileError, load_profile, shipped_profiles

pytest.importorskip("pinocchio")

from cds_service.kinematics.body import Body  # noqa: E402


def _sampled_distance(a, b, c, d, n=401):
    s = np.linspace(0.0, 1.0, n)[:, None]
    p, q = a + s * (b - a), c + s * (d - c)
    return float(np.min(np.linalg.norm(p[:, None, :] - q[None, :, :], axis=2)))


def test_segment_distances_match_a_dense_sampling_parallel_crossing_and_point_cases_included():
    rng = np.random.default_rng(3)
    cases = [rng.normal(size=(4, 3)) for _ in range(40)]
    a, b = np.zeros(3), np.array([1.0, 0.0, 0.0])
    cases += [
        np.array([a, b, [0.2, 0.5, 0.0], [0.8, 0.5, 0.0]]),  # parallel, overlapping in x
        np.array([a, b, [1.5, 0.3, 0.0], [2.5, 0.3, 0.0]]),  # parallel, apart in x
        np.array([a, b, [0.5, -1.0, 0.2], [0.5, 1.0, 0.2]]),  # crossing above
        np.array([a, a, [0.3, 0.4, 0.0], [0.3, 0.4, 0.0]]),  # two points
        np.array([a, b, [0.4, 0.3, 0.0], [0.4, 0.3, 0.0]]),  # a segment and a point
    ]
    for a, b, c, d in cases:
        exact = segment_distance(a, b, c, d)
        assert exact <= _sampled_distance(a, b, c, d) + 1e-12
        assert exact == pytest.approx(_sampled_distance(a, b, c, d), abs=5e-3 * max(1.0, np.ptp([a, b, c, d])))
    assert point_segment_distance([0.5, 0.2, 0.0], a, b) == pytest.approx(0.2)
    assert point_segment_distance([-0.3, 0.4, 0.0], a, b) == pytest.approx(0.5)
    assert segment_distance(a, b, [0.5, -1.0, 0.2], [0.5, 1.0, 0.2]) == pytest.approx(0.2)


@pytest.mark.parametrize("robot", sorted(shipped_profiles()))
def test_at_home_no_two_parts_that_do_not_meet_at_a_joint_overlap(robot):
    body = Body(robot)
    assert body.names, f"{robot} describes no body"
    pairs = body.nearest_pairs()
    assert pairs, robot
    for a, b, gap in pairs:
        assert gap > 0.0, f"{robot}: {a} and {b} overlap by {-1e3 * gap:.1f} mm at home"


@pytest.mark.parametrize("robot", sorted(shipped_profiles()))
def test_the_scenes_objects_and_the_hands_starts_are_clear_of_the_body_and_the_table(robot):
    """Every place the experiments send a target must be taken: corners of the objects' range, over the stand."""
    profile = load_profile(robot)
    body, scene = Body(robot), profile.scene
    arm = profile.arm().name
    z = scene.table_top_z + scene.stand_height + 0.01
    for x in scene.object_x:
        for y in scene.object_y:
            for p in (np.array([x, y, z]), np.array([x, y, z]) + scene.start_offset):
                assert body.part_at(p, margin=0.02, arm=arm) is None, (robot, p)
                assert not below_table(scene, p, 0.02), (robot, p)


def test_the_icub_knows_a_point_in_its_chest_its_hips_its_head_and_its_other_arm_and_not_its_own_hand():
    body = Body("icub")
    assert body.part_at([-0.02, 0.0, 0.1], margin=0.02, arm="r")[0] == "torso"
    assert body.part_at([-0.1, 0.03, -0.08], margin=0.02, arm="r")[0] == "waist"  # the lap belt's front
    assert body.part_at([0.0, 0.0, 0.3], margin=0.02, arm="r")[0] == "head"
    left_hand = next(c for c in body.capsules() if c.name == "l_hand")
    assert body.part_at(left_hand.a, arm="r")[0] == "l_hand"
    right_hand = next(c for c in body.capsules() if c.name == "r_hand")
    assert body.part_at(right_hand.a, arm="r") is None  # the reaching arm's own hand
    assert body.part_at(right_hand.a, arm="l")[0] == "r_hand"


def test_the_parts_move_with_the_joints():
    body = Body("icub")
    d = body.description
    q = d.home()
    moved = q.copy()
    moved[d.index(["torso_yaw"])[0]] = math.radians(40.0)
    wrist_then = {c.name: c for c in body.capsules(q)}["l_forearm"].b
    wrist_now = {c.name: c for c in body.capsules(moved)}["l_forearm"].b
    assert np.linalg.norm(wrist_now - wrist_then) > 0.05
    # the yaw turns about (nearly) z: the wrist keeps its height
    assert wrist_now[2] == pytest.approx(wrist_then[2], abs=1e-4)


def test_below_the_table_is_over_its_footprint_only():
    scene = load_profile("icub").scene
    (cx, cy), (hx, hy, _) = scene.table_centre, scene.table_half
    top = scene.table_top_z
    assert below_table(scene, [cx, cy, top - 0.05])
    assert below_table(scene, [cx, cy, top + 0.01], margin=0.02)
    assert not below_table(scene, [cx, cy, top + 0.03], margin=0.02)
    assert not below_table(scene, [cx + hx + 0.05, cy, top - 0.05], margin=0.02)  # beside the table
    assert below_table(scene, [cx, cy + hy + 0.01, top - 0.05], margin=0.02)  # at its edge, within the margin


def _profile(tmp_path, body: str):
    text = (shipped_profiles()["icub"]).read_text()
    start = text.index("[body.torso]")
    end = text.index("# Grasp postures")
    path = tmp_path / "robot.toml"
    path.write_text(text[:start] + body + text[end:])
    return path


@pytest.mark.parametrize(
    ("body", "problem"),
    [
        ('[body.torso]\nfrom = "chest"\n', "body.torso.radius: missing"),
        ('[body.torso]\nfrom = "chest"\nradius = -0.1\n', "body.torso.radius: must be > 0"),
        ('[body.torso]\nfrom = "chest"\nradius = 0.1\nwidth = 2\n', "body.torso.width: unknown key"),
        ('[body.torso]\nfrom = "chest"\nradius = 0.1\narm = "x"\n', "body.torso.arm: names no arm"),
        ('[body.torso]\nfrom = "chest"\nto_xyz = [0, 0, 1]\nradius = 0.1\n', "body.torso.to_xyz: needs to"),
        ('[body.torso]\nfrom = "chest"\nfrom_xyz = [0, 1]\nradius = 0.1\n', "body.torso.from_xyz: must have 3"),
        ('[body.torso]\nfrom = "chest"\nradius = 0.1\nmeets = ["torso"]\n', "body.torso.meets: names itself"),
        ('[body.torso]\nfrom = "chest"\nradius = 0.1\nmeets = ["belly"]\n', "body.torso.meets: names no part"),
        ('[body.torso]\nfrom = "chest"\nradius = 0.1\nmeets = "head"\n', "body.torso.meets: must be a list of names"),
        ("[collision.r_forearm]\nfrom_xyz = [0, 0, 0]\nradius = 0.03\n", "collision.r_forearm.to_xyz: missing"),
        (
            "[collision.r_forearm]\nfrom_xyz = [0, 0, 0]\nto_xyz = [0, 0, 1]\nradius = 0\n",
            "collision.r_forearm.radius: must be > 0",
        ),
        (
            "[collision.r_forearm]\nfrom_xyz = [0, 0, 0]\nto_xyz = [0, 0, 1]\nradius = 0.1\nmesh = 1\n",
            "collision.r_forearm.mesh: unknown key",
        ),
    ],
)
def test_a_bad_body_part_is_refused_naming_its_key(tmp_path, body, problem):
    with pytest.raises(ProfileError, match=problem.replace("(", r"\(")):
        load_profile(_profile(tmp_path, body))


def test_a_part_on_a_frame_the_urdf_has_not_is_refused_naming_it(tmp_path):
    profile = load_profile(_profile(tmp_path, '[body.torso]\nfrom = "no_such_link"\nradius = 0.1\n'))
    with pytest.raises(Exception, match="no link frames \\['no_such_link'\\]"):
        Body(profile)


def test_a_collision_capsule_on_a_link_the_urdf_has_not_is_refused_naming_it(tmp_path):
    from cds_service.kinematics.robot_model import urdf_text

    text = "[collision.no_such_link]\nfrom_xyz = [0, 0, 0]\nto_xyz = [0, 0, 0.1]\nradius = 0.03\n"
    with pytest.raises(Exception, match="collision.no_such_link: .* has no link 'no_such_link'"):
        urdf_text(load_profile(_profile(tmp_path, text)))


def test_parts_that_meet_at_a_joint_are_not_measured_against_each_other_and_meets_says_which(tmp_path):
    def pairs(meets: str):
        belly = f'[body.belly]\nfrom = "torso_1"\nfrom_xyz = [-0.045, 0.0, 0.0]\nradius = 0.08\n{meets}\n'
        path = tmp_path / "robot.toml"
        path.write_text(shipped_profiles()["icub"].read_text().replace("[body.head]", belly + "[body.head]", 1))
        return {frozenset((a, b)): gap for a, b, gap in Body(load_profile(path)).nearest_pairs()}

    assert pairs("")[frozenset(("torso", "belly"))] < 0.0  # in torso_1's frame, below the chest's: they overlap
    met = pairs('meets = ["torso"]')
    assert frozenset(("torso", "belly")) not in met and frozenset(("belly", "r_forearm")) in met


def test_a_sphere_has_both_ends_at_its_point(tmp_path):
    profile = load_profile(_profile(tmp_path, '[body.ball]\nfrom = "head"\nfrom_xyz = [0, -0.1, 0]\nradius = 0.05\n'))
    (c,) = Body(profile).capsules()
    assert np.array_equal(c.a, c.b)


# -- the loop ---------------------------------------------------------------------------------------------
pytest.importorskip("placo")

from cds_service.config import load_config  # noqa: E402
from cds_service.service.control.loop import ControlLoop  # noqa: E402
from cds_service.service.protocol import encode_joint_state, encode_json  # noqa: E402


@pytest.fixture(scope="module")
def loop_of(small_grasp_set):
    def make(**overrides):
        config = load_config(overrides={"service.rate_hz": 100.0, "service.clock": "lockstep", **overrides}, environ={})
        loop = ControlLoop(small_grasp_set, config)
        loop.on_joint_state(encode_joint_state(1, 0.01, loop.ik.nominal), 0.01)
        return loop

    return make


@pytest.mark.parametrize(
    ("position", "reason"),
    [
        ([-0.02, 0.0, -0.05], "is inside the robot's body (waist)"),  # the lap belt, under the chest
        ([-0.02, 0.0, 0.1], "is inside the robot's body (torso)"),
        ([-0.06, -0.13, 0.12], "is inside the robot's body (l_upper_arm)"),
        ([-0.42, 0.18, -0.12], "is below the table top (z -0.1 m, margin 20 mm)"),
        ([-0.42, 0.18, -0.09], "is below the table top"),
    ],
)
def test_a_target_in_the_body_or_the_table_is_refused_with_its_reason_and_nothing_changes(loop_of, position, reason):
    loop = loop_of()
    before = loop.state
    error = loop.on_target(encode_json({"position": position}), 0.01)
    assert error is not None and reason in error["reason"], error
    assert error["key"] == "cds/icub/target"
    assert loop.state.target_world is None and loop.state.rejected == before.rejected + 1
    out = loop.tick(0.02)
    assert loop.phase == "idle" and out.command is not None


def test_a_target_clear_of_them_is_taken_and_the_margins_and_the_table_are_options(loop_of):
    assert loop_of().on_target(encode_json({"position": [-0.37, 0.1, -0.03]}), 0.01) is None
    assert loop_of().on_target(encode_json({"position": [-0.42, 0.18, -0.09]}), 0.01) is not None
    assert (
        loop_of(**{"service.table_margin_m": 0.0}).on_target(encode_json({"position": [-0.42, 0.18, -0.09]}), 0.01)
        is None
    )
    assert (
        loop_of(**{"service.scene_table": False}).on_target(encode_json({"position": [-0.42, 0.18, -0.3]}), 0.01)
        is None
    )
    chest = [-0.02, 0.0, 0.1]
    assert loop_of(**{"service.body_margin_m": 0.0}).on_target(encode_json({"position": chest}), 0.01) is not None
    before_chest = [-0.105, 0.0, 0.1]  # 3 cm in front of the torso's capsule
    assert loop_of().on_target(encode_json({"position": before_chest}), 0.01) is None
    error = loop_of(**{"service.body_margin_m": 0.05}).on_target(encode_json({"position": before_chest}), 0.01)
    assert "(torso): 30 mm from it, within the 50 mm margin" in error["reason"], error
    error = loop_of().on_target(encode_json({"position": [-0.02, 0.0, -0.05]}), 0.01)
    assert "(waist): 71 mm inside it" in error["reason"], error  # deeper in the waist than in the torso


def test_the_reach_never_refuses_a_place_the_hand_can_take_and_refuses_what_is_beyond_it():
    """Reach.short is a lower bound: at every posture the frame's own place is within it; far points are not."""
    from cds_service.kinematics.body import Reach
    from cds_service.kinematics.ik import IKSettings, WholeBodyIK

    prof = load_profile("icub")
    body = Body(prof)
    desc = body.description
    qp = desc.groups(prof.arm("r"))["qp"]
    reach = Reach(body, "r_power_grasp", qp)
    assert 0.4 < reach.radius < 0.7
    ik = WholeBodyIK(IKSettings(side="r"))  # its own kinematics (placo's) places the hand
    rng = np.random.default_rng(5)
    slack = []
    for _ in range(300):
        q = desc.home()
        q[qp] = rng.uniform(desc.lower[qp], desc.upper[qp])
        place, _ = ik.pose(q, "r_power_grasp")
        slack.append(reach.short(place, q))
    assert max(slack) <= 1e-9, max(slack)  # never out of reach where the hand stands
    centre = reach.centre()
    far = centre + np.array([0.0, 0.0, -1.0]) * (reach.radius + 0.1)
    assert reach.short(far) == pytest.approx(0.1)


def test_a_target_beyond_the_arms_reach_is_refused_saying_how_far_short_the_hand_stops(loop_of):
    loop = loop_of()
    before = loop.state
    corner = [-0.65, 0.55, 0.35]  # the workspace box's far corner: 0.95 m from the torso's base
    error = loop.on_target(encode_json({"position": corner}), 0.01)
    assert error is not None, "taken"
    assert "is out of reach: the hand stops at least" in error["reason"] and "mm short of it" in error["reason"], error
    assert loop.state.target_world is None and loop.state.rejected == before.rejected + 1
    assert loop_of(**{"service.reach_tolerance_m": 1.0}).on_target(encode_json({"position": corner}), 0.01) is None
    reach = loop.setup.keep_out.describe()["reach"]
    assert reach["tolerance_m"] == 0.02 and {f["frame"] for f in reach["frames"]} == {"r_power_grasp", "r_pinch"}


def test_what_the_models_query_describes_refuses_what_the_loop_refuses(loop_of):
    """clear_of on the published description agrees with the loop's own check at home, point by point."""
    loop = loop_of()
    keep_out = loop.setup.keep_out
    described = keep_out.describe()
    fingers = {f"l_{f}" for f in ("thumb", "index", "middle", "little")}
    assert {p["name"] for p in described["body"]["parts"]} == {
        "torso",
        "waist",
        "head",
        "l_upper_arm",
        "l_forearm",
        "l_hand",
    } | fingers
    rng = np.random.default_rng(0)
    lo, hi = loop.ws_min, loop.ws_max
    disagree, refused = [], 0
    for p in rng.uniform(lo, hi, size=(2000, 3)):
        taken = keep_out.reason(p, None) is None
        refused += not taken
        if clear_of(described, p) != taken:
            disagree.append(p)
    assert not disagree and 200 < refused < 1800, (len(disagree), refused)


# -- the bench's instrument -------------------------------------------------------------------------------
def test_the_keepout_bench_names_refusals_and_measures_a_taken_target(small_grasp_set):
    """A target in the chest is refused with its reason; one at an object's place is followed and measured."""
    pytest.importorskip("pybullet")
    from cds_service.experiments.keepout import markdown, run

    result = run(small_grasp_set, seconds=0.3, names={"in torso", "an object's place"}, progress=lambda _: None)
    rows = {r["target"]: r for r in result["rows"]}
    assert set(rows) == {"in torso", "an object's place"}
    assert "is inside the robot's body (torso)" in rows["in torso"]["refused"]
    taken = rows["an object's place"]
    assert taken["refused"] is None and taken["body_gap_m"] > 0.0 and taken["table_gap_m"] > 0.0
    assert 0.0 < taken["hand_error_m"] < 0.5 and taken["table_force_max_n"] == 0.0 and not taken["pressing_at_end"]
    page = markdown(result)
    assert "- refused: 1 of 2, each with its reason;" in page and "| in torso |" in page
