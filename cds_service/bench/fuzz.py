"""``cds bench fuzz``: hostile messages on every input key of a running ``cds serve`` process.

Set-up, on loopback: the service runs as its own process (``python -m cds_service
serve``), so that an exit is seen as one; this process is the robot (a
:class:`KinematicRobot` answering every command) and the sender of every other
message. Each message comes from a class that knows whether the service must
accept or reject it:

- joint states: truncated, padded, a wrong magic or version, a wrong joint count,
  NaN or inf, oversized, a seq or a time out of order; valid: a seq run across the
  u32 wrap, a restarted robot (a new epoch, seq and time from the start);
- targets, grasps and resets: oversized, nested deep, huge or overflowing numbers,
  integers of hundreds of digits, bools where numbers or the version belong,
  stale and future stamps, unknown fields, non-unit quaternions, targets outside
  the workspace, a named sender's seq out of order, random bytes; valid: targets
  inside the workspace, known grasps, resets.

Two phases: lockstep (one robot exchange after each message, so that messages do
not pile up; a valid reset is let land before the next state) and real time (the
robot streams at the control rate on its own thread while messages arrive at
random moments, recomputed and advanced ticks included; no valid resets or
restarts there, since the streaming thread owns the robot's sequence).

Reported: messages sent, the service's exits (must be 0), the commands that are
non-finite, outside the position limits or over the velocity limit between two
consecutive commands (must be 0), the rejections answered on the errors key
against the messages that had to be rejected and the service's own count (all
three must be equal), and the acknowledgements against the valid messages. The
baseline beside it is a run of valid messages only, in the same process: the
message rate the service keeps with and without the hostile load.
"""

from __future__ import annotations

import json
import os
import queue
import random
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import ZenohSection
from ..kinematics.body import clear_of
from ..kinematics.ik import IKSettings, WholeBodyIK
from ..service.protocol import MAX_JSON_BYTES, decode_joint_command, decode_reply, encode_joint_state, encode_json
from ..service.session import free_loopback_port
from ..sim.kinematic_robot import KinematicRobot

__all__ = ["run", "Tally"]

_WORKSPACE_MARGIN = 0.05  # valid targets are drawn this far inside the workspace [m]


@dataclass
class Tally:
    """What one phase sent and saw."""

    sent: dict = field(default_factory=dict)  # per key
    must_reject: int = 0
    must_accept: int = 0  # targets, grasps and resets (each acknowledged)
    errors_seen: int = 0
    acks_seen: int = 0
    commands: int = 0
    non_finite: int = 0
    outside_limits: int = 0
    over_velocity: int = 0
    service_rejected: int | None = None
    service_faults: int | None = None
    service_restarts: int | None = None
    seconds: float = 0.0

    def count(self, key: str, valid: bool) -> None:
        """Count one message sent on ``key``."""
        self.sent[key] = self.sent.get(key, 0) + 1
        if not valid:
            self.must_reject += 1
        elif key != "joint_state":
            self.must_accept += 1

    @property
    def total(self) -> int:
        """Messages sent (hostile and valid, every key)."""
        return sum(self.sent.values())


class _Commands:
    """Checks every command against the limits and the one before it."""

    def __init__(self, lower, upper, velocity, dt):
        self.lower, self.upper, self.step = lower, upper, velocity * dt + 1e-9
        self.previous = None

    def check(self, q: np.ndarray, tally: Tally) -> None:
        tally.commands += 1
        if not np.all(np.isfinite(q)):
            tally.non_finite += 1
            return
        if np.any(q < self.lower - 1e-12) or np.any(q > self.upper + 1e-12):
            tally.outside_limits += 1
        if self.previous is not None and np.any(np.abs(q - self.previous) > self.step):
            tally.over_velocity += 1
        self.previous = q


