"""The loop's state as a value: a tick never alters the state it started from, and the loop runs without placo."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from point_ik import BASE, PointIK

from cds_service.config import load_config
from cds_service.service.control.loop import ControlLoop, LoopState
from cds_service.service.control.tick import step
from cds_service.service.protocol import encode_joint_state, encode_json

DT = 0.01
TARGET = BASE + np.array([-0.04, -0.03, -0.02])


def _loop(grasp_set, **overrides) -> ControlLoop:
    config = load_config(overrides={"service.rate_hz": 1.0 / DT, "service.clock": "lockstep", **overrides}, environ={})
    return ControlLoop(grasp_set, config, ik=PointIK())


def _feed(loop: ControlLoop, q, k: int) -> None:
    assert loop.on_joint_state(encode_joint_state(k, k * DT, q), k * DT) is None


def _reaching(loop: ControlLoop, ticks: int = 20):
    """Start a reach to TARGET and run it ``ticks`` ticks (the robot follows each command); the posture."""
    q = loop.ik.nominal.copy()
    _feed(loop, q, 1)
    loop.tick(DT)
    assert loop.on_target(encode_json({"position": TARGET.tolist()}), DT) is None
    for k in range(2, ticks + 2):
        _feed(loop, q, k)
        q = loop.tick(k * DT).command
    assert loop.phase == "reaching"
    return q, ticks + 2


def _arrays(state: LoopState) -> dict:
    """Every array a state holds and its controller shows (its CDS state, its hand speed), copied."""
    ctrl = state.controller
    out = {"last_command": state.last_command, "controller": [ctrl.alpha, ctrl.beta, ctrl.n_perturbations]}
    if ctrl.started:
        out |= {"xi_m": ctrl.state.xi_m, "t": ctrl.state.t, "hand_speed": ctrl.mean_hand_speed}
        out |= {f"xi_s{i}": x for i, x in enumerate(ctrl.state.xi_s)}
    return {k: np.array(v, dtype=float) for k, v in out.items()}


def _frozen(state: LoopState):
    """What to compare a state with later: its fields, its controller's, and copies of their arrays."""
    fields = {f.name: getattr(state, f.name) for f in dataclasses.fields(LoopState)}
    return fields, dict(vars(state.controller)), _arrays(state)


def _assert_unchanged(state: LoopState, frozen) -> None:
    fields, ctrl_fields, arrays = frozen
    assert all(getattr(state, n) is v for n, v in fields.items())
    assert vars(state.controller).keys() == ctrl_fields.keys()
    assert all(vars(state.controller)[n] is v for n, v in ctrl_fields.items())
    for name, value in _arrays(state).items():
        np.testing.assert_array_equal(value, arrays[name], err_msg=name)


def test_a_tick_and_a_perturbation_leave_the_state_they_started_from_as_it_was(small_grasp_set):
    loop = _loop(small_grasp_set)
    q, k = _reaching(loop)
    # A plain tick.
    before, frozen = loop.state, _frozen(loop.state)
    _feed(loop, q, k)
    q = loop.tick(k * DT).command
    assert loop.state.controller is not before.controller and not np.array_equal(q, before.last_command)
    _assert_unchanged(before, frozen)
    # A target jump applied mid-reach, then a tick.
    k += 1
    before, frozen = loop.state, _frozen(loop.state)
    assert loop.on_target(encode_json({"position": (TARGET + [0.0, -0.05, 0.0]).tolist()}), k * DT) is None
    _feed(loop, q, k)
    loop.tick(k * DT)
    assert loop.state.controller.n_perturbations == before.controller.n_perturbations + 1
    _assert_unchanged(before, frozen)
    with pytest.raises(ValueError):  # commands in a state are read-only
        loop.state.last_command[0] = 0.0


