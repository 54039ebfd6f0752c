"""The service's two clocks, each a runner of a :class:`~cds_service.service.transport.node.ServiceNode`.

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

The node moves the messages (in and out); a runner decides when the loop ticks.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any, Protocol

from ...config import Config
from ..control.loop import ControlLoop, TickOutput
from ..control.scheduling import Answer, AnswerPolicy

__all__ = ["LockstepRunner", "NodeIO", "RealtimeRunner", "RunStats", "runner_for"]

log = logging.getLogger("cds_service.service")


class NodeIO(Protocol):
    """What a runner needs of the node that moves the messages (:class:`~cds_service.service.transport.node.ServiceNode`)."""

    loop: ControlLoop
    config: Config
    ticks: int

    @property
    def stopping(self) -> bool:
        """True once the node was asked to stop."""
        ...

    def next_message(self, timeout_s: float) -> Any:
        """The next queued message, waiting up to ``timeout_s``; raises queue.Empty."""
        ...

    def handle(self, item) -> bool:
        """Give a message to the loop; True for an accepted joint state."""
        ...

    def drain(self) -> None:
        """Handle every message already queued."""
        ...

    def take_message(self, item) -> tuple[dict | None, dict | None]:
        """Give a target or grasp to the loop: (acknowledgement, error)."""
        ...

    def emit(self, out: TickOutput) -> None:
        """Publish a tick's command and status."""
        ...

    def emit_waiting(self, out: TickOutput) -> None:
        """Publish a watchdog tick's status (lockstep, no joint state)."""
        ...

    def publish_error(self, error: dict | None) -> None:
        """Publish an error record."""
        ...

    def publish_accepted(self, record: dict | None) -> None:
        """Publish an acknowledgement."""
        ...

    def reject_failed(self, item, exc: BaseException) -> None:
        """Reject a message whose handling failed."""
        ...

    def stop(self) -> None:
        """Ask the run to end."""
        ...

    def telemetry_thread(self) -> Any:
        """A context in which statuses are published by a telemetry thread."""
        ...


@dataclass
class RunStats:
    """What a run counts: overruns (ticks late by more than a period), recomputed and advanced answers."""

    overruns: int = 0
    recomputes: int = 0
    advances: int = 0


def runner_for(node: NodeIO) -> LockstepRunner | RealtimeRunner:
    """The runner of the node's clock (``service.clock``)."""
    return LockstepRunner(node) if node.config.service.clock == "lockstep" else RealtimeRunner(node)


class _Runner:
    def __init__(self, node: NodeIO):
        self.node = node
        self.stats = RunStats()

    def run(self, max_ticks: int | None = None, duration_s: float | None = None) -> None:
        """Run until the node's :meth:`~NodeIO.stop`, SIGINT/SIGTERM, ``max_ticks`` ticks or ``duration_s`` s."""
        restore = self._install_signals()
        # Everything built so far (models, IK, session) lives as long as the service: move it out of
        # the cyclic collector's sight, so that a full collection (about 15 ms here) never lands in a tick.
        gc.collect()
        gc.freeze()
        try:
            deadline = time.monotonic() + (math.inf if duration_s is None else duration_s)
            self._run(max_ticks, deadline)
        finally:
            gc.unfreeze()
            for sig, handler in restore:
                signal.signal(sig, handler)

    def _run(self, max_ticks, deadline) -> None:
        raise NotImplementedError

    def _install_signals(self):
        if threading.current_thread() is not threading.main_thread():
            return []
        restore = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            restore.append((sig, signal.getsignal(sig)))
            signal.signal(sig, lambda *_: self.node.stop())
        return restore

    def _done(self, max_ticks, deadline) -> bool:
        node = self.node
        return node.stopping or (max_ticks is not None and node.ticks >= max_ticks) or time.monotonic() >= deadline

    def _pinned(self):
        """Run this (the control) thread on ``service.cpu_affinity``; returns the CPUs to restore, or None.

        Only the calling thread moves (Linux applies affinity per thread): zenoh's threads
        and the telemetry thread, started before, keep every CPU.
        """
        cpus = self.node.config.service.cpu_affinity
        if not cpus:
            return None
        allowed = os.sched_getaffinity(0)
        os.sched_setaffinity(0, cpus)
        log.info("control thread pinned to CPU(s) %s", sorted(cpus))
        return allowed


