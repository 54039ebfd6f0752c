"""`cds serve`, `cds send` and `cds monitor` as a user runs them: separate processes on loopback."""

import subprocess
import sys
import time

import pytest

pytest.importorskip("zenoh")

from conftest import free_port  # noqa: E402


def _cds(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "cds_service", *args], capture_output=True, text=True, timeout=60, **kw
    )


def _serve(model, endpoint, *extra):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cds_service",
            "serve",
            "--model",
            str(model),
            "--listen",
            endpoint,
            "--duration",
            "60",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.fixture
def service(small_grasp_set_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = _serve(small_grasp_set_path, endpoint)
    yield proc, endpoint
    if proc.poll() is None:
        proc.terminate()
        proc.wait(10)


def test_send_reports_acceptance_and_rejection_and_sigterm_stops_cleanly(service):
    proc, endpoint = service
    deadline = time.monotonic() + 30
    while True:  # the service needs a moment to load placo and the model
        r = _cds("send", "grasp", "pinch", "--connect", endpoint, "--timeout", "2")
        if r.returncode == 0 or time.monotonic() > deadline:
            break
    assert r.returncode == 0, r.stderr
    assert "accepted by the service" in r.stdout
    r = _cds("send", "grasp", "tripod", "--connect", endpoint)
    assert r.returncode == 1 and "unknown grasp 'tripod'" in r.stderr
    r = _cds("send", "target", "9", "9", "9", "--connect", endpoint)
    assert r.returncode == 1 and "outside the workspace" in r.stderr
    r = _cds("monitor", "--connect", endpoint, "--count", "3", "--timeout", "10")
    assert (
        r.returncode == 0 and r.stdout.count("\n") >= 3 and "waiting" in r.stdout
    )  # no robot: waiting for joint state
    proc.terminate()  # SIGTERM
    assert proc.wait(10) == 0
    err = proc.stderr.read()
    assert "stopped after" in err and "Traceback" not in err


def test_send_without_a_service_says_so():
    r = _cds("send", "grasp", "pinch", "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.5")
    assert (
        r.returncode == 2
        and "cannot open a zenoh session" in r.stderr
        and "Nothing accepts connections at" in r.stderr
        and "is the router (or `cds serve`) running there?" in r.stderr
    )


def test_bad_config_is_refused_at_start(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[service]\nwatchdog_timeout_s = -1\n")
    r = _cds("serve", "--config", str(bad))
    assert r.returncode == 2 and "[service] watchdog_timeout_s = -1.0: must be in [0.001, 10]" in r.stderr


def test_a_missing_model_or_a_directory_in_its_place_is_refused_by_name_before_anything_starts(tmp_path):
    # What a Docker bind mount of a file that does not exist leaves behind: an empty directory.
    (tmp_path / "grasp_set.json").mkdir()
    r = _cds("serve", "--model", str(tmp_path / "grasp_set.json"), "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 2 and "a directory, not a grasp-set file" in r.stderr and "make demo" in r.stderr
    r = _cds("serve", "--model", str(tmp_path / "nothing.json"), "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 2 and "no such grasp-set file" in r.stderr


# Each of these ended the service process before it was fenced (a client author found them).
_KILLERS = {
    "target": [
        b'{"v": 1, "position": [-0.36, 0.06, 0.0], "object": [1e300, -1e308, 0.0]}',
        b'{"v": 1, "position": ' + b"[" * 1200 + b"]" * 1200 + b"}",
        b'{"v": 1, "position": [' + b"7" * 400 + b", 0, 0]}",
        b'{"v": true, "position": [-0.36, 0.06, 0.0], "stamp": 1.0}',
    ],
    "grasp": [
        b'{"v": 1, "grasp": ' + b"{" * 1000 + b"}" * 1000 + b"}",
        b'{"v": 1, "grasp": "pinch", "seq": 1' + b"0" * 300 + b"}",
    ],
    "reset": [b'{"v": 1, "seq": ' + b"[" * 3000 + b"]" * 3000 + b"}"],
}


@pytest.fixture
def driven_service(small_grasp_set_path):
    """A lockstep ``cds serve`` process and a kinematic robot (this process) connected to it."""
    from cds_service.config import ZenohSection
    from cds_service.kinematics.ik import IKSettings, WholeBodyIK
    from cds_service.sim.kinematic_robot import KinematicRobot

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = _serve(small_grasp_set_path, endpoint, "--lockstep")
    ik = WholeBodyIK(IKSettings(dt=0.01))
    robot = KinematicRobot(ZenohSection(mode="peer", listen=[], connect=[endpoint]), "icub", ik.nominal, 0.01)
    robot.wait_for_service(timeout_s=30)
    p, _ = ik.frame_pose(ik.frame_name("power"))
    robot.reach_target = p + [-0.15, -0.08, -0.05]
    yield proc, endpoint, robot
    robot.close()
    if proc.poll() is None:
        proc.terminate()
        proc.wait(10)


def test_no_message_ends_the_service_process(driven_service):
    proc, endpoint, robot = driven_service
    assert robot.send_target(robot.reach_target.tolist())
    for _ in range(30):
        robot.step()
    sent = 0
    for key, payloads in _KILLERS.items():
        publisher = {"target": robot.pub_target, "grasp": robot.pub_grasp, "reset": robot.pub_reset}[key]
        for payload in payloads:
            publisher.put(payload)
            sent += 1
            robot.step()
    deadline = time.monotonic() + 5
    errors = []
    while len(errors) < sent and time.monotonic() < deadline:
        errors += robot.drain(robot.errors)
        time.sleep(0.01)
    assert len(errors) == sent and proc.poll() is None
    assert all(len(str(e)) < 800 for e in errors)  # excerpts, not echoes
    robot.step()  # still serving
    r = _cds("health", "--connect", endpoint)
    assert r.returncode == 0 and f"{sent} rejected" in r.stdout
    proc.terminate()
    assert proc.wait(10) == 0
    assert "Traceback" not in proc.stderr.read()


def test_send_names_the_first_command_that_reflects_the_message(driven_service):
    import threading

    proc, endpoint, robot = driven_service
    stop = threading.Event()

    def drive():
        while not stop.is_set():
            robot.step()

    driver = threading.Thread(target=drive, daemon=True)
    driver.start()
    try:
        x, y, z = robot.reach_target.tolist()
        r = _cds("send", "target", str(x), str(y), str(z), "--connect", endpoint)
    finally:
        stop.set()
        driver.join(10)
    assert r.returncode == 0, r.stderr
    assert "accepted by the service" in r.stdout and "first command reflecting it: seq " in r.stdout


def test_send_teleop_streams_the_pose_and_the_service_follows_it_then_stop_leaves(driven_service):
    import json
    import threading

    proc, endpoint, robot = driven_service
    stop = threading.Event()
    statuses = []

    def drive():
        while not stop.is_set():
            robot.step()
            statuses.extend(json.loads(raw) for raw in robot.drain(robot.statuses, decode=False))

    driver = threading.Thread(target=drive, daemon=True)
    driver.start()
    try:
        x, y, z = (robot.reach_target + [0.1, 0.05, 0.03]).tolist()
        r = _cds("send", "teleop", str(x), str(y), str(z), "--closure", "0.5", "--seconds", "1", "--connect", endpoint)
        assert r.returncode == 0 and "accepted by the service: cds/icub/teleop" in r.stdout, (r.stdout, r.stderr)
        assert "teleoperated for 1 s at 20 Hz" in r.stdout
        teleop = [st for st in statuses if st.get("phase") == "teleop"]
        assert teleop and teleop[-1]["teleop"]["closure"] == 0.5
        assert teleop[-1]["teleop"]["position"] == pytest.approx([x, y, z])
        r = _cds("send", "teleop", "--stop", "--connect", endpoint)
        assert r.returncode == 0 and "accepted by the service: cds/icub/teleop" in r.stdout, r.stderr
    finally:
        stop.set()
        driver.join(10)
    r = _cds("send", "teleop", "--connect", endpoint)
    assert r.returncode == 2 and "give X Y Z (and --closure), or --stop" in r.stderr


def test_send_target_help():
    r = _cds("send", "target", "--help")
    assert r.returncode == 0 and "X Y Z" in r.stdout and "position z [m]" in r.stdout


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_cds_sim_stops_cleanly_on_sigterm_and_sigint(small_grasp_set_path, sig):
    pytest.importorskip("pybullet")
    import signal

    from cds_service.config import ZenohSection
    from cds_service.service.session import open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    service = _serve(small_grasp_set_path, endpoint, "--mode", "router")  # a router: the watcher sees the sim
    watcher = open_session(ZenohSection(mode="peer", connect=[endpoint], listen=[]))
    sim = None
    try:
        deadline = time.monotonic() + 60  # the service loads placo and the model first
        while not list(watcher.liveliness().get("cds/icub/alive/service", timeout=1.0)):
            assert time.monotonic() < deadline, "the service did not come up"
        sim = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cds_service",
                "sim",
                "--realtime",
                "--duration",
                "60",
                "--connect",
                endpoint,
                "--listen",
                f"tcp/127.0.0.1:{free_port()}",
                "--timeout",
                "30",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.monotonic() + 60  # the sim streams once its token is up: it is running
        while not list(watcher.liveliness().get("cds/icub/alive/sim", timeout=1.0)):
            assert sim.poll() is None, sim.stderr.read()
            assert time.monotonic() < deadline, "the sim did not come up"
        sim.send_signal(getattr(signal, sig))
        assert sim.wait(20) == 0
        out, err = sim.communicate()
        assert "cds sim: stopped" in out and "Traceback" not in err
        # It closed its session: its liveliness token is gone.
        assert list(watcher.liveliness().get("cds/icub/alive/sim", timeout=1.0)) == []
    finally:
        watcher.close()
        for proc in (sim, service):
            if proc is not None and proc.poll() is None:
                proc.kill()
