"""The service's two schedules, each a runner over the service's :class:`~cds_service.service.transport.ports.Ports`.

- :class:`LockstepRunner`: one tick per accepted joint-state message, answered by one
  joint command carrying that message's ``seq`` (simulation time drives everything,
  so runs are deterministic and can go faster than real time). While no joint
  state comes, it wakes every watchdog period to tick (the watchdog), publish
  status and answer queries.
- :class:`RealtimeRunner`: a tick every 1 / rate_hz seconds of the monotonic clock,
  whatever arrives; a target or grasp between ticks is answered at once by
  recomputing the last tick, or, when that would not end in time, by running the
  next tick early in place of its slot (the policy:
  :class:`~cds_service.service.control.scheduling.AnswerPolicy`). ``service.cpu_affinity``
  pins its thread to CPUs of its own.

The ports move the messages (in and out); a runner decides when the loop ticks. A
runner is given the ports, the configuration, the counts to keep and a clock
(:mod:`~cds_service.service.transport.clock`), and knows nothing else: it reads the
time and waits for messages only through its clock, so a
:class:`~cds_service.service.transport.clock.ManualClock` drives either runner in
lockstep.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import queue
import signal
import threading

from ...config import Config
from ..control.scheduling import Answer, AnswerPolicy, RateWatch
from .clock import Clock
from .ports import EVENTS, Ports, RunStats

__all__ = ["LockstepRunner", "RealtimeRunner", "on_stop_signals", "runner_for"]

log = logging.getLogger("cds_service.service")


def on_stop_signals(handler):
    """SIGINT and SIGTERM call ``handler(signum, frame)``; returns what restores the handlers before.

    Only from the main thread (elsewhere nothing is installed). The handler should only set a flag.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore():
        for sig, old in previous.items():
            signal.signal(sig, old)

    return restore


def runner_for(ports: Ports, config: Config, stats: RunStats, clock: Clock) -> LockstepRunner | RealtimeRunner:
    """The runner of ``service.clock`` over ``ports``."""
    cls = LockstepRunner if config.service.clock == "lockstep" else RealtimeRunner
    return cls(ports, config, stats, clock)