class _Messages:
    """Draws labelled messages (key, payload, valid) for one robot, from a seeded generator."""

    def __init__(
        self,
        rng: random.Random,
        robot: KinematicRobot,
        workspace: tuple,
        grasps: list[str],
        unix: bool,
        keep_out: dict | None = None,
    ):
        self.rng, self.robot, self.grasps, self.unix = rng, robot, grasps, unix
        self.ws_min, self.ws_max = (np.asarray(w, float) for w in workspace)
        self.keep_out = keep_out
        self.sender_seq = 0
        self.ordered: set[str] = set()  # keys on which the service remembers our sender's last seq

    # -- helpers ---------------------------------------------------------------------------------------
    def _clock(self) -> float:
        return time.time() if self.unix else self.robot.t

    def _inside(self) -> list[float]:
        """A point inside the workspace and clear of what the service keeps targets out of (its body, the table)."""
        lo, hi = self.ws_min + _WORKSPACE_MARGIN, self.ws_max - _WORKSPACE_MARGIN
        while True:
            p = [self.rng.uniform(a, b) for a, b in zip(lo, hi, strict=True)]
            if self.keep_out is None or clear_of(self.keep_out, p, _WORKSPACE_MARGIN):
                return p

    def _valid_target(self) -> bytes:
        msg = {"position": self._inside(), "seq": self.sender_seq, "sender": "fuzz"}
        if self.unix:  # in lockstep a restarted robot's time starts over: stamps are tried in real time
            msg["stamp"] = self._clock()
        return encode_json(msg)

    def _huge(self) -> str:
        r = self.rng.random()
        if r < 0.3:
            return self.rng.choice(["1e300", "-1e308", "1e400", "-1e999", "5e15"])
        if r < 0.6:
            return "9" * self.rng.randint(17, 600)
        return repr(self.rng.choice([-1, 1]) * 10 ** self.rng.uniform(2.1, 308))

    def _nest(self) -> str:
        d = self.rng.choice([self.rng.randint(9, 40), self.rng.randint(900, 1100), self.rng.randint(2000, 2040)])
        return "[" * d + "]" * d

    # -- the classes -----------------------------------------------------------------------------------
    def json_hostile(self, key: str) -> bytes:
        """One message on a JSON key that the service must reject."""
        rng, p = self.rng, json.dumps(self._inside())
        field_for_key = {"target": "position", "grasp": "grasp", "reset": "seq"}[key]
        body = {"target": f'"position": {p}', "grasp": '"grasp": "pinch"', "reset": '"seq": 1'}[key]
        kinds = [
            lambda: '{"v": 1, %s, "pad": "%s"}' % (body, "x" * rng.randint(MAX_JSON_BYTES, 3 * MAX_JSON_BYTES)),
            lambda: '{"v": 1, "%s": %s}' % (field_for_key, self._nest()),
            lambda: '{"v": 1, %s, "seq": %s}' % (body, self._huge()),
            lambda: '{"v": 1, %s, "stamp": %s}' % (body, self._huge()) if key != "reset" else '{"v": 1, "seq": -3}',
            lambda: '{"v": true, %s}' % body,
            lambda: '{"v": 1, %s, "seq": true}' % body,
            lambda: '{"v": 1, %s, "unknown_%d": 1}' % (body, rng.randint(0, 99)),
            lambda: '{"v": 1, %s, "v2": %s}' % (body, "{" * 3),  # not JSON
            lambda: "\xff" + "".join(chr(rng.randint(0, 0x7E)) for _ in range(rng.randint(0, 300))),
        ]
        if key in self.ordered:  # out of order for the named sender
            kinds.append(lambda: '{"v": 1, %s, "sender": "fuzz", "seq": 0}' % body)
        if key == "target":
            stale = self._clock() - rng.uniform(2.5, 1e9)
            ahead = self._clock() + rng.uniform(2.5, 1e9)
            kinds += [
                lambda: '{"v": 1, "position": %s, "object": [%s, 0, 0]}' % (p, self._huge()),
                lambda: '{"v": 1, "position": [%s, 0.1, 0.0]}' % self._huge(),
                lambda: '{"v": 1, "position": [true, 0.1, 0.0]}',
                lambda: '{"v": 1, "position": %s, "stamp": %r}' % (p, stale),
                lambda: '{"v": 1, "position": %s, "stamp": %r}' % (p, ahead),
                lambda: '{"v": 1, "position": %s, "quat": [0, 0, 0, 0.5]}' % p,
                lambda: '{"v": 1, "position": [%r, 0, 0]}' % (self.ws_max[0] + rng.uniform(0.01, 50.0)),
                lambda: '{"v": 1, "position": %s, "hold": 1}' % p,
            ]
        if key == "grasp":
            kinds += [
                lambda: '{"v": 1, "grasp": "tripod_%d"}' % rng.randint(0, 9),
                lambda: '{"v": 1, "grasp": "%s"}' % ("g" * rng.randint(65, 3000)),
                lambda: '{"v": 1, "grasp": %s}' % self._huge(),
            ]
        return rng.choice(kinds)().encode("utf-8", "surrogateescape")

    def json_valid(self, key: str) -> bytes:
        """One message on a JSON key that the service must accept."""
        self.sender_seq += 1
        self.ordered = {"reset"} if key == "reset" else self.ordered | {key}  # a reset forgets every sender
        if key == "target":
            return self._valid_target()
        if key == "grasp":
            return encode_json({"grasp": self.rng.choice(self.grasps), "seq": self.sender_seq, "sender": "fuzz"})
        return encode_json({"seq": self.sender_seq, "sender": "fuzz"})

    def state_hostile(self) -> bytes:
        """One joint state that the service must reject (the robot's own session, or no valid header)."""
        rng, robot = self.rng, self.robot
        good = encode_joint_state(robot.seq + 1, robot.t, robot.q, epoch=robot.epoch)
        kinds = [
            lambda: good[: rng.randint(0, len(good) - 1)],
            lambda: good + bytes(rng.randint(1, 64)),
            lambda: b"XXXX" + good[4:],
            lambda: good[:4] + bytes([9, 0]) + good[6:],
            lambda: encode_joint_state(robot.seq + 1, robot.t, robot.q[:-1], epoch=robot.epoch),
            lambda: encode_joint_state(robot.seq + 1, robot.t, np.r_[robot.q[:-1], np.nan], epoch=robot.epoch),
            lambda: encode_joint_state(robot.seq + 1, float("inf"), robot.q, epoch=robot.epoch),
            lambda: bytes(rng.randint(0, 255) for _ in range(rng.randint(0, 2000))),
            lambda: bytes(24 + 16 * 2000),
            lambda: encode_joint_state(robot.seq - rng.randint(0, 50), robot.t, robot.q, epoch=robot.epoch),
            lambda: encode_joint_state(robot.seq + 2**31 + rng.randint(1, 1000), robot.t, robot.q, epoch=robot.epoch),
            lambda: encode_joint_state(robot.seq + 1, robot.t - rng.uniform(1.0, 100.0), robot.q, epoch=robot.epoch),
        ]
        return rng.choice(kinds)()


