"""The clock a runner ticks on: the monotonic clock, or one moved by hand.

A runner reads the time with :meth:`Clock.now` and waits for a message with
:meth:`Clock.wait`, never with :mod:`time` directly. On :class:`MonotonicClock` that
is ``time.monotonic`` and a queue wait with a timeout. :class:`ManualClock` moves
only by :meth:`ManualClock.advance`, which returns once the runner has done
everything that falls due by the new time and waits again: a real-time runner
driven that way is deterministic in its ticks (tests, or a simulation that wants
the real-time runner's scheduling on its own clock) while its messages still
travel over a real Zenoh session.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

__all__ = ["Clock", "ManualClock", "MonotonicClock"]

#: Takes the next message, blocking for up to the given seconds (None: until one comes); raises queue.Empty.
Get = Callable[[float | None], Any]


class Clock(Protocol):
    """What a runner asks of its clock."""

    def now(self) -> float:
        """The time [s]; the arrival stamps and the tick times are on it."""
        ...

    def wait(self, get: Get, until: float) -> Any:
        """The next message from ``get``, if one comes before ``until`` on this clock; raises queue.Empty."""
        ...


class MonotonicClock:
    """``time.monotonic``; waiting is a queue wait with a timeout."""

    def now(self) -> float:
        """``time.monotonic()``."""
        return time.monotonic()

    def wait(self, get: Get, until: float) -> Any:
        """``get`` with the seconds left until ``until`` (queue.Empty at once when none are)."""
        left = until - time.monotonic()
        if left <= 0.0:
            raise queue.Empty
        return get(left)


class ManualClock:
    """A clock that moves only when told, in lockstep with the runner that waits on it.

    Args:
        start: The time it shows first [s].

    The node that owns the runner connects :meth:`bind` to its queue: a wake-up, and the
    number of messages waiting. The runner is caught up when it waits at the clock's time
    with nothing queued.
    """

    def __init__(self, start: float = 0.0):
        self._t = float(start)
        self._cond = threading.Condition()
        self._idle_at: float | None = None  # the time at which the runner last began to wait
        self._wake: Callable[[], None] = lambda: None
        self._pending: Callable[[], int] = lambda: 0

    def bind(self, wake: Callable[[], None], pending: Callable[[], int]) -> None:
        """Connect the clock to the runner's queue: ``wake`` puts a wake-up on it, ``pending`` counts it."""
        self._wake, self._pending = wake, pending

    def now(self) -> float:
        """The time it was last moved to [s]."""
        return self._t

    def wait(self, get: Get, until: float) -> Any:
        """queue.Empty when ``until`` has come; else the next message, however long it takes."""
        with self._cond:
            if self._t >= until:
                raise queue.Empty
            self._idle_at = self._t
            self._cond.notify_all()
        try:
            return get(None)
        finally:
            with self._cond:
                self._idle_at = None

    def advance(self, dt: float, timeout_s: float = 10.0) -> None:
        """Move the time on by ``dt`` [s] and return once the runner waits at the new time.

        Raises:
            ValueError: ``dt`` is negative or not finite (a clock does not go back).
            TimeoutError: the runner did not come back to waiting within ``timeout_s`` of
                real time (it is not running, or it is stuck).
        """
        if not dt >= 0.0 or dt == float("inf"):
            raise ValueError(f"a clock moves on by a finite, non-negative time, not {dt!r}")
        with self._cond:
            self._t += dt
            target = self._t
        self._wake()
        with self._cond:
            if not self._cond.wait_for(lambda: self._idle_at == target and self._pending() == 0, timeout_s):
                raise TimeoutError(f"the runner did not come back to waiting at t = {target} s within {timeout_s} s")

    def wait_until(self, done: Callable[[], bool], timeout_s: float = 10.0) -> None:
        """Return once ``done()`` holds while the runner waits (checked each time it comes back to waiting).

        For a driver that must know the runner has taken a message before it moves the
        clock on (a joint state that the next tick should answer). ``done`` is called with
        the runner waiting, so it may read the loop's state.

        Raises:
            TimeoutError: ``done()`` did not hold within ``timeout_s`` of real time.
        """
        with self._cond:
            if not self._cond.wait_for(lambda: self._idle_at is not None and done(), timeout_s):
                raise TimeoutError(f"the runner's waits did not see the awaited condition within {timeout_s} s")

    def settle(self, timeout_s: float = 10.0) -> None:
        """Return once the runner has handled every message queued so far and waits (the time does not move)."""
        self.advance(0.0, timeout_s)
