"""The scenarios' parameters and the re-opening measure, without the simulation."""

import math

import numpy as np
import pytest

pytest.importorskip("pybullet")

from cds_service.errors import CDSError  # noqa: E402
from cds_service.sim.scenarios import PARAMETERS, ScenarioParams, reopening, scenario_params  # noqa: E402


def test_each_scenario_has_its_defaults_and_takes_overrides():
    assert scenario_params("target_jump").onset_m == (0.02, 0.035)
    assert scenario_params("target_jump").jump_m == (0.07, 0.09)
    assert scenario_params("falling_object").flight_s == (1.2, 1.2)
    assert scenario_params("falling_object").onset_m == (0.10, 0.14)
    assert scenario_params("pinch_to_power").grasp == "pinch"
    p = scenario_params("falling_object", flight_s=0.8, onset_m=(0.05, 0.06))
    assert p.flight_s == (0.8, 0.8) and p.onset_m == (0.05, 0.06)
    assert set(PARAMETERS) == {"onset_m", "jump_m", "flight_s", "hold_s", "grasp", "clearance_m", "jump_angle_deg"}


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"onset_m": 0.0}, "onset_m must lie in"),
        ({"onset_m": (0.1, 0.05)}, "onset_m must lie in"),
        ({"flight_s": 10.0}, "flight_s must lie in"),
        ({"jump_m": "far"}, "jump_m must be a number"),
        ({"hold_s": float("nan")}, "hold_s must lie in"),
        ({"grasp": "fist"}, "grasp must be one of"),
        ({"clearance_m": (0.0, 0.01)}, "clearance_m must be one number"),
        ({"jump_angle_deg": 270.0}, "jump_angle_deg must be one number"),
        ({"clearance_m": -0.01}, "clearance_m must be one number"),
        ({"clearance_m": float("nan")}, "clearance_m must be one number"),
    ],
)
def test_bad_parameters_are_refused_by_name(kwargs, message):
    with pytest.raises(CDSError, match=message):
        ScenarioParams(**kwargs)


def test_a_robot_profile_scales_a_scenario_and_a_caller_still_sets_each_parameter():
    from cds_service.kinematics.profile import load_profile

    so101, icub = load_profile("so101").scene, load_profile("icub").scene
    p = scenario_params("target_jump", so101)
    assert p.onset_m == (0.015, 0.025) and p.jump_m == (0.06, 0.07)  # the profile's, over the scenario's
    assert scenario_params("target_jump", icub) == scenario_params("target_jump")  # the iCub's: the scenario's own
    assert scenario_params("target_jump", so101, jump_m=0.05).jump_m == (0.05, 0.05)  # a sweep's cell wins
    assert scenario_params("reach", so101) == scenario_params("reach")  # scenarios it does not scale


def test_a_profiles_bad_scenario_default_is_refused_naming_the_profiles_key():
    import dataclasses

    from cds_service.kinematics.profile import load_profile

    scene = load_profile("so101").scene
    bad = dataclasses.replace(scene, scenarios={"target_jump": {"onset_m": (0.1, 0.05)}})
    with pytest.raises(CDSError, match=r"profile's scene.scenarios.target_jump: onset_m must lie in"):
        scenario_params("target_jump", bad)
    bad = dataclasses.replace(scene, scenarios={"target_jump": {"speed": 2.0}})
    with pytest.raises(CDSError, match=r"scene.scenarios.target_jump: unknown parameter\(s\) \['speed'\]"):
        scenario_params("target_jump", bad)


def test_unknown_scenarios_and_parameters_are_refused_by_name():
    with pytest.raises(CDSError, match="unknown scenario 'juggle'"):
        scenario_params("juggle")
    with pytest.raises(CDSError, match=r"unknown scenario parameter\(s\) \['speed'\]"):
        scenario_params("reach", speed=2.0)


def test_fingers_that_do_not_move_reopen_by_zero():
    t = np.arange(0.0, 2.0, 0.01)
    still = reopening(t, np.full_like(t, 0.031), np.full_like(t, 0.8), onset_s=1.0)
    assert still == (0.0, 0.0, None)


