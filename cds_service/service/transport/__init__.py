"""The transport edge: the Zenoh node that moves the loop's messages, and the runners that clock it.

:class:`~cds_service.service.transport.node.ServiceNode` subscribes to the robot's keys,
hands decoded messages to the control loop and publishes what it returns;
:mod:`~cds_service.service.transport.runners` decides when it ticks (lockstep on the
joint states, or real time). Zenoh sessions come from :mod:`cds_service.service.session`.
"""

from .node import ServiceNode
from .runners import LockstepRunner, RealtimeRunner, runner_for

__all__ = ["ServiceNode", "LockstepRunner", "RealtimeRunner", "runner_for"]
