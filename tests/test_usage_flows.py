"""docs/usage.md's real-time flow as a user types it, each command its own process, in the default topology.

The default topology: `cds serve` is an embedded Zenoh peer listening on loopback and every
other command connects to it as a client, so the service forwards between them (a recorder
sees the robot's joint states and the operator's targets). The only departure from the page:
a free port (``--listen tcp/127.0.0.1:PORT`` on every command) instead of 7447.
"""

import importlib.util
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("zenoh")
pytest.importorskip("pybullet")
pytest.importorskip("mcap")

from conftest import free_port  # noqa: E402


def _cds(*args, timeout=90):
    return subprocess.run([sys.executable, "-m", "cds_service", *args], capture_output=True, text=True, timeout=timeout)


def _start(*args):
    return subprocess.Popen(
        [sys.executable, "-m", "cds_service", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _until_healthy(endpoint, deadline_s=90):
    deadline = time.monotonic() + deadline_s
    while True:
        r = _cds("health", "--listen", endpoint, "--timeout", "2")
        if r.returncode == 0 or time.monotonic() > deadline:
            return r


def _until_ticking(endpoint, deadline_s=90):
    """The sim is up once a status line shows ticks (the service answers its joint states)."""
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        r = _cds("monitor", "--listen", endpoint, "--count", "1", "--timeout", "5")
        if r.returncode == 0 and r.stdout.strip():
            return r
    raise AssertionError("no status from the service: the sim did not start streaming")


class _Stack:
    """`cds serve` and `cds sim --realtime` on one endpoint; stopped (and their output kept) at close."""

    def __init__(self, model):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.serve = _start("serve", "--model", str(model), "--listen", self.endpoint)
        r = _until_healthy(self.endpoint)
        assert r.returncode == 0, (r.stdout, r.stderr, self.serve.poll())
        self.sim = _start("sim", "--realtime", "--listen", self.endpoint)
        _until_ticking(self.endpoint)

    def close(self):
        out = {}
        for name in ("sim", "serve"):
            proc = getattr(self, name)
            if proc.poll() is None:
                proc.terminate()
            out[name] = proc.communicate(timeout=30)
        return out


def _events(path):
    from cds_service.service.bridges.recording import read_events

    return [
        (key, {k: v for k, v in msg.items() if k not in ("seq", "sender", "v")}) for _, key, msg in read_events(path)
    ]


def test_record_and_replay_work_in_the_default_topology_and_replay_sends_the_same_commands(
    small_grasp_set_path, tmp_path
):
    stack = _Stack(small_grasp_set_path)
    try:
        ep = stack.endpoint
        rec = _start("record", "-o", str(tmp_path / "run.mcap"), "--duration", "120", "--listen", ep)
        time.sleep(3)  # the recorder's session is up (it asks the service for the joint names first)
        sends = [
            ("target", "-0.37", "0.10", "-0.035"),
            ("grasp", "pinch"),
            ("target", "-0.37", "0.10", "0.07", "--hold"),
        ]
        for args in sends:
            r = _cds("send", *args, "--listen", ep)
            assert r.returncode == 0 and "accepted by the service" in r.stdout, (args, r.stdout, r.stderr)
            time.sleep(0.5)
        r = _cds("health", "--listen", ep)
        assert r.returncode == 0 and r.stdout.startswith("alive: phase"), r.stdout
        if importlib.util.find_spec("viser") is not None:  # the view extra
            r = _cds("view", "--listen", ep, "--port", str(free_port()), "--duration", "1")
            assert r.returncode == 0 and r.stdout.count("\n") == 1 and r.stdout.startswith("cds view: open http")
            assert r.stderr == "", r.stderr
        r = _cds("monitor", "--listen", ep, "--count", "3")
        lines = r.stdout.splitlines()  # three status lines, and the sim's events that came meanwhile
        assert r.returncode == 0 and len([x for x in lines if x.startswith("t=")]) == 3, r.stdout
        assert all(x.startswith(("t=", "sim: ")) for x in lines), r.stdout
        time.sleep(0.5)
        rec.send_signal(signal.SIGINT)  # Ctrl-C: the recorder finishes its file and says what it wrote
        out, err = rec.communicate(timeout=60)
        assert rec.returncode == 0, err
    finally:
        logs = stack.close()
    written = out.splitlines()[-1]
    for stream in ("joint_state", "joint_command", "status", "events"):
        assert f"{stream} " in written, out
    assert "no joint states" not in out and "nothing to replay" not in out, out
    recorded = _events(tmp_path / "run.mcap")
    assert [key for key, _ in recorded] == ["target", "grasp", "target"], recorded
    assert recorded[1][1]["grasp"] == "pinch" and recorded[2][1]["hold"] is True
    for name, (stdout, stderr) in logs.items():  # no traceback, Rust path or library banner
        assert "Traceback" not in stderr and ".rs:" not in stderr + stdout, (name, stderr)
        assert "build time" not in stdout + stderr, name  # PyBullet's
    assert logs["sim"][0].splitlines()[:2] == [
        "cds sim: waiting for the service on cds/icub/joint_state (up to 30 s)",
        "cds sim: the cylinder stands at [-0.37, 0.1, -0.0345] (its events on cds/icub/sim/events):"
        " `cds send target -0.37 0.1 -0.0345` reaches for it",
    ], logs["sim"][0]

    # Into a fresh service: the same commands reach it (a second recorder there sees them).
    fresh = _Stack(small_grasp_set_path)
    try:
        rec = _start("record", "-o", str(tmp_path / "again.mcap"), "--duration", "60", "--listen", fresh.endpoint)
        time.sleep(3)
        r = _cds("replay", str(tmp_path / "run.mcap"), "--listen", fresh.endpoint)
        assert r.returncode == 0 and "replayed 3 message(s)" in r.stdout, (r.stdout, r.stderr)
        time.sleep(0.5)
        rec.send_signal(signal.SIGINT)  # Ctrl-C: the recorder finishes its file
        assert rec.wait(30) == 0
    finally:
        fresh.close()
    assert _events(tmp_path / "again.mcap") == recorded


def test_a_recording_with_nothing_sent_says_what_it_did_not_see_and_replay_refuses_it(small_grasp_set_path, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    serve = _start("serve", "--model", str(small_grasp_set_path), "--listen", endpoint)
    try:
        assert _until_healthy(endpoint).returncode == 0
        r = _cds("record", "-o", str(tmp_path / "idle.mcap"), "--duration", "3", "--listen", endpoint)
    finally:
        serve.terminate()
        serve.communicate(timeout=30)
    # The service publishes its status with no robot; nothing else was on the wire.
    assert r.returncode == 0, r.stderr
    assert "no joint states on cds/icub/joint_state" in r.stdout, r.stdout
    assert "nothing to replay" in r.stdout, r.stdout
    r = _cds("replay", str(tmp_path / "idle.mcap"), "--listen", endpoint)
    assert r.returncode == 2 and "no target, grasp or reset recorded" in r.stderr, r.stderr
    assert "<ns>" not in r.stderr and "/icub/cds/status" in r.stderr, r.stderr
