"""The simulation client on Zenoh: PyBullet physics behind the service's joint-state/command protocol.

Lockstep (default): publish the joint state, wait for the command answering it,
apply it, step the physics one control period. Commands the simulator refuses
(wrong length, NaN/inf, outside the limits) are reported on ``cds/<id>/sim/errors``
and the robot holds its last accepted command. In real time the placed objects'
positions go out on ``cds/<id>/sim/objects`` ten times a second and what happens to
them (placed, contact, lifted, dropped, fell: :mod:`~cds_service.sim.outcome`) on
``cds/<id>/sim/events``. Like the service, nothing is published from a callback.
"""

from __future__ import annotations

import math
import time

from ..config import Config
from ..errors import CDSError, ProtocolError
from ..service.protocol import decode_joint_command, encode_json
from ..service.session import peer_of
from .kinematic_robot import KinematicRobot
from .outcome import ObjectWatch
from .world import SimWorld

__all__ = ["SimClient", "OBJECTS_EVERY_S"]

#: How often the placed objects' positions are published in real time [s].
OBJECTS_EVERY_S = 0.1


class SimClient(KinematicRobot):
    """A :class:`SimWorld` on the service's protocol.

    Args:
        config: Configuration (``[sim]``, ``[zenoh]``, robot id, rate).
        world: An existing world (default: a new one from ``config``, which
            :meth:`fresh_world` may build again).
    """

    def __init__(self, config: Config, world: SimWorld | None = None):
        dt = 1.0 / config.service.rate_hz
        self._owns_world = world is None
        self.world = world or SimWorld(config.sim, dt=dt, profile=config.robot.profile, side=config.service.side)
        q, _ = self.world.joint_state()
        super().__init__(peer_of(config.zenoh), config.service.robot_id, q, dt)
        self.config = config
        self.pub_sim_errors = self.session.declare_publisher(self.keys.sim_errors)
        self.pub_objects = self.session.declare_publisher(self.keys.objects)
        self.pub_events = self.session.declare_publisher(self.keys.sim_events)
        #: The objects placed with :meth:`place_object` and what happens to them (real time).
        self.watch = ObjectWatch(self.world)
        self._token = self.session.liveliness().declare_token(self.keys.sim_alive)
        self.rejected = 0

    def exchange(self):
        """One lockstep period; returns the applied command, or None when it was refused (the robot holds).

        Raises KeyboardInterrupt, before the period starts, once :meth:`stop` was called.
        """
        self._raise_if_stopping()
        q, v = self.world.joint_state()
        self.q = q
        seq = self.send_state(v)
        got = self.wait_command(seq, self.config.sim.command_timeout_s)
        if got is None:
            raise CDSError(
                f"no joint command for state {seq} within {self.config.sim.command_timeout_s} s: is the service running?"
            )
        _, cmd = got
        applied = self.apply(cmd)
        self.world.step()
        self.t += self.dt
        self._report_objects()
        return applied

    def fresh_world(self) -> SimWorld:
        """The world, built anew if it has been stepped since it was built; returns it.

        A trial that starts in a fresh world depends on its own setup alone: the engine
        keeps state from one trial to the next (contact caches, sleeping bodies) that
        teleporting the bodies back does not clear, and that changes a later trial's
        outcome (the same seed grasped or dropped after different trials). Building the
        world costs about half a second. A world given to the constructor is kept as it is.
        """
        if self._owns_world and self.world.stepped:
            old = self.world
            self.world = SimWorld(
                self.config.sim, dt=old.dt, profile=self.config.robot.profile, side=self.config.service.side
            )
            old.close()
            self.watch = ObjectWatch(self.world)
        return self.world

    def apply(self, cmd):
        """Apply a decoded joint command; a refused one is reported on the sim errors key (returns None)."""
        try:
            self.world.apply_command(cmd.positions)
        except ProtocolError as exc:
            self.rejected += 1
            self.pub_sim_errors.put(encode_json({"key": self.keys.joint_command, "reason": str(exc), "seq": cmd.seq}))
            return None
        return cmd

    def publish_objects(self) -> None:
        """The placed objects' positions in the world frame [m] (:meth:`place_object`)."""
        self.pub_objects.put(encode_json({"v": 1, "time": self.t, "objects": self.watch.poses()}))

    def place_object(self, name: str, position) -> dict:
        """Put object ``name`` on its stand at ``position`` [m], watch it, and publish its ``placed`` event."""
        event = self.watch.place(name, position, self.t)
        self.pub_events.put(encode_json(event))
        self.publish_objects()
        return event

    def run_realtime(self, duration_s: float | None = None, *, clock=time.monotonic, sleep=time.sleep) -> None:
        """Stream states and apply the latest command at the control rate, on the wall clock.

        Returns after ``duration_s`` s (None: never), or at the first tick after :meth:`stop`.
        ``clock`` and ``sleep`` are the clock it keeps the rate on (a test gives a fake one).
        """
        deadline = math.inf if duration_s is None else clock() + duration_s
        next_tick = clock()
        while clock() < deadline and not self.stopping:
            q, v = self.world.joint_state()
            self.q = q
            self.send_state(v)
            latest = None
            while not self.commands.empty():
                latest = self.commands.get_nowait()
            if latest is not None:
                try:
                    self.apply(decode_joint_command(latest[1], self.q.size))
                except ProtocolError as exc:  # not even a joint command
                    self.rejected += 1
                    self.pub_sim_errors.put(encode_json({"key": self.keys.joint_command, "reason": str(exc)}))
            self.world.step()
            self.t += self.dt
            self._report_objects()
            next_tick += self.dt
            sleep(max(0.0, next_tick - clock()))

    def _report_objects(self) -> None:
        """Publish the watched objects' events, and their positions every tenth of a second."""
        if not self.watch.placed:
            return
        for event in self.watch.update(self.t):
            self.pub_events.put(encode_json(event))
        every = max(1, round(OBJECTS_EVERY_S / self.dt))
        if round(self.t / self.dt) % every == 0:
            self.publish_objects()

    def close(self) -> None:
        """Undeclare, close the session and the physics client."""
        self._token.undeclare()
        super().close()
        self.world.close()