def test_a_reopening_is_what_the_fingers_did_after_the_onset():
    t = np.arange(0.0, 2.0, 0.01)
    closure = np.where(t < 1.1, 0.9, 0.9 - 0.2 * np.clip((t - 1.1) / 0.2, 0.0, 1.0))  # opens 0.2 rad
    aperture = np.where(t < 1.1, 0.03, 0.03 + 0.015 * np.clip((t - 1.1) / 0.2, 0.0, 1.0))  # 15 mm wider
    mm, rad, delay = reopening(t, aperture, closure, onset_s=1.0)
    assert mm == pytest.approx(15.0) and rad == pytest.approx(0.2)
    assert 0.1 < delay < 0.13  # 1 mm above the aperture at the onset, 13 ms into the rise
    # Before the onset the fingers may do anything: only what follows it counts.
    assert reopening(t, aperture[::-1], closure[::-1], onset_s=1.5)[:2] == (0.0, 0.0)


def test_each_draw_depends_on_the_seed_and_its_name_only():
    from cds_service.sim.perturbations import Draws

    a, b = Draws(50000), Draws(50000)
    first = a.uniform("onset_m", 0.02, 0.035)
    b.uniform("a_draw_added_later", 0.0, 1.0, 3)  # another draw before it, on its own stream
    b.sign("jump_side")
    assert b.uniform("onset_m", 0.02, 0.035) == first
    assert 0.02 <= first < 0.035
    assert Draws(50001).uniform("onset_m", 0.02, 0.035) != first
    assert Draws(50000).uniform("hold_s", 0.02, 0.035) != first  # same range, another name: another value
    signs = {Draws(s).sign("jump_side") for s in range(40)}
    assert signs == {-1.0, 1.0}


class _World:
    """What a target jump asks of the world: the stands, the object's place, the robot's nearest link."""

    def __init__(self, near=math.inf, link=None):
        self.objects, self.robot, self.placed, self._near = {"cylinder": 3}, 1, [], (near, link)

    def set_stands(self, name, centre):
        pass

    def place(self, name, position):
        self.placed.append(np.array(position, dtype=float))

    def nearest_link(self, a, b, within):
        return self._near


def _jump(direction, near=math.inf, link=None, clearance=0.0, angle=0.0):
    from types import SimpleNamespace

    from cds_service.sim.perturbations import Draws, TargetJump
    from cds_service.sim.scenarios import TrialResult

    params = scenario_params("target_jump", jump_m=0.07, clearance_m=clearance, jump_angle_deg=angle)
    unit = TargetJump(params, Draws(1), jump_sign=-1.0)
    sent = []
    run = SimpleNamespace(
        world=_World(near, link), scene=SimpleNamespace(jump_direction=direction),
        client=SimpleNamespace(send_target=sent.append),
    )  # fmt: skip
    rest = np.array([-0.37, 0.1, 0.0])
    tr = SimpleNamespace(rest=rest, target=rest.copy(), name="cylinder", res=TrialResult("target_jump", True, 1))
    unit.perturb(run, tr)
    return run.world.placed, sent, tr


def test_a_target_jump_goes_the_scenes_way_and_a_jump_into_the_robot_is_refused():
    placed, sent, tr = _jump((0.0, -1.0))  # the default: along y, the jump's sign
    np.testing.assert_allclose(placed[-1] - tr.rest, [0.0, -0.07, 0.0])
    assert sent == [placed[-1].tolist()] and not tr.res.refused
    placed, sent, tr = _jump((1.0, 0.0))  # across the cylinder's axis
    np.testing.assert_allclose(placed[-1] - tr.rest, [0.07, 0.0, 0.0])
    assert sent and not tr.res.refused
    placed, sent, tr = _jump((0.0, -1.0), angle=90.0)  # turned a quarter counter-clockwise: -y to +x
    np.testing.assert_allclose(placed[-1] - tr.rest, [0.07, 0.0, 0.0], atol=1e-12)
    placed, sent, tr = _jump((1.0, 0.0), near=0.004, link="r_thumb_2_link", clearance=0.01)
    assert tr.res.refused and not sent  # no target for a jump not made
    np.testing.assert_allclose(placed[-1], tr.rest)  # the object back where it rested
    assert "r_thumb_2_link within 4.0 mm" in tr.res.note and "clearance 10 mm" in tr.res.note
    placed, sent, tr = _jump((1.0, 0.0), near=0.004, link="r_thumb_2_link", clearance=0.0)
    assert sent and not tr.res.refused  # without a clearance every jump is made