class LockstepRunner(_Runner):
    """One tick per accepted joint state (see the module docstring)."""

    def _run(self, max_ticks, deadline) -> None:
        node, loop = self.node, self.node.loop
        wait = node.config.service.watchdog_timeout_s
        unpin = self._pinned()
        try:
            while not self._done(max_ticks, deadline):
                try:
                    item = node.next_message(wait)
                except queue.Empty:
                    node.emit_waiting(loop.tick(time.monotonic()))
                    continue
                if node.handle(item):
                    node.emit(loop.tick(time.monotonic()))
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

    def __init__(self, node: NodeIO):
        super().__init__(node)
        self.policy = AnswerPolicy(node.config.service.rate_hz)
        self.timing: list | None = None
        self._answering = node.loop.recomputable

    def _run(self, max_ticks, deadline) -> None:
        with self.node.telemetry_thread():  # started before pinning: its thread stays unpinned
            unpin = self._pinned()
            try:
                self._ticks(max_ticks, deadline)
            finally:
                if unpin is not None:
                    os.sched_setaffinity(0, unpin)

    def _ticks(self, max_ticks, deadline) -> None:
        node, loop = self.node, self.node.loop
        period = 1.0 / node.config.service.rate_hz
        next_tick = time.monotonic()
        answered = False  # at most one recomputed or advanced tick between two ticks on time
        while not self._done(max_ticks, deadline):
            now = time.monotonic()
            if now < next_tick:
                try:
                    item = node.next_message(next_tick - now)
                except queue.Empty:
                    continue
                if self._answering and not answered and item[0] in ("target", "grasp"):
                    answer = self._answer_now_fenced(item, next_tick)
                    answered = answer != Answer.NEXT_TICK
                    if answer == Answer.ADVANCED:  # the advanced tick took the next slot
                        next_tick += period
                else:
                    node.handle(item)
                continue
            answered = False
            self.policy.tick()
            node.drain()  # everything that arrived before this tick applies to it
            t_start = time.monotonic()
            node.emit(loop.tick(t_start))
            if self.timing is not None:
                self.timing.append((t_start, time.monotonic() - t_start, 0, next_tick))
            next_tick += period
            if time.monotonic() > next_tick + period:  # fell behind by more than a tick: skip, do not burst
                self.stats.overruns += 1

    def _answer_now_fenced(self, item, next_tick: float) -> Answer:
        """:meth:`_answer_now`, with a failure turned into a rejection of the message."""
        try:
            return self._answer_now(item, next_tick)
        except Exception as exc:  # noqa: BLE001 - no message may stop the service
            self.node.reject_failed(item, exc)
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
        node, loop = self.node, self.node.loop
        accepted, error = node.take_message(item)
        if error is not None:
            return Answer.NEXT_TICK
        node.drain()  # what else has arrived by now goes into the answer as well
        t_start = time.monotonic()
        out, answer = None, Answer.NEXT_TICK
        if self.policy.should_recompute(t_start, next_tick, loop.last_compute_s):
            out, answer = loop.recompute(t_start), Answer.RECOMPUTED
        if out is None and self.policy.may_advance(t_start, next_tick):
            out, answer = loop.tick(t_start, advanced=True), Answer.ADVANCED
        if out is None:  # it waits for the next tick
            answer = Answer.NEXT_TICK
        else:
            node.emit(out)
            took = time.monotonic() - t_start
            if answer == Answer.RECOMPUTED:
                self.stats.recomputes += 1
                self.policy.recomputed(took)
            else:
                self.stats.advances += 1
            if self.timing is not None:
                self.timing.append((t_start, took, int(answer), next_tick if answer == Answer.ADVANCED else math.nan))
        node.publish_accepted(accepted)
        return answer
