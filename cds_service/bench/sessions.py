"""``cds bench sessions``: the service's resident memory against the number of client sessions it has seen.

A user's script that sends each command from a session of its own, as ``cds send`` does,
opens and closes one session a command. This benchmark does that ``sessions`` times
against a real ``cds serve`` (real time, 200 Hz, on a loopback port, no robot): each
session is a Zenoh client that declares what ``cds send grasp`` declares (the errors,
accepted and status subscribers, a publisher on the grasp key), sends one grasp, waits for
the service's acknowledgement, and closes. Beside it, in the same run, the baseline: the
same sessions against a bare Zenoh peer process that declares the service's subscribers
and queryables and nothing else, so that what Zenoh itself keeps per session is told from
what the service keeps.

The service's resident memory (``/proc/<pid>/status``) is read after the first ``warmup``
sessions and then every ``every`` sessions; the figure is the growth from the first reading
to the last, in total and per session.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..config import ZenohSection
from ..service.protocol import Keys, decode_reply, encode_json
from ..service.session import free_loopback_port, open_session, wait_for_subscriber
from .soak import rss_kb

__all__ = ["run", "markdown"]

#: The bare peer of the baseline: the service's declarations on the robot's keys, nothing behind them.
_BARE_PEER = """
import sys, time, zenoh, json
endpoint, robot = sys.argv[1], sys.argv[2]
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("listen/endpoints", json.dumps([endpoint]))
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
s = zenoh.open(c)
keep = [s.declare_subscriber(f"cds/{robot}/{k}", lambda _s: None) for k in ("target", "grasp", "reset", "joint_state")]
keep += [s.declare_queryable(f"cds/{robot}/query/{q}", lambda _q: None) for q in ("health", "config", "models")]
keep += [s.declare_publisher(f"cds/{robot}/{k}") for k in ("status", "errors", "accepted", "joint_command")]
keep.append(s.liveliness().declare_token(f"cds/{robot}/alive/service"))
print("ready", flush=True)
while True:
    time.sleep(1)
"""


def _one_session(section: ZenohSection, keys: Keys, seq: int, acknowledged: bool) -> bool:
    """What one ``cds send grasp`` does on its session; True when the service acknowledged (or none is asked)."""
    session = open_session(section)
    try:
        accepted: list = []
        subs = [
            session.declare_subscriber(keys.errors, lambda _s: None),
            session.declare_subscriber(keys.accepted, lambda s: accepted.append(s.payload.to_bytes())),
            session.declare_subscriber(keys.status, lambda _s: None),
        ]
        pub = session.declare_publisher(keys.grasp)
        wait_for_subscriber(pub, 5.0)
        pub.put(encode_json({"grasp": "power_palm_down", "seq": seq}))
        ok = not acknowledged
        deadline = time.monotonic() + 2.0
        while acknowledged and not ok and time.monotonic() < deadline:
            ok = any(decode_reply(raw).get("seq") == seq for raw in list(accepted))
            time.sleep(0.002)
        for s in subs:
            s.undeclare()
        pub.undeclare()
        return ok
    finally:
        session.close()


def _measure(proc: subprocess.Popen, endpoint: str, sessions: int, warmup: int, every: int, acknowledged: bool):
    section = ZenohSection(mode="client", listen=[], connect=[endpoint])
    keys = Keys("icub")
    readings, answered, t0 = [], 0, time.monotonic()
    for n in range(1, sessions + 1):
        answered += _one_session(section, keys, n, acknowledged)
        if n == warmup or (n > warmup and (n - warmup) % every == 0) or n == sessions:
            time.sleep(0.2)  # what the last session left is freed before the reading
            readings.append((n, rss_kb(proc.pid)))
    return {"readings": readings, "answered": answered, "wall_s": time.monotonic() - t0}


def _start_service(model: str, endpoint: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "cds_service", "serve", "--model", model, "--listen", endpoint]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _wait_healthy(endpoint: str, timeout_s: float = 90.0) -> None:
    section = ZenohSection(mode="client", listen=[], connect=[endpoint])
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            session = open_session(section)
        except Exception:  # noqa: BLE001 - not listening yet
            time.sleep(0.5)
            continue
        try:
            if any(r.ok is not None for r in session.get(Keys("icub").query("health"), timeout=2.0)):
                return
        finally:
            session.close()
    raise RuntimeError(f"the service at {endpoint} did not answer its health query within {timeout_s:g} s")


def run(model: str | None, sessions: int = 10_000, warmup: int = 100, every: int = 1000, out=print) -> dict:
    """Both runs (the service, the bare peer); their readings and growth."""
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        if model is None:  # a small grasp set learned now (power_palm_down, the grasp each session sends)
            from .loop import bench_grasp_set

            model = str(Path(tmp) / "grasp_set.json")
            bench_grasp_set(None).save(model)
        for name in ("service", "bare zenoh peer"):
            endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
            if name == "service":
                proc = _start_service(model, endpoint)
                _wait_healthy(endpoint)
            else:
                proc = subprocess.Popen([sys.executable, "-c", _BARE_PEER, endpoint, "icub"], stdout=subprocess.PIPE)
                assert proc.stdout is not None and proc.stdout.readline().strip() == b"ready"
            try:
                got = _measure(proc, endpoint, sessions, warmup, every, acknowledged=name == "service")
            finally:
                proc.terminate()
                proc.wait(30)
            (n0, kb0), (n1, kb1) = got["readings"][0], got["readings"][-1]
            got["growth_kb"] = kb1 - kb0
            got["per_session_kb"] = (kb1 - kb0) / max(1, n1 - n0)
            out(
                f"{name}: {got['growth_kb']:+.0f} KB from session {n0} to {n1}"
                f" ({got['per_session_kb']:+.3f} KB a session); {got['wall_s']:.0f} s"
            )
            results[name] = got
    return results


def markdown(results: dict, command: str) -> str:
    """The report: each run's readings, its growth, and the target (within 2 MB after the first 100)."""
    lines = [
        "# Short-lived client sessions against the service: resident memory",
        "",
        f"Written by `{command}` (`cds_service/bench/sessions.py`): each session opens, declares what",
        "`cds send grasp` declares, sends one grasp, waits for the acknowledgement (the service) and",
        "closes. The baseline, in the same run, is a bare Zenoh peer with the service's declarations.",
        "",
        "| process | sessions | RSS after the first reading [KB] | RSS at the end [KB] | growth [KB] | per session [KB] |"
        " acknowledged |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, got in results.items():
        (n0, kb0), (n1, kb1) = got["readings"][0], got["readings"][-1]
        ack = got["answered"] if name == "service" else "-"
        lines.append(
            f"| {name} | {n0}..{n1} | {kb0:.0f} | {kb1:.0f} | {got['growth_kb']:+.0f} | {got['per_session_kb']:+.3f} |"
            f" {ack} |"
        )
    lines += ["", "Readings (sessions: RSS [KB]):", ""]
    for name, got in results.items():
        lines.append(f"- {name}: " + ", ".join(f"{n}: {kb:.0f}" for n, kb in got["readings"]))
    service = results.get("service")
    if service is not None:
        verdict = "met" if service["growth_kb"] <= 2048 else "not met"
        lines += ["", f"Target: the service within 2 MB (2048 KB) of its first reading: **{verdict}**."]
    return "\n".join(lines) + "\n"
