"""The tests' shared rigs: a service node with a kinematic robot over Zenoh, and a ROS 2 peer on rmw_zenoh's wire."""

import queue
import time

import numpy as np
from conftest import free_port

from cds_service.config import load_config
from cds_service.service.bridges.ros2 import EMPTY, JOINT_STATE, POSE_STAMPED, STRING, encode_attachment, topic_key
from cds_service.service.control.loop import ControlLoop
from cds_service.service.protocol import decode_joint_command, decode_reply
from cds_service.service.session import peer_of
from cds_service.service.transport.clock import ManualClock
from cds_service.service.transport.node import ServiceNode
from cds_service.sim.kinematic_robot import KinematicRobot


class Rig:
    """A running service node (thread) and a kinematic robot connected to it.

    With ``manual_clock``, the node's runner ticks on a :class:`ManualClock` that only the
    test moves (:meth:`advance`, :meth:`stream`): a real-time runner in lockstep, with its
    messages still on a real Zenoh session.
    """

    def __init__(self, grasp_set, clock="lockstep", manual_clock=False, **overrides):
        port = free_port()
        self.config = load_config(
            overrides={
                "service.clock": clock,
                "service.rate_hz": 100.0,
                "zenoh.listen": [f"tcp/127.0.0.1:{port}"],
                **overrides,
            },
            environ={},
        )
        self.loop = ControlLoop(grasp_set, self.config)
        self.clock = ManualClock() if manual_clock else None
        self.node = ServiceNode(self.loop, self.config, clock=self.clock)
        self.thread = self.node.start()
        self.robot = KinematicRobot(
            peer_of(self.config.zenoh), self.config.service.robot_id, self.loop.ik.nominal, self.loop.dt
        )
        self.robot.wait_for_service()

    # -- the manual clock ---------------------------------------------------------------------------
    def advance(self, seconds):
        """Move the manual clock on by ``seconds``, at most a period at a time (the runner ticks on each)."""
        left = seconds
        while left > 1e-12:
            dt = min(left, self.loop.dt)
            self.clock.advance(dt)
            left -= dt

    def send_state(self):
        """Send the robot's joint state and wait until the service took it (its runner waits again); its seq."""
        seq = self.robot.send_state()
        self.clock.wait_until(lambda: (robot := self.loop.state.robot) is not None and robot.seq == seq)
        return seq

    def stream(self, n, follow=False):
        """``n`` ticks of the manual clock (a period each, or two), each after a joint state that it answers.

        Returns every command that arrived, in order (recomputed ones too); each period's
        is waited for on the queue, no sleep. With ``follow``, the robot takes the posture
        of each period's command.
        """
        seen = []
        for _ in range(n):
            seq = self.send_state()
            ticks = self.node.ticks
            while self.node.ticks == ticks:  # an advanced tick may have taken this period's slot
                self.clock.advance(self.loop.dt)
            while not seen or seen[-1].state_seq != seq:
                try:
                    _, payload = self.robot.commands.get(timeout=5.0)
                except queue.Empty:
                    raise AssertionError(f"no command answered state {seq}") from None
                seen.append(decode_joint_command(payload, self.robot.q.size))
            if follow:
                self.robot.q = seen[-1].positions.copy()
        return seen

    def statuses_through(self, tick, timeout=5.0):
        """Every status up to and including the first of tick ``tick`` or later (waits on the queue)."""
        out = self.robot.drain(self.robot.statuses)
        deadline = time.monotonic() + timeout
        while not any(s["tick"] >= tick for s in out):
            try:
                out.append(decode_reply(self.robot.statuses.get(timeout=max(0.0, deadline - time.monotonic()))))
            except queue.Empty:
                raise AssertionError(f"no status of tick {tick} within {timeout} s") from None
        return out

    def target_near_hand(self, offset=(-0.15, -0.08, -0.05)):
        p, _ = self.loop.ik.frame_pose(self.loop.ik.frame_name("power"))
        return p + np.array(offset)

    def status(self, timeout=1.0):
        """The status of the tick that answered the robot's latest state (waits on the queue, up to ``timeout``)."""
        deadline, found = time.monotonic() + timeout, None
        while found is None:
            try:
                s = decode_reply(self.robot.statuses.get(timeout=max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                raise AssertionError(f"no status for state {self.robot.seq}") from None
            if s.get("state_seq") == self.robot.seq:
                found = s
        for s in self.robot.drain(self.robot.statuses):  # a later status of the same state is the one to read
            if s.get("state_seq") == self.robot.seq:
                found = s
        return found

    def errors(self, timeout=1.0, n=1):
        """At least ``n`` error records, if they come within ``timeout`` (waits on the queue)."""
        out, deadline = self.robot.drain(self.robot.errors), time.monotonic() + timeout
        while len(out) < n and (left := deadline - time.monotonic()) > 0:
            try:
                out.append(decode_reply(self.robot.errors.get(timeout=left)))
            except queue.Empty:
                break
        return out + self.robot.drain(self.robot.errors)

    def close(self):
        ended = self.node.shutdown()
        self.robot.close()
        return not ended


def check_command(rig, previous, cmd):
    d = rig.loop.desc
    q = cmd.positions
    assert np.all(np.isfinite(q))
    assert np.all(q >= d.lower - 1e-12) and np.all(q <= d.upper + 1e-12)
    if previous is not None:
        assert np.all(np.abs(q - previous) <= d.velocity * rig.loop.dt + 1e-9)


class RosPeer:
    """What a ROS 2 node on rmw_zenoh puts on the wire: CDR on the typed keys, with the attachment."""

    def __init__(self, session, codec, domain=0, namespace="/icub"):
        self.session, self.codec, self.domain = session, codec, domain
        self.gid, self.seq = bytes(range(100, 116)), 0
        self.commands: queue.SimpleQueue = queue.SimpleQueue()
        self.attachments: queue.SimpleQueue = queue.SimpleQueue()  # of the commands, in order (None: none came)
        key = topic_key(domain, f"{namespace}/joint_commands", JOINT_STATE, codec.type_hash(JOINT_STATE))

        def take(sample):
            self.attachments.put(sample.attachment.to_bytes() if sample.attachment is not None else None)
            self.commands.put(sample.payload.to_bytes())

        self._sub = session.declare_subscriber(key, take)
        self.pub_target = session.declare_publisher(
            topic_key(domain, f"{namespace}/cds/target", POSE_STAMPED, codec.type_hash(POSE_STAMPED))
        )
        self.pub_grasp = session.declare_publisher(
            topic_key(domain, f"{namespace}/cds/grasp", STRING, codec.type_hash(STRING))
        )
        self.pub_reset = session.declare_publisher(
            topic_key(domain, f"{namespace}/cds/reset", EMPTY, codec.type_hash(EMPTY))
        )

    def _put(self, pub, payload):
        self.seq += 1
        pub.put(payload, attachment=encode_attachment(self.seq, time.time_ns(), self.gid))

    def pose(self, position, frame_id="world", quat=(0.0, 0.0, 0.0, 1.0)):
        self._put(self.pub_target, self.codec.pose_stamped(0.0, frame_id, position, quat))

    def grasp(self, name):
        self._put(self.pub_grasp, self.codec.string(name))

    def reset(self):
        self._put(self.pub_reset, self.codec.empty())
