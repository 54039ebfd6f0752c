"""The CDS control service, in three rooms around its wire format.

- :mod:`~cds_service.service.protocol`: the keys and the messages (pure; imports nothing heavy);
- :mod:`~cds_service.service.control`: the pure core, the loop's state and tick (the IK
  is given to it; placo only for the default one);
- :mod:`~cds_service.service.transport`: the Zenoh node and the runners that clock it
  (:mod:`~cds_service.service.session` opens the Zenoh sessions: the only zenoh config);
- :mod:`~cds_service.service.bridges`: ROS 2, MCAP recording and replay, the browser view;
- :mod:`~cds_service.service.tools`: what the ``cds serve``, ``send``, ``monitor`` ...
  commands do.

Importing this package loads only the protocol; the rest loads on first use.
"""

from .protocol import PROTOCOL_VERSION, Keys

__all__ = ["PHASES", "PROTOCOL_VERSION", "ControlLoop", "Keys", "ServiceNode", "TickOutput"]


def __getattr__(name):
    if name in ("ControlLoop", "TickOutput", "PHASES"):
        from .control import loop

        return getattr(loop, name)
    if name == "ServiceNode":
        from .transport.node import ServiceNode

        return ServiceNode
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
