"""A kinematic robot on Zenoh: publishes joint states, applies joint commands exactly (no physics).

Used by the tests and ``cds bench loop`` as the scripted counterpart of the
service, and handy to try the service without PyBullet. In lockstep it sends
state ``seq``, waits for the command answering it, applies it and advances time
by ``dt``; :meth:`step` does one such exchange. Like the service, it never
publishes from a zenoh callback: callbacks only fill queues.

:meth:`KinematicRobot.stop` (what ``cds sim`` does on SIGINT and SIGTERM) only sets a
flag, read at the next exchange or tick: a stop never lands inside a queue's lock that a
zenoh callback thread then waits on, so the session always closes.

Each queue is a :class:`Mailbox` that keeps the latest ``MAILBOX_SIZE`` messages and
drops the oldest beyond: a client that never reads its statuses (a real-time
simulation, say) stays the same size however long it runs.
"""

from __future__ import annotations

import queue
import secrets
import threading
import time

import numpy as np

from ..config import ZenohSection
from ..errors import CDSError
from ..service.protocol import (
    SEQ_MODULUS,
    Keys,
    decode_joint_command,
    decode_reply,
    encode_joint_state,
    encode_json,
    seq_after,
)
from ..service.session import open_session, wait_for_subscriber

__all__ = ["MAILBOX_SIZE", "KinematicRobot", "Mailbox"]

#: Messages a robot keeps per queue before it drops the oldest (5 s of statuses at 200 Hz).
MAILBOX_SIZE = 1024


class Mailbox(queue.Queue):
    """A queue of the latest ``maxsize`` messages: a put on a full one drops the oldest (counted).

    It never blocks the putting thread (zenoh's), and reads as a ``queue.Queue`` does.
    """

    def __init__(self, maxsize: int = MAILBOX_SIZE):
        if maxsize < 1:
            raise ValueError(f"a mailbox holds at least one message, not {maxsize}")
        super().__init__(maxsize)
        #: Messages dropped to make room for newer ones.
        self.dropped = 0

    def put(self, item, block: bool = True, timeout: float | None = None) -> None:
        """Add ``item``, dropping the oldest message when full (``block`` and ``timeout`` are ignored)."""
        while True:
            try:
                super().put(item, block=False)
                return
            except queue.Full:
                try:
                    self.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass


