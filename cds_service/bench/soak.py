"""``cds bench soak``: the service and its clients left running, as a user leaves a robot running.

Processes, each a real ``cds`` command on loopback: ``cds serve`` (real time, 200 Hz, a
router so the others reach each other through it), ``cds sim --realtime`` (PyBullet),
and optionally ``cds record`` and ``cds view``; with ``--ros2`` the service's ROS 2 bridge
runs too. This process is the outside sender: every ``period_s`` it sends a target (from
the service's workspace) or switches the grasp, and it times each target's reaction,
from the send to the first status that reports the new target.

Every ``sample_s`` it reads each process's resident memory (``/proc/<pid>/status``) and
the service's health. The report per process is the resident-memory slope [KB/min]
from a least-squares line over every sample after the first ``warmup_s`` (start-up
allocations are not growth), the tick rate from the health's tick count over the run,
the overruns and rejections, and the reaction p50/p99 in the first minute after the
warm-up and in the last minute.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..config import ZenohSection
from ..kinematics.body import clear_of
from ..service.protocol import decode_json, decode_reply, encode_json
from ..service.session import free_loopback_port, open_session

__all__ = ["markdown", "rss_kb", "run", "slope_kb_per_min"]

#: Targets are drawn this much farther [m] from the body and the table than the service's margins
#: (the body moves a little from the home posture the models query describes it at).
_KEEP_CLEAR_M = 0.05


def rss_kb(pid: int) -> float | None:
    """Resident memory of process ``pid`` [KB] (None once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return float(line.split()[1])
    except OSError:
        return None
    return None


def slope_kb_per_min(t_s: np.ndarray, kb: np.ndarray) -> float:
    """The least-squares slope of resident memory against time [KB/min]."""
    if len(t_s) < 3:
        return float("nan")
    return float(np.polyfit(t_s / 60.0, kb, 1)[0])


class _Sender:
    """The outside sender: targets and grasp switches on a period, each target's reaction timed."""

    def __init__(
        self,
        session,
        robot_id: str,
        workspace: tuple[list, list],
        grasps: list[str],
        seed: int = 0,
        keep_out: dict | None = None,
    ):
        self.session, self.rng = session, np.random.default_rng(seed)
        self.lo, self.hi = np.array(workspace[0]), np.array(workspace[1])
        self.keep_out = keep_out  # the models query's: targets are drawn clear of it (a refused one never shows)
        self.grasps = grasps
        self.pub_target = session.declare_publisher(f"cds/{robot_id}/target")
        self.pub_grasp = session.declare_publisher(f"cds/{robot_id}/grasp")
        self.seq = 0
        self.pending: list[tuple[float, np.ndarray]] = []  # (send time, target) not yet seen in a status
        self.reactions: list[tuple[float, float]] = []  # (send time [s, monotonic], reaction [s])
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(f"cds/{robot_id}/status", self._on_status)

    def _on_status(self, sample) -> None:  # zenoh's thread: compare and record, publish nothing
        now = time.monotonic()
        try:
            target = decode_json(sample.payload.to_bytes()).get("target")
        except Exception:  # noqa: BLE001 - a status we cannot read times nothing
            return
        if target is None:
            return
        with self._lock:
            for k, (t_send, sent) in enumerate(self.pending):
                if np.allclose(target, sent, atol=1e-9):
                    self.reactions.append((t_send, now - t_send))
                    del self.pending[: k + 1]  # older targets were replaced before they showed
                    return

    def send(self) -> None:
        """A target (every other time) or a grasp switch."""
        self.seq += 1
        if self.seq % 2:
            target = self.rng.uniform(self.lo, self.hi)
            while self.keep_out is not None and not clear_of(self.keep_out, target, _KEEP_CLEAR_M):
                target = self.rng.uniform(self.lo, self.hi)
            with self._lock:
                self.pending.append((time.monotonic(), target))
            self.pub_target.put(encode_json({"position": target.tolist(), "seq": self.seq, "sender": "soak"}))
        else:
            grasp = str(self.rng.choice(self.grasps))
            self.pub_grasp.put(encode_json({"grasp": grasp, "seq": self.seq, "sender": "soak"}))

    def close(self) -> None:
        """Undeclare."""
        for entity in (self._sub, self.pub_target, self.pub_grasp):
            entity.undeclare()


def _query(session, key: str) -> dict | None:
    for reply in session.get(key, timeout=2.0):
        if reply.ok is not None:
            return decode_reply(reply.ok.payload.to_bytes())
    return None


def _start(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "cds_service", *args], stdout=log.open("w"), stderr=subprocess.STDOUT
    )