def _drawn_state(grasp_set, ticks: int, offset, jump_at: int | None) -> tuple[ControlLoop, float]:
    """A state a loop reaches: a reach to TARGET + ``offset`` for ``ticks`` ticks, a jump at ``jump_at``."""
    loop = _loop(grasp_set)
    q = loop.ik.nominal.copy()
    target = TARGET + np.asarray(offset)
    for k in range(1, ticks + 1):
        _feed(loop, q, k)
        if k == 2:
            assert loop.on_target(encode_json({"position": target.tolist()}), k * DT) is None
        if k == jump_at:
            assert loop.on_target(encode_json({"position": (target + [0.0, 0.04, 0.0]).tolist()}), k * DT) is None
        q = loop.tick(k * DT).command
    _feed(loop, q, ticks + 1)
    return loop, (ticks + 1) * DT


def _inputs(draws, loop: ControlLoop) -> tuple:
    """Typed inputs as intake makes them, from (kind, offset) draws."""
    from cds_service.service.control.state import GraspIn, TargetIn

    out = []
    for kind, dx, dy in draws:
        if kind == "grasp":
            out.append(GraspIn("pinch" if dx > 0 else "power_palm_down", None))
        else:
            out.append(TargetIn(TARGET + [dx, dy, 0.0], np.eye(3), kind == "hold"))
    return tuple(out)


def _same(a, b) -> None:
    """Two (state, output) results of a step, compared field by field (arrays by value)."""
    (sa, oa), (sb, ob) = a, b
    assert (oa.command is None) == (ob.command is None)
    if oa.command is not None:
        np.testing.assert_array_equal(oa.command, ob.command)
    assert encode_json(oa.status) == encode_json(ob.status)
    assert (oa.state_seq, oa.applied, oa.recomputed, oa.advanced, oa.error) == (
        ob.state_seq, ob.applied, ob.recomputed, ob.advanced, ob.error,
    )  # fmt: skip
    for f in dataclasses.fields(LoopState):
        if f.name == "controller":
            continue
        x, y = getattr(sa, f.name), getattr(sb, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        elif f.name not in ("last_ik", "pending", "stream_ref", "carry"):
            assert x == y, f.name
    for name, value in _arrays(sa).items():
        np.testing.assert_array_equal(value, _arrays(sb)[name], err_msg=name)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    ticks=st.integers(0, 40),
    offset=st.tuples(*[st.floats(-0.03, 0.03)] * 3),
    jump_at=st.one_of(st.none(), st.integers(3, 40)),
    draws=st.lists(
        st.tuples(st.sampled_from(["target", "grasp", "hold"]), st.floats(-0.03, 0.03), st.floats(-0.03, 0.03)),
        max_size=3,
    ),  # fmt: skip
    late=st.floats(0.0, 0.2),
    compute_ms=st.floats(0.0, 5.0),
)
def test_step_is_a_function_of_its_arguments(small_grasp_set, ticks, offset, jump_at, draws, late, compute_ms):
    """The same (state, inputs, now) gives the same state and output, from this loop or a fresh one.

    ``late`` beyond the watchdog's timeout makes the state stale (a held posture); a fresh loop
    object shares nothing with the first but its arguments: no field of the loop, no clock,
    no earlier tick can change what the step returns.
    """
    loop, now = _drawn_state(small_grasp_set, ticks, offset, jump_at)
    loop.unix_clock = lambda: 1.0e9
    inputs, at = _inputs(draws, loop), now + late
    s = loop.state
    first = step(loop.setup, loop.ik, s, inputs, at, unix_now=1.0e9, compute_ms=compute_ms)
    other, _ = _drawn_state(small_grasp_set, 15, (0.05, -0.05, 0.03), 6)  # a loop with a history of its own
    again = step(loop.setup, loop.ik, s, inputs, at, unix_now=1.0e9, compute_ms=compute_ms)
    elsewhere = step(other.setup, other.ik, s, inputs, at, unix_now=1.0e9, compute_ms=compute_ms)
    _same(first, again)
    _same(first, elsewhere)
    assert loop.state is s  # a step changes no loop: the driver keeps what it returns