def _serve(model: str, endpoint: str, lockstep: bool) -> subprocess.Popen:
    env = dict(os.environ, CDS_SERVICE_WATCHDOG_TIMEOUT_S="1.0", CDS_LOGGING_LEVEL="ERROR")
    args = [sys.executable, "-m", "cds_service", "serve", "--model", model, "--listen", endpoint, "--rate", "100"]
    return subprocess.Popen(
        args + (["--lockstep"] if lockstep else []),
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _health(robot: KinematicRobot) -> dict | None:
    for reply in robot.session.get(robot.keys.query("health"), timeout=3.0):
        if reply.ok is not None:
            return decode_reply(reply.ok.payload.to_bytes())
    return None


def _models(robot: KinematicRobot) -> dict:
    for reply in robot.session.get(robot.keys.query("models"), timeout=5.0):
        if reply.ok is not None:
            return decode_reply(reply.ok.payload.to_bytes())
    raise RuntimeError("the service does not answer query/models")


def _settle(robot: KinematicRobot, tally: Tally, timeout_s: float = 5.0) -> None:
    """Collect errors and acknowledgements until the counts stop changing."""
    deadline, quiet = time.monotonic() + timeout_s, 0
    while time.monotonic() < deadline and quiet < 20:
        got = len(robot.drain(robot.errors, decode=False)), len(robot.drain(robot.accepted, decode=False))
        tally.errors_seen += got[0]
        tally.acks_seen += got[1]
        quiet = 0 if any(got) else quiet + 1
        time.sleep(0.02)


def _wait_ack(robot: KinematicRobot, tally: Tally, key: str, seq: int, timeout_s: float = 2.0) -> None:
    """Wait for the acknowledgement of message ``seq`` on ``key`` (every one seen meanwhile is counted)."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        try:
            ack = decode_reply(robot.accepted.get(timeout=left))
        except queue.Empty:
            return  # counted as missing at the end
        tally.acks_seen += 1
        if ack.get("key") == key and ack.get("seq") == seq:
            return


class _Session:
    """A ``cds serve`` process, this process's robot connected to it, and what a phase needs of both."""

    def __init__(self, model: str, lockstep: bool, rng: random.Random):
        endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        self.proc = _serve(model, endpoint, lockstep)
        ik = WholeBodyIK(IKSettings(dt=0.01))
        zenoh = ZenohSection(mode="peer", listen=[], connect=[endpoint])
        self.robot = robot = KinematicRobot(zenoh, "icub", ik.nominal, 0.01)
        self.tally = Tally()
        robot.wait_for_service(timeout_s=60)
        models = _models(robot)
        lim = models["position_limits"]
        self.check = _Commands(
            np.array(lim["lower"]), np.array(lim["upper"]), np.array(models["velocity_limits"]), 0.01
        )
        ws = models["workspace"]
        self.messages = _Messages(
            rng, robot, (ws["min"], ws["max"]), models["grasps"], unix=not lockstep, keep_out=models.get("keep_out")
        )
        self.publishers = {"target": robot.pub_target, "grasp": robot.pub_grasp, "reset": robot.pub_reset}

    def finish(self) -> None:
        """Collect the answers still on their way, then the service's own counts."""
        _settle(self.robot, self.tally)
        health = _health(self.robot) or {}
        self.tally.service_rejected = health.get("rejected")
        self.tally.service_faults = health.get("faults")
        self.tally.service_restarts = health.get("restarts")

    def close(self) -> int:
        """Close the robot and stop the service; returns its exits (see :func:`_exits`)."""
        self.robot.close()
        return _exits(self.proc)


def _phase(name: str, model: str, lockstep: bool, rng: random.Random, send, print_fn) -> tuple[Tally, int]:
    """Run ``send(session)`` on a fresh service; a service gone mid-run is counted, not raised."""
    try:
        session = _Session(model, lockstep, rng)
    except Exception as exc:  # noqa: BLE001 - no service came up: nothing measured
        print_fn(f"  {name}: the service did not come up ({type(exc).__name__}: {exc})")
        return Tally(), 1
    try:
        t0 = time.perf_counter()
        send(session)
        session.tally.seconds = time.perf_counter() - t0
        session.finish()
    except Exception as exc:  # noqa: BLE001 - the service gone mid-run is what this benchmark counts
        print_fn(f"  {name} phase stopped: {type(exc).__name__}: {exc}")
    return session.tally, session.close()


def _lockstep_phase(
    model: str, n: int, rng: random.Random, hostile_share: float, keys: list[str], print_fn
) -> tuple[Tally, int]:
    def send(session: _Session) -> None:
        robot, tally, messages = session.robot, session.tally, session.messages
        robot.step()  # a first state: stamps are judged against its time
        for i in range(n):
            key = rng.choice(keys)
            # Resets (which drop the reach) are rare and valid; the other keys valid at 1 - hostile_share.
            valid = rng.random() < 0.1 if key == "reset" else rng.random() >= hostile_share
            if key == "joint_state":
                if valid:  # a restart, or a jump of just under half the u32 range: both in sequence
                    if rng.random() < 0.3:
                        robot.restart()
                    else:
                        robot.seq = (robot.seq + 2**31 - rng.randint(2, 1000)) % 2**32
                else:
                    robot.pub_state.put(messages.state_hostile())
            else:
                session.publishers[key].put(messages.json_valid(key) if valid else messages.json_hostile(key))
                if valid and key == "reset":  # it forgets the joint state: let it land before the next one
                    _wait_ack(robot, tally, robot.keys.reset, messages.sender_seq)
            tally.count(key, valid)
            robot.step(timeout_s=5.0)
            session.check.check(robot.q, tally)
            if i % 2000 == 1999:
                print_fn(f"  lockstep: {i + 1}/{n} messages", flush=True)

    return _phase("lockstep", model, True, rng, send, print_fn)


def _exits(proc: subprocess.Popen) -> int:
    """1 when the service had ended before it was asked to, else 0 (it is then stopped with SIGTERM)."""
    if proc.poll() is not None:
        return 1
    proc.terminate()
    try:
        code = proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        return 1
    return 0 if code == 0 else 1


def _realtime_phase(model: str, n: int, rng: random.Random, hostile_share: float, print_fn) -> tuple[Tally, int]:
    def send(session: _Session) -> None:
        robot, tally, messages, stop = session.robot, session.tally, session.messages, threading.Event()

        def stream():  # the robot: a state every period, the latest command applied
            while not stop.is_set():
                robot.send_state()
                robot.t += robot.dt
                for _, payload in robot.drain(robot.commands, decode=False):
                    robot.q = decode_joint_command(payload).positions
                    session.check.check(robot.q, tally)
                time.sleep(robot.dt)

        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        try:
            for i in range(n):
                key = rng.choice(["joint_state", "target", "target", "grasp", "reset"])
                # No valid resets or restarts here: the robot streams on its own thread (see the docstring).
                valid = key in ("target", "grasp") and rng.random() >= hostile_share
                if key == "joint_state":
                    robot.pub_state.put(messages.state_hostile())
                else:
                    session.publishers[key].put(messages.json_valid(key) if valid else messages.json_hostile(key))
                tally.count(key, valid)
                time.sleep(rng.uniform(0.0, 0.002))
                if i % 2000 == 1999:
                    print_fn(f"  real time: {i + 1}/{n} messages", flush=True)
            time.sleep(0.2)
        finally:
            stop.set()
            streamer.join(2.0)

    return _phase("real-time", model, False, rng, send, print_fn)


def _small_model(folder: Path) -> str:
    from ..cds.grasp_set import learn_grasp_set
    from ..demos.generator import generate_trial

    trials = [
        generate_trial(g, random_state=300 + i, name=f"{g}_{i}") for g in ("power_palm_down", "pinch") for i in range(6)
    ]
    path = folder / "grasp_set.json"
    learn_grasp_set(trials, random_state=0, fit_alpha_beta=False, stability_margin=1.0).save(path)
    return str(path)


def _row(name: str, tally: Tally, exits: int) -> dict:
    return {
        "phase": name,
        "messages": tally.total,
        "per_key": tally.sent,
        "service_exits": exits,
        "commands": tally.commands,
        "non_finite": tally.non_finite,
        "outside_limits": tally.outside_limits,
        "over_velocity": tally.over_velocity,
        "must_reject": tally.must_reject,
        "rejections_answered": tally.errors_seen,
        "service_rejected": tally.service_rejected,
        "must_accept": tally.must_accept,
        "acknowledged": tally.acks_seen,
        "faults": tally.service_faults,
        "restarts": tally.service_restarts,
        "messages_per_s": tally.total / tally.seconds if tally.seconds else None,
    }


def _ok(row: dict) -> bool:
    return (
        row["service_exits"] == 0
        and row["non_finite"] == row["outside_limits"] == row["over_velocity"] == 0
        and row["must_reject"] == row["rejections_answered"] == row["service_rejected"]
        and row["must_accept"] == row["acknowledged"]
        and row["faults"] == 0
    )


def run(
    messages: int = 12_000,
    realtime_share: float = 0.3,
    seed: int = 0,
    model: str | None = None,
    json_path: str | None = None,
    print_fn=print,
) -> dict:
    """Run both phases (``messages`` in all, ``realtime_share`` of them in real time) and print the table.

    Returns the result record (also written to ``json_path``); its ``ok`` is True when every target held.
    """
    rng = random.Random(seed)
    with tempfile.TemporaryDirectory() as tmp:
        model = model or _small_model(Path(tmp))
        n_rt = int(messages * realtime_share)
        n_ls = messages - n_rt
        print_fn(f"cds bench fuzz: {messages} messages (seed {seed}), {n_ls} lockstep + {n_rt} real time", flush=True)
        base, base_exits = _lockstep_phase(
            model, min(500, n_ls), random.Random(seed + 1), 0.0, ["joint_state", "target", "grasp"], print_fn
        )
        ls, ls_exits = _lockstep_phase(
            model, n_ls, rng, 0.8, ["joint_state", "target", "target", "grasp", "reset"], print_fn
        )
        rt, rt_exits = _realtime_phase(model, n_rt, rng, 0.8, print_fn) if n_rt else (Tally(), 0)
    rows = [_row("lockstep", ls, ls_exits), _row("real time", rt, rt_exits)]
    baseline = _row("baseline: valid only, lockstep", base, base_exits)
    result = {"seed": seed, "rows": rows, "baseline": baseline, "ok": all(_ok(r) for r in rows) and _ok(baseline)}
    print_fn("")
    print_fn(format_table(rows + [baseline]))
    print_fn(f"\n{'every target met' if result['ok'] else 'TARGETS MISSED'}")
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(result, indent=1))
        print_fn(f"wrote {json_path}")
    return result


def format_table(rows: list[dict]) -> str:
    """The result rows as a Markdown table."""
    head = (
        "| phase | messages | service exits | bad commands (non-finite / limits / velocity) |"
        " must reject | rejections answered | service rejected | must accept | acknowledged | faults | msg/s |"
    )
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        rate = f"{r['messages_per_s']:.0f}" if r["messages_per_s"] else "-"
        lines.append(
            f"| {r['phase']} | {r['messages']} | {r['service_exits']} |"
            f" {r['non_finite']} / {r['outside_limits']} / {r['over_velocity']} |"
            f" {r['must_reject']} | {r['rejections_answered']} | {r['service_rejected']} |"
            f" {r['must_accept']} | {r['acknowledged']} | {r['faults']} | {rate} |"
        )
    return "\n".join(lines)
