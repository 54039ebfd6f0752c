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

__all__ = ["Answer", "AnswerPolicy"]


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
