"""``cds bench ros2``: how many ticks the first target of a fresh service takes, over ROS 2 and native.

Each start is a fresh service (real time, 200 Hz, ``[ros2] enabled``) on a loopback port, a
kinematic robot streaming joint states at the control rate from a thread, and one
first target: on ``cds/<id>/target`` (native) or as a PoseStamped with rmw_zenoh's
attachment on ``<ns>/cds/target`` (ROS 2). The figure is the number of commands the robot
receives from the target's send until the first one that moved (the reach started):
the target's way in, in ticks, as the robot sees it. Starts alternate which way goes
first; every start builds its own service, so the ROS bridge's first message is a
first message each time.

The baseline beside them, ``ros2 (cold decoders)``: the same with the bridge's warm-up
undone (:meth:`~cds_service.service.bridges.ros2.Ros2Codec.warm` a no-op for that
service), as the bridge was before it built its decoders at start.
"""

from __future__ import annotations

import queue
import threading
import time
from unittest import mock

import numpy as np

from ..config import load_config
from ..kinematics.ik import nominal_posture
from ..service.bridges.ros2 import POSE_STAMPED, Ros2Codec, encode_attachment, topic_key
from ..service.control.loop import ControlLoop
from ..service.protocol import decode_joint_command
from ..service.session import free_loopback_port, peer_of, wait_for_subscriber
from ..service.transport.node import ServiceNode
from ..sim.kinematic_robot import KinematicRobot
from .loop import bench_grasp_set

__all__ = ["first_target", "markdown", "run"]

#: The GID of the benchmark's ROS publisher (any 16 bytes: the service orders by it).
_GID = bytes(range(200, 216))


def _ticks_to_move(robot: KinematicRobot, send, timeout_s: float = 3.0) -> int | None:
    """Send (``send()``), then count commands until one differs from the one before; None on timeout."""
    robot.drain(robot.commands, decode=False)
    try:
        _, payload = robot.commands.get(timeout=timeout_s)
    except queue.Empty:
        return None
    last = decode_joint_command(payload, robot.q.size).positions
    send()
    deadline = time.monotonic() + timeout_s
    for n in range(1, 10_000):
        try:
            _, payload = robot.commands.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            return None
        q = decode_joint_command(payload, robot.q.size).positions
        if np.abs(q - last).max() > 1e-9:
            return n
        last = q
    return None


def first_target(gs, via: str, rate: float = 200.0, cold: bool = False) -> int | None:
    """One fresh service: ticks until its first target, sent ``via`` "native" or "ros2", moves the robot.

    ``cold``: the service's ROS bridge does not build its decoders at start (the baseline).
    """
    config = load_config(
        overrides={
            "service.rate_hz": rate,
            "service.clock": "realtime",
            "ros2.enabled": True,
            "zenoh.listen": [f"tcp/127.0.0.1:{free_loopback_port()}"],
        },
        environ={},
    )
    loop = ControlLoop(gs, config)
    if cold:
        with mock.patch.object(Ros2Codec, "warm", lambda self: None):
            node = ServiceNode(loop, config)
    else:
        node = ServiceNode(loop, config)
    node.start()
    q0 = nominal_posture(loop.desc)
    robot = KinematicRobot(peer_of(config.zenoh), config.service.robot_id, q0, loop.dt)
    stop = threading.Event()

    def stream():  # the robot's joint states at the control rate
        while not stop.is_set():
            robot.send_state()
            time.sleep(1.0 / rate)

    streamer = threading.Thread(target=stream, daemon=True)
    try:
        robot.wait_for_service()
        codec = Ros2Codec()
        key = topic_key(0, "/icub/cds/target", POSE_STAMPED, codec.type_hash(POSE_STAMPED))
        ros_pub = robot.session.declare_publisher(key)
        wait_for_subscriber(ros_pub, 5.0)
        p, _ = loop.ik.pose(q0, loop.ik.frame_name("power"))
        target = p + np.array([-0.15, -0.08, -0.05])
        pose = codec.pose_stamped(0.0, "world", target)
        streamer.start()
        if via == "ros2":
            return _ticks_to_move(
                robot, lambda: ros_pub.put(pose, attachment=encode_attachment(1, time.time_ns(), _GID))
            )
        return _ticks_to_move(robot, lambda: robot.send_target(target.tolist(), wait=False))
    finally:
        stop.set()
        if streamer.is_alive():
            streamer.join(2.0)
        robot.close()
        node.shutdown()


def run(starts: int = 20, model: str | None = None, out=print) -> dict:
    """``starts`` fresh services for each way in (and the cold baseline); the ticks' p50, p99 and worst per way."""
    gs = bench_grasp_set(model)
    ways = {"native": ("native", False), "ros2": ("ros2", False), "ros2 (cold decoders)": ("ros2", True)}
    ticks: dict[str, list] = {name: [] for name in ways}
    for k in range(starts):
        order = list(ways) if k % 2 == 0 else list(reversed(ways))
        for name in order:
            via, cold = ways[name]
            ticks[name].append(first_target(gs, via, cold=cold))
        out(f"  start {k + 1}/{starts}: " + ", ".join(f"{n} {ticks[n][-1]}" for n in ways) + " tick(s)")
    rows = {}
    for via, values in ticks.items():
        got = np.array([v for v in values if v is not None], dtype=float)
        rows[via] = {
            "starts": len(values),
            "missed": len(values) - got.size,
            "p50": float(np.percentile(got, 50)) if got.size else None,
            "p99": float(np.percentile(got, 99)) if got.size else None,
            "worst": float(got.max()) if got.size else None,
            "ticks": values,
        }
    out(markdown(rows))
    return rows


def markdown(rows: dict) -> str:
    """The figures as ``docs/bench-ros2.md`` shows them (written by ``cds bench ros2 --markdown``)."""

    def cell(v):
        return "-" if v is None else f"{v:.1f}"

    n = max(r["starts"] for r in rows.values())
    lines = [
        "# The first target of a fresh service: ROS 2 beside native",
        "",
        f"Written by `cds bench ros2 --starts {n} --markdown docs/bench-ros2.md` (do not edit by hand).",
        "Each row: that many fresh services (real time, 200 Hz, `[ros2] enabled`) and one first target each;",
        "the figure is the number of commands the robot received from the send to the first that moved.",
        "`ros2 (cold decoders)` is the baseline: the bridge's warm-up at start undone.",
        "",
        "| first target of a fresh service, via | starts | missed | p50 [ticks] | p99 [ticks] | worst [ticks] |",
        "|---|---|---|---|---|---|",
    ]
    for via, r in rows.items():
        lines.append(
            f"| {via} | {r['starts']} | {r['missed']} | {cell(r['p50'])} | {cell(r['p99'])} | {cell(r['worst'])} |"
        )
    return "\n".join(lines) + "\n"
