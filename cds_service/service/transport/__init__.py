"""The transport edge: the service's ports on Zenoh, the runners that clock the loop, and their clocks.

- :mod:`~cds_service.service.transport.ports`: :class:`Ports` subscribes to the robot's
  keys, queues what comes, hands it to the control loop and publishes what it returns.
- :mod:`~cds_service.service.transport.runners`: when the loop ticks (lockstep on the
  joint states, or real time), given the ports, the counts to keep and a clock.
- :mod:`~cds_service.service.transport.clock`: the monotonic clock, or one moved by hand.
- :mod:`~cds_service.service.transport.node`: :class:`ServiceNode` puts them together.

Zenoh sessions come from :mod:`cds_service.service.session`.
"""

from .clock import ManualClock, MonotonicClock
from .node import ServiceNode
from .ports import Ports, RunStats
from .runners import LockstepRunner, RealtimeRunner, runner_for

__all__ = [
    "LockstepRunner",
    "ManualClock",
    "MonotonicClock",
    "Ports",
    "RealtimeRunner",
    "RunStats",
    "ServiceNode",
    "runner_for",
]
