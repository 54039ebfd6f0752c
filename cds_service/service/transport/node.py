"""The service on a Zenoh session: its ports, a runner, a clock, put together.

:class:`ServiceNode` opens (or is given) a session, declares the service's
:class:`~cds_service.service.transport.ports.Ports` on it and builds the runner of
``service.clock`` (:mod:`~cds_service.service.transport.runners`: lockstep, one tick
per joint state; real time, a tick every period with messages between ticks answered
at once). The runner is given the ports, the configuration, the counts it keeps and
the clock; the ports are given the loop and those counts; neither knows the node.

Zenoh keeps the order of messages on one key, not across keys: a target sent
just before a joint state may be handled after it. Every accepted target or grasp
is therefore acknowledged on ``cds/<id>/accepted`` with its ``seq``; a lockstep
driver that needs an event to apply at an exact tick waits for that
acknowledgement before it sends the next joint state.

It is a context manager: ``with ServiceNode(loop) as node: node.run()`` undeclares
everything on exit.
"""

from __future__ import annotations

import logging
import os
import threading

from ...config import Config
from ...errors import ConfigError
from ..control.loop import ControlLoop
from ..session import open_session
from .clock import Clock, ManualClock, MonotonicClock
from .ports import Ports, RunStats, Telemetry
from .runners import RealtimeRunner, runner_for

__all__ = ["ServiceNode", "Telemetry"]

log = logging.getLogger("cds_service.service")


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
        clock: What the runner ticks on (default: the monotonic clock). A
            :class:`~cds_service.service.transport.clock.ManualClock` moves only when told.
    """

    def __init__(self, loop: ControlLoop, config: Config | None = None, session=None, clock: Clock | None = None):
        self.loop = loop
        self.config = loop.config if config is None else config
        _check_affinity(self.config.service.cpu_affinity)
        self.clock: Clock = MonotonicClock() if clock is None else clock
        self._own_session = session is None
        self.session = open_session(self.config.zenoh) if session is None else session
        self.stats = RunStats()
        try:
            self.ports = Ports(self.session, loop, self.config, self.stats, self.clock)
        except BaseException:
            if self._own_session:
                self.session.close()
            raise
        if isinstance(self.clock, ManualClock):
            self.clock.bind(self.ports.wake, self.ports.pending)
        #: What decides when the loop ticks (:func:`~cds_service.service.transport.runners.runner_for` the clock).
        self.runner = runner_for(self.ports, self.config, self.stats, self.clock)
        self._thread: threading.Thread | None = None

    def __enter__(self) -> ServiceNode:
        return self

    def __exit__(self, *exc) -> None:
        if self._thread is not None:
            self.shutdown()
        else:
            self.close()

    keys = property(lambda self: self.ports.keys, doc="The service's key expressions.")
    ticks = property(lambda self: self.stats.ticks, doc="Ticks published (a recomputation is not one).")
    overruns = property(lambda self: self.stats.overruns, doc="Ticks late by more than a period.")
    recomputes = property(lambda self: self.stats.recomputes, doc="Messages answered by a recomputed tick.")
    advances = property(lambda self: self.stats.advances, doc="Messages answered by an advanced tick.")
    telemetry = property(
        lambda self: self.ports.telemetry, doc="The telemetry thread while one runs (real time), or None."
    )
    stopping = property(lambda self: self.runner.stopping, doc="True once :meth:`stop` was called.")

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
        self.runner.stop()

    def run(self, max_ticks: int | None = None, duration_s: float | None = None) -> None:
        """Run the node's :attr:`runner` until :meth:`stop`, SIGINT/SIGTERM, ``max_ticks`` ticks or ``duration_s`` s."""
        self.runner.run(max_ticks, duration_s)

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
        self.ports.close()
        if self._own_session:
            self.session.close()
