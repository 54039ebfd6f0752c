#!/usr/bin/env python3
"""A robot built on the wire protocol alone (docs/protocol.md): no cds_service internals.

It publishes its joint state, waits for the command that answers it, and applies the
command (a kinematic robot: it goes exactly where it is told), in lockstep with a
``cds serve --lockstep`` service:

    cds serve --model out/demo/grasp_set.json --lockstep &
    python clients/robot.py --connect tcp/127.0.0.1:7447 --ticks 300
"""

import argparse
import threading

import numpy as np
import zenoh

from cds_service.service.protocol import Keys, decode_joint_command, encode_joint_state


def main(conf: zenoh.Config, robot_id: str = "icub", n_joints: int = 60, ticks: int = 100, dt: float = 0.01) -> int:
    """Run ``ticks`` lockstep exchanges; returns the number of commands applied."""
    keys, q = Keys(robot_id), np.zeros(n_joints)
    answers, answered = {}, threading.Condition()

    def on_command(sample):  # decode only: never publish from a callback
        cmd = decode_joint_command(sample.payload.to_bytes(), n_joints, keys.joint_command)
        with answered:
            answers[cmd.state_seq] = cmd
            answered.notify_all()

    with zenoh.open(conf) as session:
        session.declare_subscriber(keys.joint_command, on_command)
        state = session.declare_publisher(keys.joint_state)
        applied = 0
        for seq in range(ticks):
            state.put(encode_joint_state(seq, seq * dt, q))
            with answered:
                if answered.wait_for(lambda s=seq: s in answers, timeout=2.0):
                    q = answers.pop(seq).positions.copy()
                    applied += 1
    return applied


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the service's endpoint")
    p.add_argument("--robot-id", default="icub")
    p.add_argument("--ticks", type=int, default=100)
    args = p.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{args.connect}"]')
    n = main(conf, args.robot_id, ticks=args.ticks)
    print(f"{n} of {args.ticks} joint states answered and applied")