def _processes(
    model: str, minutes: float, port: int, folder: Path, ros2: bool, record: bool, view: bool, rate: float
) -> dict:
    """Start ``cds serve`` and its clients; name -> process."""
    run_s = 60.0 * minutes
    endpoint = f"tcp/127.0.0.1:{port}"
    conf = folder / "soak.toml"
    conf.write_text(f"[ros2]\nenabled = {'true' if ros2 else 'false'}\n")
    client = ["--mode", "client", "--connect", endpoint]
    procs = {
        "service": _start(
            [
                "serve",
                "--config",
                str(conf),
                "--model",
                model,
                "--rate",
                f"{rate:g}",
                "--mode",
                "router",
                "--listen",
                endpoint,
                "--duration",
                f"{run_s + 30:g}",
            ],
            folder / "service.log",
        )
    }
    time.sleep(3.0)  # the router listens before the clients connect (they would retry, but noisily)
    procs["sim"] = _start(
        ["sim", "--realtime", "--rate", f"{rate:g}", "--duration", f"{run_s + 20:g}", *client], folder / "sim.log"
    )
    if record:
        procs["record"] = _start(
            ["record", "-o", str(folder / "soak.mcap"), "--duration", f"{run_s + 10:g}", *client], folder / "record.log"
        )
    if view:
        procs["view"] = _start(
            ["view", "--port", str(free_loopback_port()), "--duration", f"{run_s + 10:g}", *client], folder / "view.log"
        )
    return procs


def _drive(session, procs: dict, sender: _Sender, into: tuple, run_s: float, period_s: float, sample_s: float, out):
    """Send on the period and sample on another, for ``run_s`` or until SIGINT/SIGTERM; samples go ``into``."""
    samples, health = into
    stop = threading.Event()
    main = threading.current_thread() is threading.main_thread()  # signals reach the main thread only
    sigs = (signal.SIGINT, signal.SIGTERM) if main else ()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in sigs}
    try:
        _sample_and_send(session, procs, sender, (samples, health), run_s, (period_s, sample_s), stop, out)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _sample_and_send(session, procs, sender, into, run_s, periods, stop, out) -> None:
    samples, health = into
    period_s, sample_s = periods
    t0 = time.monotonic()
    next_send, next_sample = t0 + period_s, t0
    while (now := time.monotonic()) < t0 + run_s and not stop.is_set():
        if now >= next_sample:
            for name, p in procs.items():
                kb = rss_kb(p.pid)
                if kb is not None:
                    samples[name].append((now - t0, kb))
            h = _query(session, "cds/icub/query/health")
            if h is not None:
                health.append((now - t0, h))
            next_sample += sample_s
            mem = ", ".join(f"{n} {samples[n][-1][1] / 1024:.1f} MB" for n in procs if samples[n])
            out(f"  [{(now - t0) / 60:5.1f} min] {mem}")
        if now >= next_send:
            sender.send()
            next_send += period_s
        stop.wait(max(0.0, min(next_send, next_sample) - time.monotonic()))


def _reaction(reactions: list, t0: float, t1: float) -> dict:
    got = np.array([r for t, r in reactions if t0 <= t < t1])
    if got.size == 0:
        return {"n": 0, "p50_ms": None, "p99_ms": None}
    return {
        "n": int(got.size),
        "p50_ms": float(np.percentile(got, 50) * 1e3),
        "p99_ms": float(np.percentile(got, 99) * 1e3),
    }


def run(
    minutes: float = 30.0,
    model: str | None = None,
    ros2: bool = False,
    record: bool = False,
    view: bool = False,
    period_s: float = 2.0,
    sample_s: float = 10.0,
    warmup_s: float = 60.0,
    rate: float = 200.0,
    out=print,
) -> dict:
    """Run the soak for ``minutes``; the report (see the module docstring)."""
    folder = Path(tempfile.mkdtemp(prefix="cds-soak-"))
    if model is None and Path("out/demo/grasp_set.json").is_file():  # the demo's three grasps, when made
        model = "out/demo/grasp_set.json"
    if model is None:
        from .loop import bench_grasp_set

        model = str(folder / "grasp_set.json")
        bench_grasp_set(None).save(model)
    port = free_loopback_port()
    procs = _processes(model, minutes, port, folder, ros2, record, view, rate)
    session = open_session(
        ZenohSection(mode="client", connect=[f"tcp/127.0.0.1:{port}"], listen=[], multicast_scouting=False)
    )
    samples: dict[str, list] = {name: [] for name in procs}
    health: list[tuple[float, dict]] = []
    try:
        deadline = time.monotonic() + 20.0
        models = None
        while models is None and time.monotonic() < deadline:
            models = _query(session, "cds/icub/query/models")
        if models is None:
            raise RuntimeError(f"the service did not answer within 20 s (logs in {folder})")
        ws = models["workspace"]
        sender = _Sender(
            session, "icub", (ws["min"], ws["max"]), list(models["grasps"]), keep_out=models.get("keep_out")
        )
        t0 = time.monotonic()
        _drive(session, procs, sender, (samples, health), 60.0 * minutes, period_s, sample_s, out)
        t_end = time.monotonic() - t0
        reactions = [(t - t0, r) for t, r in sender.reactions]
        sender.close()
    finally:
        session.close()
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
    return _report(minutes, procs, samples, health, reactions, t_end, warmup_s, folder) | {"rate_hz": rate}


