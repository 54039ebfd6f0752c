"""The Docker deployment without Docker: its files agree, its install script works, its access control holds."""

import dataclasses
import json
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from cds_service.config import load_config

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"


def _json5(path: Path) -> dict:
    """The shipped JSON5 files use comments, unquoted keys and trailing commas only."""
    text = re.sub(r"//[^\n]*", "", path.read_text())
    text = re.sub(r"([{\[,]\s*)([A-Za-z_][A-Za-z0-9_]*)\s*:", r'\1"\2":', text)
    text = re.sub(r",(\s*[}\]])", r"\1", text)
    return json.loads(text)


def acl_table(router: dict) -> str:
    """The table of docs/deployment.md ("Who may send what"), written from the router's rules."""
    acl = router["access_control"]
    who = {}
    for policy in acl["policies"]:
        for rule in policy["rules"]:
            who.setdefault(rule, set()).update(policy["subjects"])
    lines = ["| keys | messages in | identities |", "|---|---|---|"]
    for rule in acl["rules"]:
        if rule["permission"] != "allow" or "ingress" not in rule["flows"]:
            continue
        keys = ", ".join(f"`{k}`" for k in rule["key_exprs"])
        lines.append(f"| {keys} | {', '.join(rule['messages'])} | {', '.join(sorted(who.get(rule['id'], ())))} |")
    return "\n".join(lines) + "\n"


def test_the_deployment_page_names_the_senders_the_router_allows():
    page = (ROOT / "docs" / "deployment.md").read_text()
    assert acl_table(_json5(DOCKER / "config" / "router.json5")) in page
    protocol = (ROOT / "docs" / "protocol.md").read_text()
    assert "| `cds/<id>/reset` | in (operator) |" in protocol  # the router lets no other identity reset
    # One way to turn TLS on, in the three texts: replace the tcp endpoint, never add a tls one beside it.
    header = (DOCKER / "config" / "router.json5").read_text().split("{", 1)[0]
    override = (DOCKER / "compose.tls.yaml").read_text().split("services:", 1)[0]
    assert "REPLACE the tcp endpoint" in header and "tcp endpoint is REPLACED by tls/0.0.0.0:7447" in override
    assert "`tcp/0.0.0.0:7447` is **replaced** by\n`tls/0.0.0.0:7447`" in page
    assert not re.search(r"\badd\b[^.]*tls/0\.0\.0\.0:7447[^.]*to listen", header + override + page)


