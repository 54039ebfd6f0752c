"""What the ``cds serve``, ``cds send`` and ``cds monitor`` commands do (the CLI only parses flags)."""

from __future__ import annotations

import logging
import os
import sys
import time

from ..cds.grasp_set import GraspSet
from ..config import Config
from ..errors import CDSError
from .control.loop import ControlLoop
from .protocol import Keys, decode_reply, encode_json
from .session import endpoints_text, open_session, peer_of, wait_for_subscriber
from .transport.node import ServiceNode

__all__ = ["serve", "send_target", "send_grasp", "monitor", "health", "record", "replay", "view"]


def serve(config: Config, max_ticks: int | None = None, duration_s: float | None = None) -> int:
    """Load the grasp set, open the session and run the loop until SIGINT/SIGTERM."""
    logging.basicConfig(level=config.logging.level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    log = logging.getLogger("cds_service.service")
    grasp_set = GraspSet.load(config.service.model)
    loop = ControlLoop(grasp_set, config)
    node = ServiceNode(loop, config)
    log.info(
        "serving %s (%s) on cds/%s/* at %g Hz, %s clock; zenoh %s",
        config.service.model,
        ", ".join(grasp_set.names),
        config.service.robot_id,
        config.service.rate_hz,
        config.service.clock,
        endpoints_text(config.zenoh),
    )
    try:
        node.run(max_ticks=max_ticks, duration_s=duration_s)
    finally:
        node.close()
        log.info(
            "stopped after %d tick(s) (%d recomputed and %d advanced for a message, %d overrun(s)),"
            " %d rejected message(s)",
            loop.tick_count,
            node.recomputes,
            node.advances,
            node.overruns,
            loop.rejected,
        )
    return 0


def _publish_once(config: Config, key_of, message: dict, timeout_s: float) -> int:
    """Publish one message; report its acceptance (or rejection) and the first command that reflects it."""
    keys = Keys(config.service.robot_id)
    session = open_session(peer_of(config.zenoh))
    kind = {keys.target: "target", keys.grasp: "grasp"}.get(key_of(keys))  # a reset has no command of its own
    try:
        errors, accepted, statuses = [], [], []
        subs = [
            session.declare_subscriber(keys.errors, lambda s: errors.append(s.payload.to_bytes())),
            session.declare_subscriber(keys.accepted, lambda s: accepted.append(s.payload.to_bytes())),
            session.declare_subscriber(keys.status, lambda s: statuses.append(s.payload.to_bytes())),
        ]
        pub = session.declare_publisher(key_of(keys))
        if not wait_for_subscriber(pub, timeout_s):
            raise CDSError(
                f"no service is listening on {key_of(keys)} (waited {timeout_s:g} s): is `cds serve` running?"
            )
        message.setdefault("seq", time.time_ns() // 1000)
        pub.put(encode_json(message))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(decode_reply(raw).get("seq") == message["seq"] for raw in accepted):
                print(f"accepted by the service: {key_of(keys)} {message}")
                if kind is not None:
                    _report_first_command(statuses, f"{kind}_seq", message["seq"], min(timeout_s, 2.0))
                return 0
            for raw in errors:
                err = decode_reply(raw)
                if err.get("key") == key_of(keys) and err.get("seq") in (None, message["seq"]):
                    print(f"rejected by the service: {err['reason']}", file=sys.stderr)
                    return 1
            time.sleep(0.01)
        print(f"sent, but no answer from the service within {timeout_s:g} s", file=sys.stderr)
        return 1
    finally:
        for s in subs:
            s.undeclare()
        session.close()


def _report_first_command(statuses: list, field: str, seq: int, timeout_s: float) -> None:
    """Print the seq of the first joint command that reflects message ``seq`` (from the status naming it)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for raw in list(statuses):
            status = decode_reply(raw)
            if status.get(field) == seq and status.get("command_seq") is not None:
                print(f"first command reflecting it: seq {status['command_seq']} (tick {status['tick']})")
                return
        time.sleep(0.01)
    print(f"no command reflects it yet (within {timeout_s:g} s): is a robot sending joint states?")


def send_target(
    config: Config, position, quat=None, hold: bool = False, timeout_s: float = 5.0, object_position=None
) -> int:
    """Publish one target and report whether the service accepted it."""
    msg = {"position": [float(x) for x in position], "hold": hold}
    if quat is not None:
        msg["quat"] = [float(x) for x in quat]
    if object_position is not None:
        msg["object"] = [float(x) for x in object_position]
    return _publish_once(config, lambda k: k.target, msg, timeout_s)


def send_grasp(config: Config, name: str | None, timeout_s: float = 5.0, out=print) -> int:
    """Publish one grasp selection and report whether the service accepted it; with no name, list the grasps."""
    if name is None:
        return list_grasps(config, timeout_s, out=out)
    return _publish_once(config, lambda k: k.grasp, {"grasp": name}, timeout_s)


def send_teleop(
    config: Config,
    position=None,
    quat=None,
    closure: float = 0.0,
    grasp: str | None = None,
    seconds: float = 1.0,
    rate_hz: float = 20.0,
    timeout_s: float = 5.0,
) -> int:
    """Teleoperate for ``seconds``: the pose and closure sent ``rate_hz`` times a second (the dead-man needs a stream).

    The first message is acknowledged (or its rejection said) as any ``cds send``; the hand
    holds ``teleop_timeout_s`` after the last. With no ``position``, leave teleoperation.
    """
    msg: dict = {"active": position is not None}
    if position is not None:
        msg |= {"position": [float(x) for x in position], "closure": float(closure)}
        if quat is not None:
            msg["quat"] = [float(x) for x in quat]
        if grasp is not None:
            msg["grasp"] = grasp
    msg["sender"] = f"cds-send-{os.getpid()}"
    rc = _publish_once(config, lambda k: k.teleop, dict(msg), timeout_s)
    if rc or position is None or seconds <= 0:
        return rc
    keys = Keys(config.service.robot_id)
    session = open_session(peer_of(config.zenoh))
    try:
        pub = session.declare_publisher(keys.teleop)
        wait_for_subscriber(pub, timeout_s)
        end, seq = time.monotonic() + seconds, time.time_ns() // 1000
        while time.monotonic() < end:
            seq += 1
            pub.put(encode_json(msg | {"seq": seq}))
            time.sleep(1.0 / rate_hz)
        print(f"teleoperated for {seconds:g} s at {rate_hz:g} Hz; the hand holds once the stream stops")
    finally:
        session.close()
    return 0


def send_reset(config: Config, timeout_s: float = 5.0) -> int:
    """Start a new episode on the service (the hand's state taken again from the robot) and report its acceptance."""
    return _publish_once(config, lambda k: k.reset, {}, timeout_s)


def list_grasps(config: Config, timeout_s: float = 3.0, out=print) -> int:
    """Print the grasps the service's grasp set holds, the active one marked (its models query)."""
    body = _ask(config, "models", timeout_s, out)
    if body is None:
        return 1
    for name in body["grasps"]:
        out(f"{name}{'  (active)' if name == body['active'] else ''}")
    return 0


def _ask(config: Config, name: str, timeout_s: float, out) -> dict | None:
    """The service's answer to its queryable ``name``; None, said through ``out``, when none answers."""
    keys = Keys(config.service.robot_id)
    session = open_session(peer_of(config.zenoh))
    try:
        for reply in session.get(keys.query(name), timeout=timeout_s):
            if reply.ok is not None:
                return decode_reply(reply.ok.payload.to_bytes())
        out(f"no answer from {keys.query(name)}: is `cds serve` running, with robot id {config.service.robot_id!r}?")
        return None
    finally:
        session.close()


def _fmt(v, digits=3) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return "[" + " ".join(f"{x:+.{digits}f}" for x in v) + "]"
    return f"{v:.{digits}f}"


def _event_line(msg: dict) -> str:
    """``sim: lifted cylinder at t=5.210 (2.1 cm up) at [x y z]``: one sim event, as the monitor prints it."""
    extra = ""
    if msg.get("height_m") is not None:
        extra = f" ({100 * msg['height_m']:.1f} cm up)"
    elif msg.get("links"):
        extra = f" (touching {', '.join(msg['links'])})"
    return f"sim: {msg.get('event')} {msg.get('object')} at t={_fmt(msg.get('time'))}{extra} at {_fmt(msg.get('position'))}"


def monitor(config: Config, count: int | None = None, timeout_s: float | None = None, out=print) -> int:
    """Print the service's status (one line per status message), its errors and the sim's events, until Ctrl-C.

    With ``count``, it stops after that many status lines (the statuses queued beyond it are not
    printed); a rejection's line and an event's (``sim: lifted cylinder ...``) do not count.
    """
    keys = Keys(config.service.robot_id)
    session = open_session(peer_of(config.zenoh))
    lines = {"n": 0}
    events = []
    subs = [
        session.declare_subscriber(key, lambda s, kind=kind: events.append((kind, s.payload.to_bytes())))
        for kind, key in (("status", keys.status), ("error", keys.errors), ("event", keys.sim_events))
    ]
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    try:
        while (count is None or lines["n"] < count) and (deadline is None or time.monotonic() < deadline):
            while events and (count is None or lines["n"] < count):
                kind, raw = events.pop(0)
                msg = decode_reply(raw)
                if kind == "error":
                    out(f"REJECTED {msg['key']}: {msg['reason']}")
                    continue
                if kind == "event":
                    out(_event_line(msg))
                    continue
                xi_f = (msg.get("xi_s") or {}).get("fingers")
                out(
                    f"t={_fmt(msg.get('time'))} {msg['phase']:<9} grasp={msg['grasp']:<16} "
                    f"xi_m={_fmt(msg.get('xi_m'))} |xi_f|max={_fmt(max(map(abs, xi_f)) if xi_f else None, 2)} "
                    f"alpha={msg['alpha']:.2f} beta={msg['beta']:.2f} tick={msg['compute_ms']:.2f}ms"
                    + (" WATCHDOG" if msg.get("watchdog") else "")
                    + (f" ({msg['blocked']})" if msg.get("blocked") else "")
                    + (f" ({msg['stalled']})" if msg.get("stalled") else "")
                    + (" (recomputed for a message)" if msg.get("recomputed") else "")
                    + (" (advanced for a message)" if msg.get("advanced") else "")
                )
                lines["n"] += 1
            time.sleep(0.02)
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    return 0 if lines["n"] else 1


def health(config: Config, timeout_s: float = 3.0, out=print) -> int:
    """Ask the service's health queryable; 0 when it answers alive (the container HEALTHCHECK)."""
    body = _ask(config, "health", timeout_s, out)
    if body is None:
        return 1
    out(
        f"alive: phase {body['phase']}, {body['ticks']} tick(s), {body['rejected']} rejected, watchdog {body['watchdog']}"
    )
    return 0 if body.get("alive") else 1


def record(config: Config, path, duration_s: float | None = None, out=print) -> int:
    """Record the robot's traffic to ``path`` (MCAP) for ``duration_s`` seconds, or until Ctrl-C."""
    from .bridges.recording import Recorder, check_extras

    try:
        check_extras()  # before any session opens: a missing package is said first
    except ImportError as exc:
        raise CDSError(f"cds record needs the ros2 extra: pip install 'cds_service[ros2]' ({exc})") from None
    session = open_session(peer_of(config.zenoh))
    try:
        rec = Recorder(session, config.service.robot_id, path, ros2=config.ros2 if config.ros2.enabled else None)
        with rec:
            out(f"recording cds/{config.service.robot_id}/** to {path} (Ctrl-C to stop)")
            try:
                deadline = None if duration_s is None else time.monotonic() + duration_s
                while deadline is None or time.monotonic() < deadline:
                    time.sleep(0.05)
            except KeyboardInterrupt:
                pass
        counts = ", ".join(f"{k} {v}" for k, v in sorted(rec.counts.items()))
        out(f"wrote {path}: {counts or 'nothing received'}")
        if rec.undecodable:
            out(f"  ({rec.undecodable} message(s) could not be decoded and were left out)")
        for line in _unseen(rec.counts, rec.keys):
            out("  " + line)
    finally:
        session.close()
    return 0 if rec.counts else 1


def _unseen(counts: dict[str, int], keys) -> list[str]:
    """What a recording lacks, one line a stream: the key it listened on and what would bring it."""
    said = []
    if counts and not counts.get("joint_state"):
        said.append(
            f"no joint states on {keys.joint_state}: no robot streamed to this recorder's router or service"
            " (connect the robot, as the recorder, to the service or router: cds sim --connect ENDPOINT)"
        )
    if counts and not counts.get("joint_command"):
        said.append(f"no joint commands on {keys.joint_command}: the service did not tick (is a robot streaming?)")
    if not counts.get("events"):
        said.append(
            f"no target, grasp or reset on {keys.target}, {keys.grasp} or {keys.reset}: none was sent while"
            " recording, so there is nothing to replay"
        )
    return said


def replay(config: Config, path, speed: float = 1.0, out=print) -> int:
    """Send a recording's targets, grasps and resets to the service, spaced as recorded."""
    from .bridges.recording import replay as replay_events
    from .bridges.recording import replayable

    try:
        replayable(path)  # a file with nothing to send is refused before any session opens
    except ImportError as exc:
        raise CDSError(f"cds replay needs the ros2 extra: pip install 'cds_service[ros2]' ({exc})") from None
    session = open_session(peer_of(config.zenoh))
    try:
        n = replay_events(session, config.service.robot_id, path, speed=speed, out=out)
    except ImportError as exc:
        raise CDSError(f"cds replay needs the ros2 extra: pip install 'cds_service[ros2]' ({exc})") from None
    finally:
        session.close()
    out(f"replayed {n} message(s) from {path}")
    return 0


def view(config: Config, host: str = "127.0.0.1", port: int = 8080, duration_s: float | None = None, out=print) -> int:
    """Serve the live view (``cds_service.service.bridges.view``) until ``duration_s`` or Ctrl-C."""
    from .bridges.view import LiveView, check_view_extras

    check_view_extras()
    session = open_session(peer_of(config.zenoh))
    live = None
    try:
        live = LiveView(
            session,
            config.service.robot_id,
            host=host,
            port=port,
            side=config.service.side,
            profile=config.robot.profile,
        )
        out(f"cds view: open {live.url} (robot cds/{config.service.robot_id}; Ctrl-C to stop)")
        live.run(duration_s)
    finally:
        if live is not None:
            live.close()
        session.close()
    return 0
