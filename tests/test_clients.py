"""The scripts in clients/ run against a real service (an in-process node on a loopback port)."""

import importlib.util
from pathlib import Path

import pytest
from conftest import free_port

zenoh = pytest.importorskip("zenoh")

CLIENTS = Path(__file__).resolve().parents[1] / "clients"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"clients_{name}", CLIENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def service(small_grasp_set):
    from cds_service.config import load_config
    from cds_service.service.control.loop import ControlLoop
    from cds_service.service.transport.node import ServiceNode

    port = free_port()
    config = load_config(overrides={"service.clock": "lockstep", "zenoh.listen": [f"tcp/127.0.0.1:{port}"]}, environ={})
    node = ServiceNode(ControlLoop(small_grasp_set, config), config)
    node.start()
    yield f"tcp/127.0.0.1:{port}", node
    assert node.shutdown()


def _client_conf(endpoint):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def test_the_protocol_only_robot_gets_every_state_answered(service):
    endpoint, node = service
    robot = _load("robot")
    applied = robot.main(_client_conf(endpoint), ticks=50)
    assert applied == 50


def test_send_gets_a_target_accepted_and_an_unknown_grasp_refused_by_name(service):
    endpoint, node = service
    send = _load("send")
    assert send.main(_client_conf(endpoint), "cds/icub/target", {"position": [-0.37, 0.10, -0.035]}) == "accepted"
    answer = send.main(_client_conf(endpoint), "cds/icub/grasp", {"grasp": "no_such_grasp"})
    assert "no_such_grasp" in answer


def test_monitor_prints_the_statuses_of_a_running_service(service, capsys):
    import threading

    endpoint, node = service
    robot, monitor = _load("robot"), _load("monitor")
    drive = threading.Thread(target=robot.main, args=(_client_conf(endpoint),), kwargs={"ticks": 200})
    drive.start()
    try:
        seen = monitor.main(_client_conf(endpoint), "cds/icub/status", count=5)
    finally:
        drive.join(30)
    assert len(seen) == 5 and all("phase" in s for s in seen)
    assert "IK position error" in capsys.readouterr().out


def test_the_sim_client_runs_a_trial(service):
    from cds_service.config import load_config

    endpoint, node = service
    sim = _load("sim_client")
    config = load_config(
        overrides={
            "zenoh.mode": "client",
            "zenoh.connect": [endpoint],
            "zenoh.listen": [],
            "service.clock": "lockstep",
        },
        environ={},
    )
    (result,) = sim.main(config, "reach", trials=1)
    assert result.converged or result.note  # a trial ran to an outcome


def test_the_perturbation_session_is_accepted_by_a_real_time_service(small_grasp_set):
    from cds_service.config import load_config
    from cds_service.service.control.loop import ControlLoop
    from cds_service.service.session import peer_of
    from cds_service.service.transport.node import ServiceNode
    from cds_service.sim.kinematic_robot import KinematicRobot

    port = free_port()
    config = load_config(overrides={"service.clock": "realtime", "zenoh.listen": [f"tcp/127.0.0.1:{port}"]}, environ={})
    loop = ControlLoop(small_grasp_set, config)
    node = ServiceNode(loop, config)
    node.start()
    robot = KinematicRobot(peer_of(config.zenoh), config.service.robot_id, loop.ik.nominal, loop.dt)
    try:
        robot.wait_for_service()
        session = _load("perturbation_session")
        assert session.main(["--connect", f"tcp/127.0.0.1:{port}"]) == 0
    finally:
        robot.close()
        assert node.shutdown()