class _Runner:
    """Takes the ports' messages, ticks the loop and gives the ports its outputs.

    Args:
        ports: Where the messages come from and the outputs go (and the loop they are for).
        config: Configuration (the service section: rate, watchdog, CPU affinity).
        stats: Where the run's counts go (the ports' health reply reads them).
        clock: What the runner waits on and stamps ticks with.
    """

    def __init__(self, ports: Ports, config: Config, stats: RunStats, clock: Clock):
        self.ports, self.loop, self.config, self.stats, self.clock = ports, ports.loop, config, stats, clock
        self._stop = threading.Event()

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` was called."""
        return self._stop.is_set()

    def stop(self) -> None:
        """Ask the run to end (thread-safe; also what SIGINT and SIGTERM do)."""
        self._stop.set()
        self.ports.wake()

    def run(self, max_ticks: int | None = None, duration_s: float | None = None) -> None:
        """Run until :meth:`stop`, SIGINT/SIGTERM, ``max_ticks`` ticks or ``duration_s`` s of its clock."""
        restore = on_stop_signals(lambda *_: self.stop())
        # Everything built so far (models, IK, session) lives as long as the service: move it out of
        # the cyclic collector's sight, so that a full collection (about 15 ms here) never lands in a tick.
        gc.collect()
        gc.freeze()
        try:
            deadline = self.clock.now() + (math.inf if duration_s is None else duration_s)
            self._run(max_ticks, deadline)
        finally:
            gc.unfreeze()
            restore()

    def _run(self, max_ticks, deadline) -> None:
        raise NotImplementedError

    def _done(self, max_ticks, deadline) -> bool:
        ticked_out = max_ticks is not None and self.stats.ticks >= max_ticks
        return self.stopping or ticked_out or self.clock.now() >= deadline

    def _next(self, until: float):
        """The next message if one comes before ``until`` on the clock; raises queue.Empty."""
        return self.clock.wait(self.ports.next_message, until)

    def _pinned(self):
        """Run this (the control) thread on ``service.cpu_affinity``; returns the CPUs to restore, or None.

        Only the calling thread moves (Linux applies affinity per thread): zenoh's threads
        and the telemetry thread, started before, keep every CPU.
        """
        cpus = self.config.service.cpu_affinity
        if not cpus:
            return None
        allowed = os.sched_getaffinity(0)
        os.sched_setaffinity(0, cpus)
        log.info("control thread pinned to CPU(s) %s", sorted(cpus))
        return allowed


class LockstepRunner(_Runner):
    """One tick per accepted joint state (see the module docstring)."""

    def _run(self, max_ticks, deadline) -> None:
        ports, loop, clock = self.ports, self.loop, self.clock
        wait = self.config.service.watchdog_timeout_s
        unpin = self._pinned()
        try:
            while not self._done(max_ticks, deadline):
                try:
                    item = self._next(clock.now() + wait)
                except queue.Empty:
                    ports.emit_waiting(loop.tick(clock.now()))
                    continue
                if ports.handle(item):
                    ports.emit(loop.tick(clock.now()))
        finally:
            if unpin is not None:
                os.sched_setaffinity(0, unpin)


class RealtimeRunner(_Runner):
    """A tick every period of the monotonic clock; messages between ticks answered at once (module docstring).

    Attributes:
        policy: When a message between ticks is recomputed into the last tick or advances the next.
        timing: When a list, every tick appends (start [s, monotonic], compute [s], kind, slot [s]) to
            it (``cds bench loop``): kind 0 for a tick on time, 1 recomputed, 2 advanced; slot is
            the grid time the tick stands for (NaN for a recomputation).
    """

    def __init__(self, ports: Ports, config: Config, stats: RunStats, clock: Clock):
        super().__init__(ports, config, stats, clock)
        self.policy = AnswerPolicy(config.service.rate_hz)
        #: Whether the rate is held (in the stats: the health reply's ``degraded`` and ``held_rate_hz``).
        self.watch = stats.watch = RateWatch(config.service.rate_hz)
        self.timing: list | None = None
        self._answering = self.loop.recomputable
        self._tick_s = 0.0  # the last tick's compute [s, on the clock]

    def _run(self, max_ticks, deadline) -> None:
        with self.ports.telemetry_thread():  # started before pinning: its thread stays unpinned
            unpin = self._pinned()
            try:
                self._ticks(max_ticks, deadline)
            finally:
                if unpin is not None:
                    os.sched_setaffinity(0, unpin)

    def _ticks(self, max_ticks, deadline) -> None:
        ports, loop, clock = self.ports, self.loop, self.clock
        period = 1.0 / self.config.service.rate_hz
        next_tick = clock.now()
        answered = False  # at most one recomputed or advanced tick between two ticks on time
        while not self._done(max_ticks, deadline):
            if clock.now() < next_tick:
                try:
                    item = self._next(next_tick)
                except queue.Empty:
                    continue
                if self._answering and not answered and item[0] in EVENTS:
                    answer = self._answer_now_fenced(item, next_tick)
                    answered = answer != Answer.NEXT_TICK
                    if answer == Answer.ADVANCED:  # the advanced tick took the next slot
                        next_tick += period
                else:
                    ports.handle(item)
                continue
            answered = False
            self.policy.tick()
            ports.drain()  # everything that arrived before this tick applies to it
            t_start = clock.now()
            out = loop.tick(t_start)
            self._tick_s = clock.now() - t_start  # what a recomputation is judged by, on the runner's clock
            ports.emit(out)
            if self.timing is not None:
                self.timing.append((t_start, clock.now() - t_start, 0, next_tick))
            next_tick += period
            overran = clock.now() > next_tick + period  # fell behind by more than a tick
            self.stats.overruns += overran
            self._watch(t_start, overran)

    def _watch(self, t_start: float, overran: bool) -> None:
        """Say loudly, once a run, when the rate cannot be held; later changes go to the info log and the health."""
        w = self.watch
        if w.tick(t_start, overran):
            late = f"{100 * (w.late_share or 0.0):.0f}% of the ticks over the last {w.window_s:g} s"
            if w.degraded and w.degraded_windows == 1:
                log.warning(
                    "[service] rate_hz = %g is not held: %s ran more than a period late (on time: %.0f Hz); lower"
                    " the rate, or see docs/configuration.md for what this machine holds",
                    w.rate_hz,
                    late,
                    w.held_hz,
                )
            elif w.degraded:
                log.info("[service] rate_hz = %g not held again: %s late", w.rate_hz, late)
            else:
                log.info("[service] rate_hz = %g is held again (%.0f Hz on time)", w.rate_hz, w.held_hz)

    def _answer_now_fenced(self, item, next_tick: float) -> Answer:
        """:meth:`_answer_now`, with a failure turned into a rejection of the message."""
        try:
            return self._answer_now(item, next_tick)
        except Exception as exc:  # noqa: BLE001 - no message may stop the service
            self.ports.reject_failed(item, exc)
            return Answer.NEXT_TICK

    def _answer_now(self, item, next_tick: float) -> Answer:
        """Take a target or grasp and answer it with a command at once, when that gains time.

        A message accepted between two ticks is then answered within about one compute
        time instead of at the next tick. The last tick is recomputed with it when that
        ends before the next tick (see :meth:`ControlLoop.recompute
        <cds_service.service.control.loop.ControlLoop.recompute>`); otherwise the next tick runs
        now, in place of its slot on the grid, unless that slot is due within a tenth of
        a period. Failing both, it waits for the next tick. The
        acceptance is published after the command.
        """
        ports, loop, clock = self.ports, self.loop, self.clock
        accepted, error = ports.take_message(item)
        if error is not None:
            return Answer.NEXT_TICK
        ports.drain()  # what else has arrived by now goes into the answer as well
        t_start = clock.now()
        out, answer = None, Answer.NEXT_TICK
        if self.policy.should_recompute(t_start, next_tick, self._tick_s):
            out, answer = loop.recompute(t_start), Answer.RECOMPUTED
        if out is None and self.policy.may_advance(t_start, next_tick):
            out, answer = loop.tick(t_start, advanced=True), Answer.ADVANCED
        if out is None:  # it waits for the next tick
            answer = Answer.NEXT_TICK
        else:
            ports.emit(out)
            took = clock.now() - t_start
            if answer == Answer.RECOMPUTED:
                self.stats.recomputes += 1
                self.policy.recomputed(took)
            else:
                self.stats.advances += 1
            if self.timing is not None:
                self.timing.append((t_start, took, int(answer), next_tick if answer == Answer.ADVANCED else math.nan))
        ports.publish_accepted(accepted)
        return answer