def test_compose_file_services_ports_and_config_paths_agree_with_the_shipped_files():
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    every = compose["services"]
    services = {n: s for n, s in every.items() if "profiles" not in s}
    assert set(services) == {"zenoh", "service", "sim"}
    sweep = {n: s for n, s in every.items() if s.get("profiles") == ["sweep"]}
    assert set(sweep) == {"ray-head", "ray-worker", "sweep"}
    for svc in sweep.values():  # one image, token authentication on every node
        assert svc["image"] == "cds_service:sweep" and svc["environment"]["RAY_AUTH_MODE"] == "token"
    assert sweep["ray-head"]["build"]["args"]["SWEEP"] == "1"
    assert "ray-head:6379" in sweep["ray-worker"]["command"]
    assert sweep["sweep"]["environment"]["RAY_ADDRESS"] == "ray-head:6379"
    assert all(
        (DOCKER / v.split(":")[0]).resolve().is_dir() or v.startswith("../out") for v in sweep["sweep"]["volumes"]
    )
    assert services["zenoh"]["image"].startswith("eclipse/zenoh:")
    assert services["zenoh"]["ports"] == ["7447:7447"]  # no port without a listener (no REST plugin is loaded)
    assert "plugins" not in _json5(DOCKER / "config" / "router.json5")
    for name, svc in services.items():
        for volume in svc["volumes"]:
            if isinstance(volume, dict):  # the learned model, made by `make demo`: never created if missing
                assert volume["type"] == "bind" and volume["read_only"]
                assert volume["source"].endswith("out/demo/grasp_set.json}")  # ${CDS_MODEL:-...}
                assert volume.get("bind", {}).get("create_host_path", False) is False
                continue
            host = volume.split(":")[0]
            assert (DOCKER / host).resolve().is_file(), f"{name}: {host} is not shipped"
    for name in ("service", "sim"):
        mounted = {v.split(":")[1]: v.split(":")[0] for v in services[name]["volumes"] if isinstance(v, str)}
        config = load_config(DOCKER / mounted["/etc/cds/cds.toml"], environ={})
        assert config.zenoh.mode == "client" and config.zenoh.connect == ["tcp/zenoh:7447"]
        assert config.zenoh.config_file in mounted  # the zenoh credentials file is mounted where the TOML says
    router = _json5(DOCKER / "config" / "router.json5")
    assert router["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    dictionary = router["transport"]["auth"]["usrpwd"]["dictionary_file"]
    assert dictionary in [v.split(":")[1] for v in services["zenoh"]["volumes"]]
    dockerfile = (DOCKER / "Dockerfile").read_text()
    # A numeric USER (hadolint DL3066): the uid the image creates its user with.
    assert "HEALTHCHECK" in dockerfile and "USER 10001" in dockerfile and "--uid 10001 cds" in dockerfile


def test_every_identity_has_credentials_and_a_subject():
    users = dict(line.split(":", 1) for line in (DOCKER / "config" / "credentials.txt").read_text().split())
    router = _json5(DOCKER / "config" / "router.json5")
    subjects = {u for s in router["access_control"]["subjects"] for u in s["usernames"]}
    assert set(users) == subjects == {"service", "sim", "operator"}
    for who, password in users.items():
        client = _json5(DOCKER / "config" / f"{who}-zenoh.json5")
        assert client["transport"]["auth"]["usrpwd"] == {"user": who, "password": password}


def test_install_script_installs_into_a_fresh_virtual_environment(tmp_path):
    venv = tmp_path / "venv"
    r = subprocess.run(
        ["bash", str(DOCKER / "install.sh"), str(venv), str(ROOT)], capture_output=True, text=True, timeout=900
    )
    assert r.returncode == 0, r.stderr[-2000:]
    r = subprocess.run(
        [str(venv / "bin" / "cds"), "config", "--check", str(DOCKER / "config" / "service.toml")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0 and "valid" in r.stdout


def test_a_session_is_described_by_the_listeners_it_opens():
    from cds_service.config import ZenohSection
    from cds_service.service.session import endpoints_text

    listen, connect = ["tcp/127.0.0.1:7447"], ["tcp/zenoh:7447"]
    assert endpoints_text(ZenohSection(mode="client", listen=listen, connect=connect)) == (
        "mode client, connect ['tcp/zenoh:7447']"  # the service's log in the deployment: no listener named
    )
    assert endpoints_text(ZenohSection(mode="peer", listen=listen, connect=[])) == (
        "mode peer, listen ['tcp/127.0.0.1:7447'], connect []"
    )


def _router_config(port: int, tmp_path: Path):
    import zenoh

    conf = _json5(DOCKER / "config" / "router.json5")
    conf["listen"]["endpoints"] = [f"tcp/127.0.0.1:{port}"]
    conf["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(DOCKER / "config" / "credentials.txt")
    path = tmp_path / "router.json"
    path.write_text(json.dumps(conf))
    return zenoh.Config.from_file(str(path))


def _client_config(port: int, who: str | None):
    from cds_service.config import ZenohSection

    return ZenohSection(
        mode="client",
        listen=[],
        connect=[f"tcp/127.0.0.1:{port}"],
        config_file=str(DOCKER / "config" / f"{who}-zenoh.json5") if who else "",
    )


def _close(sessions, node, router) -> None:
    """Close the clients' sessions, then the service, then the router."""
    for s in sessions:
        s.close()
    node.shutdown()
    router.close()


def _routed_service(tmp_path, grasp_set, **overrides):
    """A router-mode session with ``router.json5`` on a free loopback port, and the service behind it (started).

    Returns (router, node, port); the caller shuts the node down and closes the router.
    """
    import zenoh
    from conftest import free_port

    from cds_service.service.control.loop import ControlLoop
    from cds_service.service.transport.node import ServiceNode

    port = free_port()
    router = zenoh.open(_router_config(port, tmp_path))
    config = load_config(overrides=overrides, environ={})
    config.zenoh = _client_config(port, "service")
    node = ServiceNode(ControlLoop(grasp_set, config), config)
    node.start()
    return router, node, port


def test_only_the_operator_may_move_the_target_through_the_router(tmp_path, small_grasp_set):
    zenoh = pytest.importorskip("zenoh")
    pytest.importorskip("placo")
    from conftest import free_port

    from cds_service.errors import ConfigError
    from cds_service.service.control.loop import ControlLoop
    from cds_service.service.protocol import Keys, encode_json
    from cds_service.service.session import open_session, wait_for_subscriber
    from cds_service.service.transport.node import ServiceNode

    port = free_port()
    router = zenoh.open(_router_config(port, tmp_path))
    config = load_config(overrides={"service.clock": "realtime", "service.rate_hz": 50.0}, environ={})
    config.zenoh = _client_config(port, "service")
    loop = ControlLoop(small_grasp_set, config)
    node = ServiceNode(loop, config)
    thread = node.start()
    keys = Keys("icub")
    target = encode_json({"position": [-0.3, 0.1, 0.0], "seq": 1})
    try:
        accepted = []
        operator = open_session(_client_config(port, "operator"))
        operator.declare_subscriber(keys.accepted, lambda s: accepted.append(s.payload.to_bytes()))
        pub = operator.declare_publisher(keys.target)
        assert wait_for_subscriber(pub, 10.0)
        pub.put(target)
        deadline = time.monotonic() + 5.0
        while not accepted and time.monotonic() < deadline:
            time.sleep(0.01)
        assert accepted, "the operator's target never reached the service"

        # The sim identity is authenticated but not allowed to publish targets.
        sim = open_session(_client_config(port, "sim"))
        sim_pub = sim.declare_publisher(keys.target)
        rejected = loop.rejected
        for seq in range(2, 6):
            sim_pub.put(encode_json({"position": [-0.3, 0.1, 0.0], "seq": seq}))
        time.sleep(0.5)
        assert len(accepted) == 1 and loop.rejected == rejected  # dropped by the router, never seen by the service

        # Teleoperation likewise: the operator's reaches the service, the sim's is dropped by the router.
        teleop = {"position": [-0.3, 0.1, 0.0], "closure": 0.5}
        sim_teleop = sim.declare_publisher(keys.teleop)
        for seq in range(2, 6):
            sim_teleop.put(encode_json(teleop | {"seq": seq}))
        op_teleop = operator.declare_publisher(keys.teleop)
        assert wait_for_subscriber(op_teleop, 10.0)
        op_teleop.put(encode_json(teleop | {"seq": 1}))
        deadline = time.monotonic() + 5.0
        while len(accepted) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)
        keys_acked = [json.loads(a)["key"] for a in accepted]
        assert keys_acked == [keys.target, keys.teleop] and loop.rejected == rejected, keys_acked

        # Without credentials, or with a wrong password, the router refuses the session; the hints tell which.
        with pytest.raises(ConfigError, match="cannot open a zenoh session.*may require credentials"):
            open_session(_client_config(port, None))
        wrong = tmp_path / "wrong-password.json5"
        wrong.write_text('{ transport: { auth: { usrpwd: { user: "operator", password: "not-it" } } } }')
        with pytest.raises(ConfigError, match="refused the session: a wrong user or password"):
            open_session(dataclasses.replace(_client_config(port, None), config_file=str(wrong)))
        absent = free_port()  # a client names no listener: it opens none
        with pytest.raises(
            ConfigError,
            match=rf"\(mode client, connect \['tcp/127.0.0.1:{absent}'\]\): .*"
            "Nothing accepts connections at .*: is the router",
        ):
            open_session(_client_config(absent, "operator"))
        assert thread.is_alive()  # the service keeps running
        replies = list(operator.get(keys.query("health"), timeout=3.0))
        assert replies and replies[0].ok is not None
        sim.close()
        operator.close()
    finally:
        node.shutdown()
        router.close()


def _make_certs(folder: Path, names=("localhost",), clients=()) -> Path:
    """A CA and a router certificate for ``names``, and a client certificate per name of ``clients``, by the shipped scripts."""
    runs = [("make-certs.sh", [str(folder), *names])] + [("make-client-cert.sh", [str(folder), c]) for c in clients]
    for script, args in runs:
        r = subprocess.run(["bash", str(DOCKER / "tls" / script), *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
    return folder


def _mtls_client(port: int, ca: Path, cert: Path | None = None, mtls: bool = True):
    """A client of the loopback router on ``port`` over TLS; ``cert``: the stem of its certificate and key."""
    from cds_service.config import ZenohSection

    return ZenohSection(
        mode="client",
        listen=[],
        connect=[f"tls/localhost:{port}"],
        tls_root_ca=str(ca),
        tls_enable_mtls=mtls,
        tls_client_certificate=f"{cert}.pem" if cert else "",
        tls_client_private_key=f"{cert}.key" if cert else "",
    )


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """A CA and a router certificate for localhost, made by the shipped script (as docs/deployment.md says)."""
    return _make_certs(tmp_path_factory.mktemp("certs"), ("localhost", "127.0.0.1"))


def _set(conf: dict, path: str, value) -> None:
    *parents, leaf = path.split("/")
    for key in parents:
        conf = conf.setdefault(key, {})
    conf[leaf] = value


def _router_over_tls(certs: Path | None = None, port: int | None = None) -> dict:
    """router.json5 with docker/compose.tls.yaml's zenohd ``--cfg`` overrides applied, as the router applies them.

    With ``certs`` and ``port``: the container's /etc/zenoh/tls is ``certs`` and the endpoint a loopback port.
    """
    zenoh = yaml.safe_load((DOCKER / "compose.tls.yaml").read_text())["services"]["zenoh"]
    command = zenoh["command"]
    assert command[:2] == ["-c", "/etc/zenoh/router.json5"]  # the shipped file, then the overrides
    conf = _json5(DOCKER / "config" / "router.json5")
    for flag, item in zip(command[2::2], command[3::2], strict=True):
        assert flag == "--cfg"
        key, _, value = item.partition(":")
        _set(conf, key, json.loads(value))
    if certs is not None:
        (mount,) = zenoh["volumes"]
        for key, path in conf["transport"]["link"]["tls"].items():
            conf["transport"]["link"]["tls"][key] = path.replace(mount["target"], str(certs))
        conf["listen"]["endpoints"] = [
            e.replace("0.0.0.0:7447", f"127.0.0.1:{port}") for e in conf["listen"]["endpoints"]
        ]
        conf["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(DOCKER / "config" / "credentials.txt")
    return conf


def test_the_tls_override_replaces_the_plain_listener_and_sets_what_the_docs_say(certs):
    conf = _router_over_tls()
    assert conf["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]  # replaced: no plain tcp listener stays
    tls = conf["transport"]["link"]["tls"]
    assert tls == {
        "root_ca_certificate": "/etc/zenoh/tls/ca.pem",
        "listen_certificate": "/etc/zenoh/tls/router.pem",
        "listen_private_key": "/etc/zenoh/tls/router.key",
    }
    assert conf["transport"]["auth"]["usrpwd"] and conf["access_control"]["enabled"]  # unchanged under TLS
    page = (ROOT / "docs" / "deployment.md").read_text()
    for key, path in tls.items():  # the docs' block names the same keys and files
        assert re.search(rf'{key}: "{re.escape(path)}"', page), key
    assert "docker/compose.tls.yaml" in page and "compose.tls.yaml" in (DOCKER / "config" / "router.json5").read_text()
    services = yaml.safe_load((DOCKER / "compose.tls.yaml").read_text())["services"]
    (mount,) = services["zenoh"]["volumes"]
    assert mount["type"] == "bind" and mount["read_only"] and mount["source"] == "${CDS_TLS_DIR:-./tls/out}"
    assert {p.rsplit("/", 1)[1] for p in tls.values()} <= {f.name for f in certs.iterdir()}  # what make-certs.sh writes
    plain = yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]
    for name in ("service", "sim"):
        env, (ca,) = services[name]["environment"], services[name]["volumes"]
        assert ca["source"] == "${CDS_TLS_DIR:-./tls/out}/ca.pem" and ca["target"] == env["CDS_ZENOH_TLS_ROOT_CA"]
        toml = next(v.split(":")[0] for v in plain[name]["volumes"] if isinstance(v, str) and v.endswith("cds.toml:ro"))
        config = load_config(DOCKER / toml, environ={**env, "CDS_ZENOH_TLS_ROOT_CA": str(certs / "ca.pem")})
        assert config.zenoh.connect == ["tls/zenoh:7447"] and config.zenoh.tls_root_ca.endswith("ca.pem")


def _tls_client(port: int, who: str | None, ca: Path | None, scheme: str = "tls"):
    from cds_service.config import ZenohSection

    host = "localhost" if scheme == "tls" else "127.0.0.1"
    return ZenohSection(
        mode="client",
        listen=[],
        connect=[f"{scheme}/{host}:{port}"],
        config_file=str(DOCKER / "config" / f"{who}-zenoh.json5") if who else "",
        tls_root_ca=str(ca) if ca else "",
    )


def test_tls_credentials_and_access_control_together_let_only_the_operator_move_the_robot(
    tmp_path, certs, small_grasp_set
):
    zenoh = pytest.importorskip("zenoh")
    pytest.importorskip("placo")
    from conftest import free_port

    from cds_service.errors import ConfigError
    from cds_service.service.control.loop import ControlLoop
    from cds_service.service.protocol import Keys, encode_json
    from cds_service.service.session import open_session, wait_for_subscriber
    from cds_service.service.transport.node import ServiceNode
    from cds_service.sim.kinematic_robot import KinematicRobot

    port = free_port()
    conf = _router_over_tls(certs, port)  # as docker/compose.tls.yaml runs it: TLS only, no plain tcp endpoint
    assert conf["listen"]["endpoints"] == [f"tls/127.0.0.1:{port}"]
    (tmp_path / "router.json").write_text(json.dumps(conf))
    router = zenoh.open(zenoh.Config.from_file(str(tmp_path / "router.json")))
    ca = certs / "ca.pem"
    config = load_config(overrides={"service.clock": "lockstep", "service.rate_hz": 100.0}, environ={})
    config.zenoh = _tls_client(port, "service", ca)
    loop = ControlLoop(small_grasp_set, config)
    node = ServiceNode(loop, config)
    thread = node.start()
    robot = operator = None
    try:
        robot = KinematicRobot(_tls_client(port, "sim", ca), "icub", loop.ik.nominal, loop.dt)
        robot.wait_for_service()
        for _ in range(3):
            robot.step()
        q0 = robot.q.copy()
        operator = open_session(_tls_client(port, "operator", ca))
        keys = Keys("icub")
        pub = operator.declare_publisher(keys.target)
        assert wait_for_subscriber(pub, 10.0)
        p, _ = loop.ik.frame_pose(loop.ik.frame_name("power"))
        pub.put(encode_json({"position": (p + np.array([-0.12, -0.06, -0.04])).tolist(), "seq": 1}))
        moved = 0.0
        for _ in range(100):
            robot.step()
            moved = float(np.abs(robot.q - q0).max())
        assert loop.phase in ("reaching", "converged") and moved > 0.05, (loop.phase, moved)

        # Each missing piece alone keeps a client out: the CA, the credentials, TLS itself.
        for section, hint in (
            (_tls_client(port, "operator", None), "is TLS but no tls_root_ca is set"),
            (_tls_client(port, None, ca), "may require credentials"),
            (_tls_client(port, "operator", ca, scheme="tcp"), rf"tcp/127.0.0.1:{port} answers in TLS: connect to tls/"),
        ):
            with pytest.raises(ConfigError, match=f"cannot open a zenoh session.*{hint}"):
                open_session(section)
        assert thread.is_alive()
    finally:
        for s in (operator, robot):
            if s is not None:
                s.close()
        node.shutdown()
        router.close()


def test_tls_settings_zenoh_would_refuse_late_are_refused_by_name(tmp_path, certs):
    from cds_service.errors import ConfigError

    with pytest.raises(ConfigError, match="tls_certificate and tls_private_key go together"):
        load_config(overrides={"zenoh.tls_certificate": str(certs / "router.pem")}, environ={})
    with pytest.raises(ConfigError, match="a tls/ endpoint needs tls_certificate"):
        load_config(overrides={"zenoh.listen": ["tls/127.0.0.1:7447"]}, environ={})
    with pytest.raises(ConfigError, match="tls_root_ca = .*: no such file"):
        load_config(overrides={"zenoh.tls_root_ca": str(tmp_path / "missing.pem")}, environ={})
    config = load_config(
        overrides={
            "zenoh.listen": ["tls/127.0.0.1:7447"],
            "zenoh.tls_certificate": str(certs / "router.pem"),
            "zenoh.tls_private_key": str(certs / "router.key"),
        },
        environ={},
    )
    assert config.zenoh.tls_certificate.endswith("router.pem")


def test_each_tls_file_is_opened_and_checked_for_what_it_must_be(tmp_path, certs):
    from cds_service.errors import ConfigError

    def check(**tls):
        return load_config(overrides={f"zenoh.{k}": str(v) for k, v in tls.items()}, environ={})

    assert check(tls_root_ca=certs / "ca.pem").zenoh.tls_root_ca.endswith("ca.pem")
    with pytest.raises(ConfigError, match=r"tls_root_ca = .*: a directory, not a CA certificate file"):
        check(tls_root_ca=certs)
    with pytest.raises(ConfigError, match=r"tls_root_ca = .*router.key.*: holds a private key, not a CA certificate"):
        check(tls_root_ca=certs / "router.key")
    with pytest.raises(ConfigError, match=r"tls_root_ca = .*router.pem.*: a certificate that is not a CA"):
        check(tls_root_ca=certs / "router.pem")
    (tmp_path / "notes.pem").write_text("not a certificate\n")
    with pytest.raises(ConfigError, match=r"tls_root_ca = .*: not a PEM file"):
        check(tls_root_ca=tmp_path / "notes.pem")
    with pytest.raises(ConfigError, match=r"tls_certificate = .*: holds a private key, not a certificate .*swapped"):
        check(tls_certificate=certs / "router.key", tls_private_key=certs / "router.pem")
    other = _make_certs(tmp_path / "other")  # a second CA and router key pair, made the same way
    with pytest.raises(ConfigError, match=r"tls_private_key = .* is not the key of tls_certificate"):
        check(tls_certificate=certs / "router.pem", tls_private_key=other / "router.key")


def test_the_router_acl_covers_the_ros2_topics_as_it_covers_the_native_keys(tmp_path, small_grasp_set):
    zenoh = pytest.importorskip("zenoh")
    pytest.importorskip("placo")
    pytest.importorskip("rosbags")
    from conftest import free_port
    from rigs import RosPeer

    from cds_service.service.bridges.ros2 import Ros2Codec
    from cds_service.service.control.loop import ControlLoop
    from cds_service.service.session import open_session
    from cds_service.service.transport.node import ServiceNode
    from cds_service.sim.kinematic_robot import KinematicRobot

    port = free_port()
    router = zenoh.open(_router_config(port, tmp_path))
    config = load_config(
        overrides={"service.clock": "lockstep", "service.rate_hz": 100.0, "ros2.enabled": True}, environ={}
    )
    config.zenoh = _client_config(port, "service")
    loop = ControlLoop(small_grasp_set, config)
    node = ServiceNode(loop, config)
    node.start()
    sessions = []
    try:
        robot = KinematicRobot(_client_config(port, "sim"), "icub", loop.ik.nominal, loop.dt)
        sessions.append(robot)
        robot.wait_for_service()
        codec = Ros2Codec()
        p, _ = loop.ik.frame_pose(loop.ik.frame_name("power"))
        target = p + np.array([-0.12, -0.06, -0.04])
        # The sim identity may not publish a ROS target: the router drops it.
        sim_ros = open_session(_client_config(port, "sim"))
        sessions.append(sim_ros)
        RosPeer(sim_ros, codec).pose(target)
        for _ in range(20):
            robot.step()
        assert loop.phase == "idle" and loop.state.target_world is None
        # The operator may, and sees the service's ROS graph through the router.
        operator = open_session(_client_config(port, "operator"))
        sessions.append(operator)
        tokens = [r.ok for r in operator.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok]
        assert len(tokens) == 8  # the node, 4 publishers, 3 subscriptions
        from cds_service.service.bridges.ros2 import CLOCK, LOG, topic_key

        clocks, logs = [], []
        watch = [
            operator.declare_subscriber(topic_key(0, "/clock", CLOCK, codec.type_hash(CLOCK)), clocks.append),
            operator.declare_subscriber(topic_key(0, "/rosout", LOG, codec.type_hash(LOG)), logs.append),
        ]
        peer = RosPeer(operator, codec)
        deadline = time.monotonic() + 5.0
        while not peer.pub_target.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        peer.pose(target)
        deadline = time.monotonic() + 5.0
        while loop.state.target_world is None and time.monotonic() < deadline:
            robot.step()
        q0 = robot.q.copy()
        for _ in range(30):
            robot.step()
        assert loop.phase == "reaching" and np.abs(robot.q - q0).max() > 0.01
        assert peer.commands.qsize() > 0  # the operator receives the ROS joint commands
        assert clocks  # and the robot's clock
        peer.grasp("no_such_grasp")  # a rejection: on /rosout through the router
        deadline = time.monotonic() + 5.0
        while not logs and time.monotonic() < deadline:
            robot.step()
        assert logs
        for sub in watch:
            sub.undeclare()
        peer.reset()  # the operator may reset over ROS too
        deadline = time.monotonic() + 5.0
        while loop.phase == "reaching" and time.monotonic() < deadline:
            robot.step()
        assert loop.phase != "reaching"
    finally:
        _close(sessions, node, router)


def test_only_the_service_answers_queries_and_speaks_on_its_keys_through_the_router(tmp_path, small_grasp_set):
    pytest.importorskip("zenoh")
    pytest.importorskip("placo")
    from cds_service.service.protocol import decode_json, decode_reply, encode_json
    from cds_service.service.session import open_session

    router, node, port = _routed_service(
        tmp_path, small_grasp_set, **{"service.clock": "lockstep", "service.watchdog_timeout_s": 0.05}
    )
    sessions = []
    try:
        sim = open_session(_client_config(port, "sim"))
        sessions.append(sim)

        def spoof(query):  # a hostile answer, from an identity that may not answer
            query.reply(query.key_expr, encode_json({"alive": True, "phase": "SPOOFED-BY-SIM"}))

        spoofers = [sim.declare_queryable(f"cds/icub/query/{name}", spoof) for name in ("health", "models")]
        fake_token = sim.liveliness().declare_token("cds/icub/alive/service")
        operator = open_session(_client_config(port, "operator"))
        sessions.append(operator)
        import queue

        statuses: queue.SimpleQueue = queue.SimpleQueue()
        watch = operator.declare_subscriber("cds/icub/status", lambda s: statuses.put(s.payload.to_bytes()))
        time.sleep(0.3)  # the sim's declarations reach the router (where the denied ones stop): no event tells
        for _ in range(3):
            sim.put("cds/icub/status", encode_json({"phase": "SPOOFED-BY-SIM"}))  # only the service may
        replies = [decode_json(r.ok.payload.to_bytes()) for r in operator.get("cds/icub/query/health", timeout=3.0)]
        assert len(replies) == 1 and replies[0]["phase"] != "SPOOFED-BY-SIM" and replies[0]["clock"] == "lockstep"
        models = [decode_reply(r.ok.payload.to_bytes()) for r in operator.get("cds/icub/query/models", timeout=3.0)]
        assert len(models) == 1 and "joints" in models[0]
        tokens = [str(r.ok.key_expr) for r in operator.liveliness().get("cds/icub/alive/**", timeout=2.0) if r.ok]
        assert tokens == ["cds/icub/alive/service"]  # the service's own, once: the sim's copy never got through
        seen = [statuses.get(timeout=3.0) for _ in range(5)]  # the service's watchdog statuses do arrive
        while not statuses.empty():
            seen.append(statuses.get_nowait())
        assert not any(b"SPOOFED" in s for s in seen)
        watch.undeclare()
        fake_token.undeclare()
        for q in spoofers:
            q.undeclare()
    finally:
        _close(sessions, node, router)


def test_mutual_tls_lets_in_only_clients_with_a_certificate_of_the_ca(tmp_path, certs):
    pytest.importorskip("zenoh")
    from conftest import free_port

    from cds_service.config import ZenohSection
    from cds_service.errors import ConfigError
    from cds_service.service.session import open_session

    # two CAs, each with a client certificate for "operator"
    ours, theirs = (_make_certs(tmp_path / n, clients=("operator",)) for n in ("ours", "theirs"))
    port = free_port()
    router = open_session(
        ZenohSection(
            mode="router",
            listen=[f"tls/127.0.0.1:{port}"],
            connect=[],
            tls_root_ca=str(ours / "ca.pem"),
            tls_certificate=str(ours / "router.pem"),
            tls_private_key=str(ours / "router.key"),
            tls_enable_mtls=True,
        )
    )

    ca = ours / "ca.pem"
    try:
        open_session(_mtls_client(port, ca, ours / "operator")).close()  # a certificate of our CA: in
        with pytest.raises(ConfigError, match="cannot open a zenoh session"):
            open_session(_mtls_client(port, ca, theirs / "operator"))  # a certificate of another CA: refused
        with pytest.raises(ConfigError, match="cannot open a zenoh session"):
            open_session(_mtls_client(port, ca, mtls=False))  # no certificate at all: refused
        with pytest.raises(
            ConfigError, match="tls_enable_mtls = true with connect endpoints needs tls_client_certificate"
        ):
            open_session(_mtls_client(port, ca))
    finally:
        router.close()


def test_certificates_can_be_the_identities_of_the_access_control(tmp_path):
    """Mutual TLS with router.json5's rules, its subjects matched by certificate common name instead of user name."""
    zenoh = pytest.importorskip("zenoh")
    from conftest import free_port

    from cds_service.service.protocol import Keys, encode_json
    from cds_service.service.session import open_session

    _make_certs(tmp_path, clients=("sim", "operator"))
    port = free_port()
    conf = _json5(DOCKER / "config" / "router.json5")
    del conf["transport"]["auth"]  # no passwords: the certificate is the identity
    for subject in conf["access_control"]["subjects"]:
        subject["cert_common_names"] = subject.pop("usernames")
    conf["listen"]["endpoints"] = [f"tls/127.0.0.1:{port}"]
    conf["transport"]["link"] = {
        "tls": {
            "root_ca_certificate": str(tmp_path / "ca.pem"),
            "listen_certificate": str(tmp_path / "router.pem"),
            "listen_private_key": str(tmp_path / "router.key"),
            "enable_mtls": True,
        }
    }
    (tmp_path / "router.json").write_text(json.dumps(conf))
    router = zenoh.open(zenoh.Config.from_file(str(tmp_path / "router.json")))

    keys, sessions = Keys("icub"), []
    try:
        operator, sim = (
            open_session(_mtls_client(port, tmp_path / "ca.pem", tmp_path / who)) for who in ("operator", "sim")
        )
        sessions += [operator, sim]
        heard = {"operator": [], "sim": [], "state": []}
        for who, session in (("operator", operator), ("sim", sim)):
            session.declare_subscriber(keys.target, lambda s, w=who: heard[w].append(json.loads(s.payload.to_bytes())))
        operator.declare_subscriber(keys.joint_state, lambda s: heard["state"].append(json.loads(s.payload.to_bytes())))
        by_sim, by_operator = sim.declare_publisher(keys.target), operator.declare_publisher(keys.target)
        state_by_sim = sim.declare_publisher(keys.joint_state)

        def operators_targets(who):
            return [m["seq"] for m in heard[who] if m["seq"] >= 100]

        # The routes through the router stand both ways before anything is judged (a publisher matches its own
        # session's subscriber at once, so matching says nothing about the router): the sim's state reaches the
        # operator (a key the sim may publish), and the operator's target reaches the sim.
        deadline, seq = time.monotonic() + 10.0, 100
        while not (heard["state"] and operators_targets("sim")) and time.monotonic() < deadline:
            state_by_sim.put(encode_json({"marker": "before"}))
            by_operator.put(encode_json({"position": [-0.3, 0.1, 0.0], "seq": seq}))  # CN=operator: allowed
            seq += 1
            time.sleep(0.05)
        assert heard["state"] and operators_targets("sim"), "the router never passed the allowed messages"
        for seq in range(1, 6):
            by_sim.put(encode_json({"position": [-0.3, 0.1, 0.0], "seq": seq}))  # CN=sim: denied
        state_by_sim.put(encode_json({"marker": "after"}))  # sent after them, on the same link: allowed
        deadline = time.monotonic() + 5.0
        while "after" not in [m.get("marker") for m in heard["state"]] and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "after" in [m.get("marker") for m in heard["state"]]
        time.sleep(0.3)  # the sim's targets, sent before its last state, would have reached the operator by now
        # Each session hears its own puts locally (the router is not asked); through the router the
        # operator's targets reached the sim, and none of the sim's reached the operator.
        assert [m["seq"] for m in heard["sim"] if m["seq"] < 100] == [1, 2, 3, 4, 5]
        assert [m["seq"] for m in heard["operator"] if m["seq"] < 100] == []
    finally:
        for s in sessions:
            s.close()
        router.close()