def _report(minutes, procs, samples, health, reactions, t_end, warmup_s, folder) -> dict:
    rows = {}
    for name in procs:
        s = np.array(samples[name]) if samples[name] else np.zeros((0, 2))
        kept = s[s[:, 0] >= warmup_s] if len(s) else s
        rows[name] = {
            "rss_start_mb": float(s[0, 1] / 1024) if len(s) else None,
            "rss_end_mb": float(s[-1, 1] / 1024) if len(s) else None,
            "rss_slope_kb_per_min": slope_kb_per_min(kept[:, 0], kept[:, 1]) if len(kept) else float("nan"),
            "samples": len(s),
        }
    first, last = (health[0], health[-1]) if health else ((0.0, {}), (0.0, {}))
    span = last[0] - first[0]
    service = {
        "tick_rate_hz": (last[1].get("ticks", 0) - first[1].get("ticks", 0)) / span if span > 0 else None,
        "overruns": last[1].get("overruns"),
        "rejected": last[1].get("rejected"),
        "degraded": last[1].get("degraded"),
        "degraded_samples": sum(bool(h.get("degraded")) for _, h in health),
        "degraded_windows": last[1].get("degraded_windows"),
        "first_degraded_s": next((t for t, h in health if h.get("degraded_windows")), None),
        "health_samples": len(health),
        "faults": last[1].get("faults"),
        "telemetry_dropped": last[1].get("telemetry_dropped"),
    }
    return {
        "minutes": minutes,
        "processes": rows,
        "service": service,
        # The first minute after the warm-up (the first targets meet a sim still starting), and the last.
        "reaction_first_minute": _reaction(reactions, warmup_s, warmup_s + 60.0),
        "reaction_last_minute": _reaction(reactions, t_end - 60.0, t_end),
        "reactions": [[round(t, 3), round(r * 1e3, 3)] for t, r in reactions],
        "logs": str(folder),
    }


def markdown(rep: dict, command: str) -> str:
    """The report as the table ``docs/bench-soak.md`` shows."""

    def f(v, fmt=".1f"):
        return "-" if v is None or (isinstance(v, float) and np.isnan(v)) else format(v, fmt)

    s, a, b = rep["service"], rep["reaction_first_minute"], rep["reaction_last_minute"]
    lines = [
        "# A soak: the service and its clients left running",
        "",
        f"Written by `{command}` (do not edit by hand); {rep['minutes']:g} minutes,"
        f" {rep.get('rate_hz', 200.0):g} Hz in real time,",
        "a target or a grasp switch every 2 s from an outside sender. Resident-memory slope: a least-squares",
        "line over the samples after the first minute.",
        "",
        "| process | RSS at start [MB] | RSS at end [MB] | slope [KB/min] |",
        "|---|---|---|---|",
    ]
    for name, r in rep["processes"].items():
        lines.append(f"| {name} | {f(r['rss_start_mb'])} | {f(r['rss_end_mb'])} | {f(r['rss_slope_kb_per_min'])} |")
    lines += [
        "",
        "| service | tick rate [Hz] | overruns | rejected | degraded windows (2 s) | first seen degraded [s] | faults |",
        "|---|---|---|---|---|---|---|",
        f"| | {f(s['tick_rate_hz'], '.2f')} | {s['overruns']} | {s['rejected']} |"
        f" {s.get('degraded_windows', '-')} | {f(s.get('first_degraded_s'))} | {s['faults']} |",
        "",
        "| reaction (send to the first status with the target) | targets | p50 [ms] | p99 [ms] |",
        "|---|---|---|---|",
        f"| first minute after the warm-up | {a['n']} | {f(a['p50_ms'], '.2f')} | {f(a['p99_ms'], '.2f')} |",
        f"| last minute | {b['n']} | {f(b['p50_ms'], '.2f')} | {f(b['p99_ms'], '.2f')} |",
    ]
    return "\n".join(lines) + "\n"
