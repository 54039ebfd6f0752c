"""The Zenoh edge of the service: subscriptions in, the control loop, publications out.

Zenoh keeps the order of messages on one key, not across keys: a target sent
just before a joint state may be handled after it. Every accepted target or grasp
is therefore acknowledged on ``cds/<id>/accepted`` with its ``seq``; a lockstep
driver that needs an event to apply at an exact tick waits for that
acknowledgement before it sends the next joint state.

Threading: zenoh calls our callbacks on its own threads; they only put the raw
payload on a queue (nothing is published from a callback). The main thread takes
messages off the queue in arrival order, ticks the :class:`ControlLoop` and
publishes the commands, errors, acknowledgements and query replies. In real time,
status records are built on the main thread (they describe the tick) and encoded
and published by a telemetry thread (:class:`Telemetry`), as real-time robot stacks
do with their state publishers: the JSON encoding and publication of the telemetry
stay out of the control tick.

No message stops the service: the loop rejects bad input and turns a failed tick
into a held posture (see :mod:`cds_service.service.control.loop`), and the node fences
each message and each tick besides, so that anything that still goes wrong is
logged and reported on the errors key while the service goes on serving.

When the loop ticks is the runner's business (:mod:`cds_service.service.transport.runners`:
lockstep, one tick per joint state; real time, a tick every period with messages
between ticks answered at once); the node only moves messages. It is a context
manager: ``with ServiceNode(loop) as node: node.run()`` undeclares everything on exit.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
import time
from collections.abc import Callable

from ...config import Config
from ...errors import ConfigError
from ..control.loop import ControlLoop, TickOutput
from ..protocol import (
    Keys,
    encode_joint_command,
    encode_json,
    plain,
)
from ..session import open_session
from .runners import RealtimeRunner, runner_for

__all__ = ["ServiceNode", "Telemetry"]

log = logging.getLogger("cds_service.service")


class Telemetry:
    """Encodes and publishes status records on its own thread, in the order they are given.

    The control thread hands over a record of plain values (:meth:`put`, which never
    blocks); if ``max_backlog`` records are already waiting, the new one is dropped
    and counted (telemetry must never hold up control).

    Args:
        publisher: The zenoh publisher of the status key.
        max_backlog: Records that may wait before new ones are dropped.
        also: Called with each record's JSON text after it is published (the ROS 2 status topic).
    """

    def __init__(self, publisher, max_backlog: int = 64, also: Callable[[str], None] | None = None):
        self._publisher = publisher
        self._also = also
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._max_backlog = max_backlog
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, daemon=True, name="cds-telemetry")
        self._thread.start()

    @property
    def native_id(self) -> int | None:
        """The publishing thread's id in the operating system (its CPU affinity is read by it)."""
        return self._thread.native_id

    def put(self, record: dict) -> None:
        """Queue a status record for publication (dropped, and counted, when the backlog is full)."""
        if self._queue.qsize() >= self._max_backlog:
            self.dropped += 1
            return
        self._queue.put(record)

    def close(self, timeout_s: float = 2.0) -> None:
        """Publish what is queued, then end the thread."""
        self._queue.put(None)
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while (record := self._queue.get()) is not None:
            try:
                payload = encode_json(record)
                self._publisher.put(payload)
                if self._also is not None:
                    self._also(payload.decode())
            except Exception:  # noqa: BLE001 - a failed publication loses one record, never the thread
                log.exception("status publication failed")


def _check_affinity(cpus: list) -> None:
    """Raise ConfigError unless the control thread can be pinned to ``cpus`` (empty: nothing to check)."""
    if not cpus:
        return
    if not hasattr(os, "sched_setaffinity"):
        raise ConfigError(f"[service] cpu_affinity = {cpus}: this platform cannot pin threads (Linux only)")
    allowed = os.sched_getaffinity(0)
    missing = sorted(set(cpus) - allowed)
    if missing:
        raise ConfigError(
            f"[service] cpu_affinity = {cpus}: CPU(s) {missing} are not available to this process"
            f" (it may use {sorted(allowed)})"
        )