def test_a_reset_gives_the_state_a_new_loop_starts_with(small_grasp_set):
    loop = _loop(small_grasp_set)
    q, k = _reaching(loop)
    assert loop.state.last_ik is not None and loop.state.target_world is not None
    assert loop.on_reset(encode_json({}), k * DT) is None
    new = _loop(small_grasp_set).state
    for f in dataclasses.fields(LoopState):
        if f.name in ("controller", "tick_count"):
            continue
        mine, theirs = getattr(loop.state, f.name), getattr(new, f.name)
        assert np.array_equal(mine, theirs) if isinstance(mine, np.ndarray) else mine == theirs, f.name
    assert not loop.state.controller.started and loop.state.tick_count == k - 1
    _feed(loop, q, 1)
    status = loop.tick(DT).status
    assert "ik" not in status and status["target"] is None and status["phase"] == "idle"


def test_the_loop_reaches_with_any_ik_and_never_imports_placo(small_grasp_set_path):
    """In a fresh interpreter where placo cannot be imported, a reach with the numpy IK converges on the target."""
    tests = Path(__file__).parent
    script = f"""
import sys
sys.modules["placo"] = None  # any import of placo now fails
sys.path.insert(0, {str(tests)!r})
import json
import numpy as np
from point_ik import PointIK
from cds_service.cds.grasp_set import GraspSet
from cds_service.config import load_config
from cds_service.service.control.loop import ControlLoop
from cds_service.service.protocol import encode_joint_state, encode_json
config = load_config(overrides={{"service.rate_hz": 100.0, "service.clock": "lockstep"}}, environ={{}})
ik = PointIK()
loop = ControlLoop(GraspSet.load({str(small_grasp_set_path)!r}), config, ik=ik)
q = ik.nominal.copy()
target = {TARGET.tolist()!r}
phases = []
for k in range(1, 1500):
    loop.on_joint_state(encode_joint_state(k, k * 0.01, q), k * 0.01)
    if k == 2:
        assert loop.on_target(encode_json({{"position": target}}), k * 0.01) is None
    q = loop.tick(k * 0.01).command
    phases.append(loop.phase)
    if loop.phase == "converged":
        break
ik.reset(q)
print(json.dumps({{"phase": loop.phase, "error": float(np.linalg.norm(ik.frame_position("x") - target)),
                  "ik_ticks": ik.ticks, "placo": "placo" in sys.modules and sys.modules["placo"] is not None}}))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["phase"] == "converged" and res["error"] < 0.005 and res["ik_ticks"] > 10 and not res["placo"], res


def test_the_loop_keeps_its_state_in_few_fields(small_grasp_set):
    """The loop's changing state is one value; the rest is configuration, tools and the messages' bookkeeping."""
    loop = _loop(small_grasp_set)
    assert len(vars(loop)) <= 15, sorted(vars(loop))
    assert isinstance(loop.state, LoopState)


def test_the_lift_acts_on_every_grasp_but_those_the_config_skips(small_grasp_set):
    """The iCub's profile lifts the master of its palm-down and pinch reaches, not of the palm-up catch."""
    from cds_service.errors import ConfigError

    loop = _loop(small_grasp_set)  # the iCub profile's own [config]
    assert loop.config.service.rise_gain > 0.0 and loop.config.service.rise_skip_grasps == ["power_palm_up"]
    assert loop.setup.new_controller("power_palm_up").rise.gain == 0.0
    for grasp in ("power_palm_down", "pinch"):
        assert loop.setup.new_controller(grasp).rise.gain == loop.config.service.rise_gain
    with pytest.raises(ConfigError, match=r"rise_skip_grasps = \['palm_upp'\]: no grasp 'palm_upp' in the grasp set"):
        _loop(small_grasp_set, **{"service.rise_skip_grasps": ["palm_upp"]})
