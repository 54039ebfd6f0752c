"""A service and a PyBullet client connected to it, in one process: what the demo and the tests run."""

from __future__ import annotations

from ..config import load_config
from ..service.control.loop import ControlLoop
from ..service.session import free_loopback_port
from ..service.transport.node import ServiceNode
from ..sim.client import SimClient
from ..sim.scenarios import MODES, as_mode

__all__ = ["SimRig", "MODES", "as_mode"]


class SimRig:
    """A service node on a thread (lockstep, its own loopback port) and a sim client on Zenoh.

    The :class:`~cds_service.service.transport.node.ServiceNode` and the :class:`SimClient` talk over
    a real Zenoh session, as in a deployment.

    Args:
        grasp_set: The service's grasp set.
        mode: The service's mode: "coupled", "uncoupled" or "clocked" (a bool: coupled or uncoupled).
        rate_hz: Control rate (the sim steps ``1 / rate_hz`` per exchange).
        overrides: Further configuration (``{"sim.substeps": 4}``, say), over the rig's own.
    """

    def __init__(self, grasp_set, mode: str | bool = "coupled", rate_hz: float = 100.0, overrides: dict | None = None):
        self.mode = mode = as_mode(mode)
        self.coupled = mode == "coupled"
        self.config = load_config(
            overrides={
                "service.clock": "lockstep",
                "service.rate_hz": rate_hz,
                "service.coupled": mode != "uncoupled",
                "service.clocked": mode == "clocked",
                "zenoh.listen": [f"tcp/127.0.0.1:{free_loopback_port()}"],
                **(overrides or {}),
            },
            environ={},
        )
        self.loop = ControlLoop(grasp_set, self.config)
        self.node = ServiceNode(self.loop, self.config)
        self.node.start()
        self.client = SimClient(self.config)
        self.client.wait_for_service()

    def close(self) -> None:
        """Stop the service, then close the client and its physics."""
        self.node.shutdown()
        self.client.close()