class ServiceNode:
    """Runs a :class:`ControlLoop` on a Zenoh session.

    Args:
        loop: The control loop.
        config: Configuration (zenoh section, clock, rate).
        session: An open zenoh session to use (default: one opened from ``config.zenoh``).
    """

    def __init__(self, loop: ControlLoop, config: Config | None = None, session=None):
        self.loop = loop
        self.config = loop.config if config is None else config
        self.keys = Keys(self.config.service.robot_id)
        _check_affinity(self.config.service.cpu_affinity)
        self._own_session = session is None
        self.session = open_session(self.config.zenoh) if session is None else session
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._command_seq = 0
        self.ticks = 0
        self._restarts_seen = 0
        svc = self.config.service
        self._status_every = max(1, round(svc.rate_hz / svc.status_rate_hz))
        self._lockstep = svc.clock == "lockstep"
        self._telemetry: Telemetry | None = None  # real time: statuses go through it
        #: What decides when the loop ticks (:func:`~cds_service.service.transport.runners.runner_for` the clock).
        self.runner = runner_for(self)
        self._declare()
        self._ros2 = None
        if self.config.ros2.enabled:
            from ..bridges.ros2 import Ros2Bridge

            try:  # the bridge loads rosbags before it declares anything
                self._ros2 = Ros2Bridge(
                    self.session,
                    self.config.ros2,
                    self.keys.robot_id,
                    loop.desc.joint_names,
                    lambda *i: self._queue.put(i),
                )
            except ImportError as exc:
                self.close()
                raise ConfigError(f"[ros2] enabled = true, but {exc}") from None

    # -- declarations --------------------------------------------------------------------------------
    def _declare(self) -> None:
        s, k, q = self.session, self.keys, self._queue
        self._subs = [
            s.declare_subscriber(
                k.joint_state, lambda sample: q.put(("joint_state", sample.payload.to_bytes(), time.monotonic()))
            ),
            s.declare_subscriber(
                k.target, lambda sample: q.put(("target", sample.payload.to_bytes(), time.monotonic()))
            ),
            s.declare_subscriber(k.grasp, lambda sample: q.put(("grasp", sample.payload.to_bytes(), time.monotonic()))),
            s.declare_subscriber(k.reset, lambda sample: q.put(("reset", sample.payload.to_bytes(), time.monotonic()))),
        ]
        self._queryables = [
            s.declare_queryable(k.query(name), lambda query, name=name: q.put(("query", name, query)))
            for name in ("health", "config", "models")
        ]
        self._pub_command = s.declare_publisher(k.joint_command)
        self._pub_status = s.declare_publisher(k.status)
        self._pub_errors = s.declare_publisher(k.errors)
        self._pub_accepted = s.declare_publisher(k.accepted)
        self._token = s.liveliness().declare_token(k.alive)

    def __enter__(self) -> ServiceNode:
        return self

    def __exit__(self, *exc) -> None:
        if self._thread is not None:
            self.shutdown()
        else:
            self.close()

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` was called."""
        return self._stop.is_set()

    overruns = property(lambda self: self.runner.stats.overruns, doc="Ticks late by more than a period.")
    telemetry = property(lambda self: self._telemetry, doc="The telemetry thread while one runs (real time), or None.")
    recomputes = property(lambda self: self.runner.stats.recomputes, doc="Messages answered by a recomputed tick.")
    advances = property(lambda self: self.runner.stats.advances, doc="Messages answered by an advanced tick.")

    @property
    def timing(self) -> list | None:
        """The real-time runner's tick timing records (see :class:`~cds_service.service.transport.runners.RealtimeRunner`)."""
        return getattr(self.runner, "timing", None)

    @timing.setter
    def timing(self, value: list | None) -> None:
        if not isinstance(self.runner, RealtimeRunner):
            raise ConfigError("tick timing is recorded in real time only ([service] clock = realtime)")
        self.runner.timing = value

    def stop(self) -> None:
        """Ask the loop to finish (thread-safe; also what SIGINT and SIGTERM do)."""
        self._stop.set()
        self._queue.put(("wake", None, None))

    def start(self, **run_kwargs) -> threading.Thread:
        """Run :meth:`run` on a daemon thread (as tests, benchmarks and the demo do); returns it."""
        self._thread = threading.Thread(target=self.run, kwargs=run_kwargs, daemon=True, name="cds-service")
        self._thread.start()
        return self._thread

    def shutdown(self, timeout_s: float = 5.0) -> bool:
        """Stop the loop started by :meth:`start`, wait for it, then :meth:`close`; True when it ended."""
        self.stop()
        ended = True
        if self._thread is not None:
            self._thread.join(timeout_s)
            ended = not self._thread.is_alive()
        self.close()
        return ended

    def close(self) -> None:
        """Undeclare everything and close the session if we opened it."""
        if self._ros2 is not None:
            self._ros2.close()
        for entity in [
            *self._subs,
            *self._queryables,
            self._pub_command,
            self._pub_status,
            self._pub_errors,
            self._pub_accepted,
            self._token,
        ]:
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - already undeclared or session gone: nothing left to release
                pass
        if self._own_session:
            self.session.close()

    # -- message handling (main thread) --------------------------------------------------------------
    def publish_error(self, error: dict | None) -> None:
        """Log and publish an error record (None: nothing)."""
        if error is not None:
            log.warning("%s %s: %s", "fault on" if error.get("fault") else "rejected", error["key"], error["reason"])
            self._pub_errors.put(encode_json(error))

    def _log_restarts(self) -> None:
        if self.loop.restarts != self._restarts_seen:
            self._restarts_seen = self.loop.restarts
            robot = self.loop.state.robot
            log.warning(
                "the robot restarted (joint-state epoch %s, seq %s): commands start again from its posture,"
                " the reach is dropped",
                robot.epoch if robot else None,
                robot.seq if robot else None,
            )

    def _answer(self, name: str, query) -> None:
        loop = self.loop
        if name == "health":
            body = {
                "alive": True,
                "phase": loop.phase,
                "ticks": loop.tick_count,
                "rejected": loop.rejected,
                "watchdog": loop.phase == "holding",
                "clock": self.config.service.clock,
                "rate_hz": self.config.service.rate_hz,
                "overruns": self.overruns,
                "recomputes": self.recomputes,
                "advances": self.advances,
                "restarts": loop.restarts,
                "faults": loop.faults,
                "telemetry_dropped": self._telemetry.dropped if self._telemetry is not None else 0,
            }
        elif name == "config":
            body = self.config.to_dict()
        else:
            body = {
                "grasps": loop.grasp_set.names,
                "active": loop.controller.grasp,
                "joints": list(loop.desc.joint_names),
                "position_limits": {"lower": loop.desc.lower.tolist(), "upper": loop.desc.upper.tolist()},
                "velocity_limits": loop.desc.velocity.tolist(),
                "workspace": {"min": loop.ws_min.tolist(), "max": loop.ws_max.tolist()},
            }
        try:
            query.reply(self.keys.query(name), encode_json(body))
        finally:
            query.drop()

    def next_message(self, timeout_s: float):
        """The next queued item (kind, payload, extra), waiting up to ``timeout_s``; raises queue.Empty."""
        return self._queue.get(timeout=timeout_s)

    def handle(self, item) -> bool:
        """Process one queued item; True when it was an accepted joint state (lockstep tick trigger).

        Never raises: a message whose handling fails is rejected on the errors key.
        """
        try:
            return self._handle_item(item)
        except Exception as exc:  # noqa: BLE001 - no message may stop the service
            self.reject_failed(item, exc)
            return False

    def reject_failed(self, item, exc: BaseException) -> None:
        """Log a message whose handling failed and reject it on the errors key."""
        kind = item[0]
        log.exception("handling a %s message failed", kind)
        key = self.keys.query(item[1]) if kind == "query" else f"cds/{self.keys.robot_id}/{kind}"
        try:
            self.publish_error(self.loop.reject_unhandled(key, exc))
        except Exception:  # noqa: BLE001 - the errors key itself failed: the log has it
            log.exception("publishing the error failed")

    def _handle_item(self, item) -> bool:
        kind, payload, extra = item
        if kind == "ros2_rejected":  # a ROS message that could not be translated (see service.ros2)
            key, reason, seq = payload
            self.publish_error(self.loop.reject_invalid(key, reason, seq))
            return False
        if kind == "query":
            self._answer(payload, extra)
            return False
        if kind not in ("joint_state", "target", "grasp", "reset"):
            return False  # a wake-up
        if kind != "joint_state":
            self.publish_accepted(self.take_message(item)[0])
            return False
        error = self.loop.on_joint_state(payload, extra)  # decoded and checked by the loop's intake
        self.publish_error(error)
        self._log_restarts()
        return error is None

    def drain(self) -> None:
        """Handle everything already queued, without waiting."""
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            self.handle(item)

    def take_message(self, item) -> tuple[dict | None, dict | None]:
        """Give a target, grasp or reset to the loop: (its acknowledgement to publish, or None; its error, published)."""
        kind, payload, arrival = item
        got = self.loop.take(kind, payload, arrival)
        self.publish_error(got.error)
        return got.accepted, got.error

    def publish_accepted(self, record: dict | None) -> None:
        """Publish an acknowledgement (None: nothing)."""
        if record is not None:
            self._pub_accepted.put(encode_json(record))

    def emit(self, out: TickOutput) -> None:
        """Publish a tick's command and, every few ticks or when it applied a message, its status.

        In lockstep the status goes first, so a driver holding a tick's command also
        holds its status (the simulation decides on it, deterministically). In real time
        the command goes first: the telemetry's encoding does not delay it. Never raises.
        """
        try:
            self._emit_tick(out)
        except Exception:  # noqa: BLE001 - a failed publication loses one tick's output, never the service
            log.exception("publishing tick %d failed", self.loop.tick_count)

    def _emit_tick(self, out: TickOutput) -> None:
        if out.error is not None:
            self.publish_error(out.error)
        if not out.recomputed:
            self.ticks += 1
        command = None
        if out.command is not None:
            self._command_seq += 1
            command = encode_joint_command(self._command_seq, max(out.state_seq, 0), self.loop.state_time, out.command)
        status = self.loop.tick_count % self._status_every == 0 or out.command is None or out.applied
        if status and self._lockstep:
            self._publish_status(out, command)
        if command is not None:
            self._pub_command.put(command)
            if self._ros2 is not None:
                self._ros2.publish_command(out.command, self.loop.state_time)
        if status and not self._lockstep:
            self._publish_status(out, command)

    def _publish_status(self, out: TickOutput, command: bytes | None) -> None:
        record = out.status | {"command_seq": self._command_seq if command is not None else None}
        if self._telemetry is None:
            payload = encode_json(record)
            self._pub_status.put(payload)
            if self._ros2 is not None:
                self._ros2.publish_status(payload.decode())
        else:  # plain values only cross the thread: the arrays belong to the loop
            self._telemetry.put(plain(record))

    def emit_waiting(self, out: TickOutput) -> None:
        """Lockstep with no joint state for a watchdog period: the watchdog tick's error and status."""
        try:
            self.publish_error(out.error)
            self._pub_status.put(encode_json(out.status | {"lockstep_waiting": True}))
        except Exception:  # noqa: BLE001 - a failed status loses one record, never the service
            log.exception("publishing a waiting status failed")

    @contextlib.contextmanager
    def telemetry_thread(self):
        """Statuses go through a :class:`Telemetry` thread while inside (real time)."""
        also = self._ros2.publish_status if self._ros2 is not None else None
        self._telemetry = Telemetry(self._pub_status, also=also)
        try:
            yield self._telemetry
        finally:
            self._telemetry.close()

    # -- running -------------------------------------------------------------------------------------
    def run(self, max_ticks: int | None = None, duration_s: float | None = None) -> None:
        """Run the node's :attr:`runner` until :meth:`stop`, SIGINT/SIGTERM, ``max_ticks`` ticks or ``duration_s`` s."""
        self.runner.run(max_ticks, duration_s)
