"""The service's ports on a Zenoh session: subscriptions in, publications out.

:class:`Ports` declares the service's keys, puts every incoming message on one
queue (zenoh calls the subscriber callbacks on its own threads; they only stamp
and queue the raw payload, nothing is published from a callback), hands queued
messages to the :class:`~cds_service.service.control.loop.ControlLoop` and
publishes what the loop answers: commands, statuses, errors, acknowledgements and
query replies. It knows nothing of when the loop ticks: a runner
(:mod:`~cds_service.service.transport.runners`) takes its messages and gives it
the ticks' outputs, and writes what it counts into the :class:`RunStats` that the
ports' health reply reads.

In real time, status records are built on the control thread (they describe the
tick) and encoded and published by a telemetry thread (:class:`Telemetry`), as
real-time robot stacks do with their state publishers.

No message stops the service: the loop rejects bad input and turns a failed tick
into a held posture, and the ports fence each message and each publication
besides, so that anything that still goes wrong is logged and reported on the
errors key while the service goes on serving.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import statistics
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ...config import Config
from ...errors import ConfigError
from ..control.loop import ControlLoop, TickOutput
from ..control.scheduling import RateWatch
from ..protocol import Keys, encode_joint_command, encode_json, plain
from .clock import Clock

__all__ = ["EVENTS", "Item", "Ports", "RunStats", "Telemetry"]

log = logging.getLogger("cds_service.service")

#: A queued message: (kind, payload, arrival [s, the clock's] or, for a query, the query).
Item = tuple[str, Any, Any]
#: The kinds of queued targets, grasps and teleoperation messages, native or translated from ROS 2 (``ros2_<kind>``).
EVENTS = ("target", "grasp", "teleop", "ros2_target", "ros2_grasp")


@dataclass
class RunStats:
    """What a run counts: ticks published, overruns (ticks late by more than a period), recomputed and advanced answers."""

    ticks: int = 0
    overruns: int = 0
    recomputes: int = 0
    advances: int = 0
    #: Real time: whether the rate is held (the real-time runner's ``RateWatch``; None in lockstep).
    watch: RateWatch | None = None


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


class StreamRate:
    """Whether the robot streams joint states at the service's rate, from the states' own clock.

    After ``window`` states of one session (epoch), the median step of their ``time`` is
    compared with the service's period: a mismatch beyond ``tolerance`` is said once (a
    client run at another rate, ``cds sim --rate``); a new epoch watches again.
    """

    def __init__(self, rate_hz: float, window: int = 50, tolerance: float = 0.25):
        self.period, self.window, self.tolerance = 1.0 / rate_hz, window, tolerance
        self._epoch: int | None = None
        self._times: list[float] = []
        self._said = False

    def observe(self, time_s: float, epoch: int) -> str | None:
        """Take one state's time [s]; the warning's text the first time the rates are found to differ."""
        if epoch != self._epoch:
            self._epoch, self._times, self._said = epoch, [], False
        if self._said or len(self._times) > self.window:
            return None
        self._times.append(time_s)
        if len(self._times) <= self.window:
            return None
        step = statistics.median(b - a for a, b in zip(self._times, self._times[1:], strict=False))
        if step <= 0 or abs(step - self.period) <= self.tolerance * self.period:
            return None
        self._said = True
        return (
            f"the robot streams joint states every {step * 1e3:.1f} ms ({1.0 / step:g} Hz) and this service ticks"
            f" every {self.period * 1e3:.1f} ms ({1.0 / self.period:g} Hz, service.rate_hz): run both at one rate"
        )


class Ports:
    """The service's subscriptions, queue and publications on a Zenoh session.

    Args:
        session: An open zenoh session (the caller closes it).
        loop: The control loop that the messages go to.
        config: Configuration (robot id, clock, status rate, ROS 2 bridge).
        stats: What the runner counts (read by the health reply).
        clock: The clock that stamps arrivals.
    """

    def __init__(self, session, loop: ControlLoop, config: Config, stats: RunStats, clock: Clock):
        self.session, self.loop, self.config, self.stats, self.clock = session, loop, config, stats, clock
        self.keys = Keys(config.service.robot_id)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._command_seq = 0
        self._restarts_seen = 0
        svc = config.service
        self._rate = StreamRate(svc.rate_hz)
        self._status_every = max(1, round(svc.rate_hz / svc.status_rate_hz))
        self._lockstep = svc.clock == "lockstep"
        self._telemetry: Telemetry | None = None  # real time: statuses go through it
        self._declare()
        self._ros2 = None
        if config.ros2.enabled:
            from ..bridges.ros2 import Ros2Bridge

            try:  # the bridge loads rosbags before it declares anything
                ros = config.ros2
                self._ros2 = Ros2Bridge(
                    session,
                    ros,
                    self.keys.robot_id,
                    loop.desc.joint_names,
                    self._enqueue,
                    now=clock.now,
                    publish_clock=ros.clock == "on" or (ros.clock == "auto" and self._lockstep),
                )
            except ImportError as exc:
                self.close()
                raise ConfigError(f"[ros2] enabled = true, but {exc}") from None

    telemetry = property(lambda self: self._telemetry, doc="The telemetry thread while one runs (real time), or None.")
    ros2 = property(lambda self: self._ros2, doc="The ROS 2 bridge (``[ros2] enabled``), or None.")

    def _enqueue(self, kind: str, payload: Any, extra: Any) -> None:
        self._queue.put((kind, payload, extra))

    # -- declarations --------------------------------------------------------------------------------
    def _declare(self) -> None:
        s, k, q = self.session, self.keys, self._queue

        def subscribe(kind: str, key: str):
            now = self.clock.now
            return s.declare_subscriber(key, lambda sample: q.put((kind, sample.payload.to_bytes(), now())))

        kinds = ("joint_state", "target", "grasp", "reset", "teleop")
        self._subs = [subscribe(kind, getattr(k, kind)) for kind in kinds]
        self._queryables = [
            s.declare_queryable(k.query(name), lambda query, name=name: q.put(("query", name, query)))
            for name in ("health", "config", "models")
        ]
        self._pub_command = s.declare_publisher(k.joint_command)
        self._pub_status = s.declare_publisher(k.status)
        self._pub_errors = s.declare_publisher(k.errors)
        self._pub_accepted = s.declare_publisher(k.accepted)
        self._token = s.liveliness().declare_token(k.alive)

    def close(self) -> None:
        """Undeclare everything (the session stays open)."""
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

    # -- in (the control thread) --------------------------------------------------------------------
    def wake(self) -> None:
        """Put a wake-up on the queue (a waiting runner looks at its clock and its stop flag again)."""
        self._queue.put(("wake", None, None))

    def pending(self) -> int:
        """How many messages are queued."""
        return self._queue.qsize()

    def publish_error(self, error: dict | None) -> None:
        """Log and publish an error record (None: nothing)."""
        if error is not None:
            line = f"{'fault on' if error.get('fault') else 'rejected'} {error['key']}: {error['reason']}"
            log.warning("%s", line)
            self._pub_errors.put(encode_json(error))
            self._rosout(40 if error.get("fault") else 30, line, "publish_error")

    def _rosout(self, level: int, line: str, function: str) -> None:
        """The line on ROS 2's /rosout too, when the bridge runs (a failure there is only logged)."""
        if self._ros2 is not None:
            try:
                self._ros2.publish_log(level, line, function)
            except Exception:  # noqa: BLE001 - /rosout is a copy of the log: losing a line never stops the service
                log.exception("publishing on /rosout failed")

    def _log_restarts(self) -> None:
        if self.loop.restarts != self._restarts_seen:
            self._restarts_seen = self.loop.restarts
            robot = self.loop.state.robot
            line = (
                f"the robot restarted (joint-state epoch {robot.epoch if robot else None}, seq"
                f" {robot.seq if robot else None}): commands start again from its posture, the reach is dropped"
            )
            log.warning("%s", line)
            self._rosout(30, line, "restart")

    def _answer(self, name: str, query) -> None:
        loop = self.loop
        if name == "health":
            watch = self.stats.watch
            body = {
                "alive": True,
                "phase": loop.phase,
                "ticks": loop.tick_count,
                "rejected": loop.rejected,
                "watchdog": loop.phase == "holding",
                "clock": self.config.service.clock,
                "rate_hz": self.config.service.rate_hz,
                "overruns": self.stats.overruns,
                "degraded": bool(watch and watch.degraded),
                "held_rate_hz": watch.held_hz if watch else None,
                "degraded_windows": watch.degraded_windows if watch else 0,
                "recomputes": self.stats.recomputes,
                "advances": self.stats.advances,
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
                "robot": loop.profile.name,
                "arm": loop.arm.name,
                "finger_motors": list(loop.arm.hand.motors),
                "finger_joints": list(loop.arm.hand.joints),
                "joints": list(loop.desc.joint_names),
                "position_limits": {"lower": loop.desc.lower.tolist(), "upper": loop.desc.upper.tolist()},
                "velocity_limits": loop.desc.velocity.tolist(),
                "workspace": {"min": loop.ws_min.tolist(), "max": loop.ws_max.tolist()},
                "keep_out": None if loop.setup.keep_out is None else loop.setup.keep_out.describe(),
            }
        try:
            query.reply(self.keys.query(name), encode_json(body))
        finally:
            query.drop()

    def next_message(self, timeout_s: float | None) -> Item:
        """The next queued item (kind, payload, extra), waiting up to ``timeout_s`` (None: until one comes); raises queue.Empty."""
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
        if kind not in ("joint_state", "reset", "ros2_reset", *EVENTS):
            return False  # a wake-up
        if kind != "joint_state":
            self.publish_accepted(self.take_message(item)[0])
            return False
        error = self.loop.on_joint_state(payload, extra)  # decoded and checked by the loop's intake
        self.publish_error(error)
        self._log_restarts()
        robot = self.loop.state.robot
        if error is None and robot is not None and (line := self._rate.observe(robot.time, robot.epoch)):
            log.warning("%s", line)
            self._rosout(30, line, "rate")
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
        via_ros = kind.startswith("ros2_")
        got = self.loop.take(kind.removeprefix("ros2_"), payload, arrival)
        error = got.error
        if via_ros and error is not None and self._ros2 is not None:  # named by the topic it came on
            error = error | {"key": self._ros2.topic_of(kind.removeprefix("ros2_")), "native_key": error["key"]}
        self.publish_error(error)
        return got.accepted, error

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
            self.stats.ticks += 1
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
                self._ros2.publish_clock(self.loop.state_time)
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
