"""The operator's commands against a live service: `cds monitor`, `cds send grasp` with no name, `cds send reset`."""

import threading
import time

import pytest

pytest.importorskip("placo")

from rigs import Rig  # noqa: E402

from cds_service.service.tools import list_grasps, monitor, send_reset  # noqa: E402


def test_monitor_count_prints_that_many_status_lines_even_when_more_are_queued(small_grasp_set):
    rig = Rig(small_grasp_set)
    lines: list = []

    def slow_terminal(line):  # a line takes 50 ms to print: the statuses queue up behind it
        lines.append(line)
        time.sleep(0.05)

    try:
        t = threading.Thread(
            target=monitor, args=(rig.config,), kwargs={"count": 3, "timeout_s": 10.0, "out": slow_terminal}
        )
        t.start()
        time.sleep(0.5)  # its subscriptions are declared
        for _ in range(40):
            rig.robot.step()
        t.join(timeout=15.0)
    finally:
        rig.close()
    assert not t.is_alive()
    assert len(lines) == 3 and all(line.startswith("t=") for line in lines), lines


def test_send_grasp_with_no_name_lists_the_services_grasps_and_send_reset_is_acknowledged(small_grasp_set, capsys):
    rig = Rig(small_grasp_set)
    lines: list = []
    try:
        assert list_grasps(rig.config, out=lines.append) == 0
        assert sorted(line.split()[0] for line in lines) == sorted(small_grasp_set.names)
        assert [line for line in lines if line.endswith("(active)")] == [f"{rig.loop.controller.grasp}  (active)"]
        for _ in range(3):
            rig.robot.step()
        rig.robot.send_target(rig.target_near_hand().tolist())
        for _ in range(5):
            rig.robot.step()
        assert rig.loop.phase == "reaching"
        rc: list = []
        t = threading.Thread(target=lambda: rc.append(send_reset(rig.config, timeout_s=5.0)))
        t.start()
        while t.is_alive():  # the service takes it between ticks; the robot keeps stepping
            rig.robot.step()
        assert rc == [0] and "accepted by the service: cds/icub/reset" in capsys.readouterr().out
        rig.robot.step()
        assert rig.loop.phase == "idle"  # the reach was forgotten: a new episode waits for its target
    finally:
        rig.close()


def test_the_simulation_prints_no_library_banner_and_stderr_still_works():
    import subprocess
    import sys

    code = "import cds_service.sim.world; import sys; print('after', file=sys.stderr)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert "pybullet build time" not in out.stdout + out.stderr
    assert out.stderr.strip() == "after"


def test_a_robot_streaming_at_another_rate_is_said_once_per_session():
    from cds_service.service.transport.ports import StreamRate

    watch = StreamRate(200.0)
    said = [watch.observe(k * 0.01, epoch=1) for k in range(200)]  # 100 Hz against 200 Hz
    lines = [line for line in said if line]
    assert len(lines) == 1 and "every 10.0 ms (100 Hz)" in lines[0] and "every 5.0 ms (200 Hz" in lines[0]
    assert [line for line in (watch.observe(k * 0.01, epoch=2) for k in range(200)) if line] == lines  # a new session
    same = StreamRate(200.0)
    assert not any(same.observe(k * 0.005, epoch=1) for k in range(200))


def test_the_sim_client_reads_the_services_rate(small_grasp_set):
    rig = Rig(small_grasp_set)
    try:
        assert rig.robot.service_rate_hz() == rig.config.service.rate_hz
    finally:
        rig.close()


def test_a_taken_port_is_said_without_rust_source_paths_and_with_what_to_do():
    from cds_service.config import ZenohSection
    from cds_service.errors import ConfigError
    from cds_service.service.session import free_loopback_port, open_session

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    first = open_session(ZenohSection(mode="peer", listen=[endpoint], connect=[]))
    try:
        with pytest.raises(ConfigError) as err:
            open_session(ZenohSection(mode="peer", listen=[endpoint], connect=[]))
    finally:
        first.close()
    said = str(err.value)
    assert "Address already in use" in said and ".rs:" not in said and "a second `cds serve`?" in said


def test_config_check_with_a_model_names_every_grasp_and_hand_problem_in_one_run(tmp_path, small_grasp_set_path):
    import subprocess
    import sys

    def check(text):
        (tmp_path / "cds.toml").write_text(text)
        return subprocess.run(
            [sys.executable, "-m", "cds_service", "config", "--check", str(tmp_path / "cds.toml"), "--model"]
            + [str(small_grasp_set_path)],
            capture_output=True,
            text=True,
            timeout=60,
        )

    r = check('[service]\ninitial_grasp = "powr"\nrise_skip_grasps = ["palm_upp"]\n')
    assert r.returncode == 2, r.stdout
    assert r.stderr.splitlines() == [
        "cds: error: 2 problems with the configuration and the grasp set:",
        "  [service] initial_grasp = 'powr': no such grasp in the grasp set:"
        " did you mean one of 'power_palm_down', 'power_palm_up'?",
        "  [service] rise_skip_grasps = ['palm_upp']: no grasp 'palm_upp' in the grasp set"
        " (power_palm_down, pinch, power_palm_up) or in the profile of robot 'icub'"
        " (power_palm_down, power_palm_up, pinch); its grasps: power_palm_down, pinch, power_palm_up",
    ]
    r = check('[robot]\nprofile = "so101"\n')  # the iCub's grasp set on another hand
    assert r.returncode == 2 and "have 9 finger motors; robot 'so101'" in r.stderr, r.stderr
    r = check('[service]\ninitial_grasp = "pinch"\n')
    assert r.returncode == 0 and r.stdout.strip().endswith("on robot 'icub': runnable"), r.stdout
    # Without --model the file alone is checked, as before.
    r = subprocess.run(
        [sys.executable, "-m", "cds_service", "config", "--check", str(tmp_path / "cds.toml")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and "valid (" in r.stdout and "runnable" not in r.stdout
