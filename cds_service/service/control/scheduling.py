"""When the real-time service answers a message between two ticks, and how (pure: no clock, no Zenoh).

A target or grasp that arrives between ticks can be answered at once instead of at the
next tick (by :class:`~cds_service.service.transport.runners.RealtimeRunner`):

- **recompute** the last tick with it, when that ends before the next tick is due:
  its cost is estimated as the larger of the recent recomputations (a maximum that
  decays by half in about 0.35 s of ticks) and two ticks' compute (a tick, and the
  perturbation the message brings);
- otherwise **advance**: run the next tick now, in place of its slot on the grid,
  unless that slot is due within a tenth of a period (the gain would not pay for the
  message);
- otherwise answer at the **next tick**, as without this policy.
"""

from __future__ import annotations

import math
from enum import IntEnum

__all__ = ["DEGRADED_SHARE", "DEGRADED_WINDOW_S", "Answer", "AnswerPolicy", "RateWatch"]

#: A real-time service whose overruns pass this share of its ticks over a window is degraded.
DEGRADED_SHARE = 0.05
#: The window the share is judged over [s of the service's clock].
DEGRADED_WINDOW_S = 2.0


class Answer(IntEnum):
    """How a message between ticks was answered (the values are the timing records' kinds)."""

    NEXT_TICK = 0
    RECOMPUTED = 1
    ADVANCED = 2


class AnswerPolicy:
    """The decision and the cost estimate it rests on, for a service at ``rate_hz``."""

    def __init__(self, rate_hz: float):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        self.recompute_s = 0.0
        self._decay = math.exp(-1.0 / (0.5 * rate_hz))
        self.advance_margin_s = 0.1 / rate_hz

    def should_recompute(self, now: float, next_tick: float, tick_compute_s: float) -> bool:
        """True when recomputing the last tick now would end before ``next_tick``."""
        return now + max(self.recompute_s, 2.0 * tick_compute_s) < next_tick

    def may_advance(self, now: float, next_tick: float) -> bool:
        """True when the next tick is far enough off that running it now gains something."""
        return next_tick - now > self.advance_margin_s

    def recomputed(self, took_s: float) -> None:
        """A recomputation took ``took_s``: the estimate is at least that."""
        self.recompute_s = max(self.recompute_s, took_s)

    def tick(self) -> None:
        """A tick on time passed: the estimate decays."""
        self.recompute_s *= self._decay


class RateWatch:
    """Whether a real-time service holds its rate, judged over windows of ``window_s`` of its clock.

    At each window's end the share of its ticks that overran (ended more than a period
    late) is compared with ``share``: above it, the service is **degraded** and
    :attr:`held_hz` is the rate of its ticks on time over the window; at or below it, it
    holds its rate again. Pure: the caller gives the times.
    """

    def __init__(self, rate_hz: float, window_s: float = DEGRADED_WINDOW_S, share: float = DEGRADED_SHARE):
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"window_s must be a positive number, got {window_s!r}")
        self.rate_hz, self.window_s, self.share = rate_hz, window_s, share
        self.degraded = False
        #: Windows judged degraded so far.
        self.degraded_windows = 0
        #: The rate of ticks on time over the last window [Hz] (None before the first window ends): a
        #: runner that falls behind runs its late ticks back to back, so its tick count alone keeps the rate.
        self.held_hz: float | None = None
        #: The share of the last window's ticks that overran.
        self.late_share: float | None = None
        self._start: float | None = None
        self._ticks = self._overruns = 0

    def tick(self, now: float, overran: bool) -> bool:
        """Count a tick that started at ``now``; True when the verdict changed at a window's end."""
        if self._start is None:
            self._start = now
        self._ticks += 1
        self._overruns += bool(overran)
        elapsed = now - self._start
        if elapsed < self.window_s:
            return False
        self.late_share = self._overruns / self._ticks
        self.held_hz = (1.0 - self.late_share) * (self._ticks - 1) / elapsed  # the ticks that kept their slot
        degraded = self._overruns > self.share * self._ticks
        changed, self.degraded = degraded != self.degraded, degraded
        self.degraded_windows += degraded
        self._start, self._ticks, self._overruns = now, 1, 0
        return changed