class KinematicRobot:
    """Joint states out, joint commands in, over Zenoh.

    Args:
        zenoh: Session settings (typically ``peer_of(service_config.zenoh)``).
        robot_id: Key prefix id.
        q0: Initial joint positions [rad] (canonical order).
        dt: Time advanced per exchange [s].
    """

    def __init__(self, zenoh: ZenohSection, robot_id: str, q0, dt: float):
        self.keys = Keys(robot_id)
        self.session = open_session(zenoh)
        self.q = np.array(q0, dtype=float)
        self.dt = dt
        self.t = 0.0
        self.seq = 0
        #: This process's session in its joint states (a new one on :meth:`restart`); its events name it as sender.
        self.epoch = secrets.randbits(32) or 1
        self.commands = Mailbox()
        self.errors = Mailbox()
        self.statuses = Mailbox()
        self.accepted = Mailbox()
        self.event_seq = 0
        self._stopping = threading.Event()
        self._subs = [
            self.session.declare_subscriber(
                self.keys.joint_command, lambda s: self.commands.put((time.perf_counter(), s.payload.to_bytes()))
            ),
            self.session.declare_subscriber(self.keys.errors, lambda s: self.errors.put(s.payload.to_bytes())),
            self.session.declare_subscriber(self.keys.status, lambda s: self.statuses.put(s.payload.to_bytes())),
            self.session.declare_subscriber(self.keys.accepted, lambda s: self.accepted.put(s.payload.to_bytes())),
        ]
        self.pub_state = self.session.declare_publisher(self.keys.joint_state)
        self.pub_target = self.session.declare_publisher(self.keys.target)
        self.pub_grasp = self.session.declare_publisher(self.keys.grasp)
        self.pub_reset = self.session.declare_publisher(self.keys.reset)

    def stop(self) -> None:
        """Ask the robot to stop (thread-safe; a signal handler may call it).

        The wait for the service and each lockstep exchange then raise KeyboardInterrupt,
        and a real-time run returns, at its next tick, where no lock is held.
        """
        self._stopping.set()

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` was called."""
        return self._stopping.is_set()

    def _raise_if_stopping(self) -> None:
        if self._stopping.is_set():
            raise KeyboardInterrupt(f"the robot {self.keys.robot_id!r} was asked to stop")

    def wait_for_service(self, timeout_s: float = 10.0) -> None:
        """Block until the service subscribes to our joint states."""
        found = wait_for_subscriber(self.pub_state, timeout_s, stop=self._stopping)
        self._raise_if_stopping()
        if not found:
            raise CDSError(f"no service subscribed to {self.keys.joint_state} within {timeout_s} s")
        for pub in (self.pub_target, self.pub_grasp, self.pub_reset):
            wait_for_subscriber(pub, timeout_s, stop=self._stopping)
        self._raise_if_stopping()

    def service_rate_hz(self, timeout_s: float = 2.0) -> float | None:
        """The service's control rate [Hz], from its configuration query; None when it does not answer."""
        for reply in self.session.get(self.keys.query("config"), timeout=timeout_s):
            if reply.ok is not None:
                return float(decode_reply(reply.ok.payload.to_bytes())["service"]["rate_hz"])
        return None

    def send_state(self, velocities=None) -> int:
        """Publish the current joint state (``self.q``, ``self.t``); returns its seq."""
        self.seq += 1
        self.pub_state.put(encode_joint_state(self.seq, self.t, self.q, velocities, epoch=self.epoch))
        return self.seq

    @property
    def sender(self) -> str:
        """The name this robot's targets, grasps and resets carry (their ``seq`` is ordered per sender)."""
        return f"robot-{self.epoch:08x}"

    def restart(self) -> None:
        """Start over as a restarted robot process would: a new session (epoch), seq and time from 0."""
        self.epoch = (self.epoch + 1 + secrets.randbits(31)) % SEQ_MODULUS or 1
        self.seq, self.t, self.event_seq = 0, 0.0, 0

    def wait_command(self, seq: int, timeout_s: float = 5.0):
        """The command answering state ``seq`` (older ones are dropped); None on timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                arrival, payload = self.commands.get(timeout=remaining)
            except queue.Empty:
                return None
            cmd = decode_joint_command(payload, self.q.size)
            if cmd.state_seq == seq % SEQ_MODULUS or seq_after(cmd.state_seq, seq):
                return arrival, cmd

    def step(self, timeout_s: float = 5.0):
        """One lockstep exchange: send the state, wait for its command, apply it, advance time."""
        seq = self.send_state()
        got = self.wait_command(seq, timeout_s)
        if got is None:
            raise CDSError(f"no joint command for state {seq} within {timeout_s} s")
        _, cmd = got
        self.q = cmd.positions.copy()
        self.t += self.dt
        return cmd

    def _event(self, publisher, msg: dict, wait: bool, timeout_s: float) -> bool:
        """Publish a target/grasp with the next event seq; with ``wait``, block until the service accepted it.

        Returns False when it was rejected (the reason is on the errors key) or not acknowledged in time.
        """
        self.event_seq += 1
        seq = msg.setdefault("seq", self.event_seq)
        msg.setdefault("sender", self.sender)
        publisher.put(encode_json(msg))
        if not wait:
            return True
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                ack = decode_reply(self.accepted.get(timeout=max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                return False
            if ack.get("key") == str(publisher.key_expr) and ack.get("seq") == seq:
                return True
        return False

    def send_target(
        self, position, quat=None, hold: bool = False, wait: bool = True, timeout_s: float = 2.0, **extra
    ) -> bool:
        """Publish a target (world frame); by default wait until the service accepted it (see :meth:`_event`)."""
        msg = {"position": list(map(float, position)), "hold": hold, **extra}
        if quat is not None:
            msg["quat"] = list(map(float, quat))
        return self._event(self.pub_target, msg, wait, timeout_s)

    def send_grasp(self, name: str, wait: bool = True, timeout_s: float = 2.0, **extra) -> bool:
        """Publish a grasp selection; by default wait until the service accepted it."""
        return self._event(self.pub_grasp, {"grasp": name, **extra}, wait, timeout_s)

    def send_reset(self, wait: bool = True, timeout_s: float = 2.0) -> bool:
        """Ask the service to start a new episode; by default wait until it did."""
        return self._event(self.pub_reset, {}, wait, timeout_s)

    def drain(self, q: queue.Queue, decode=True) -> list:
        """Everything received so far on one of the queues."""
        out: list = []
        while True:
            try:
                item = q.get_nowait()
            except queue.Empty:
                return out
            out.append(decode_reply(item) if decode else item)

    def close(self) -> None:
        """Undeclare and close the session."""
        for s in self._subs:
            s.undeclare()
        self.session.close()
