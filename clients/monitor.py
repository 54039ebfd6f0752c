#!/usr/bin/env python3
"""Print a running service's status messages (docs/protocol.md): phase, grasp, hand, IK error.

python clients/monitor.py --count 50
"""

import argparse
import json
import queue

import zenoh


def main(conf: zenoh.Config, key: str, count: int = 10, timeout_s: float = 5.0) -> list[dict]:
    """Collect up to ``count`` messages from ``key`` (``cds/<robot>/status``) within ``timeout_s``; prints each."""
    got = queue.Queue()
    seen = []
    with zenoh.open(conf) as session:
        session.declare_subscriber(key, lambda s: got.put(s.payload.to_bytes()))
        while len(seen) < count:
            try:
                status = json.loads(got.get(timeout=timeout_s))
            except queue.Empty:
                break
            seen.append(status)
            ik = status.get("ik") or {}
            print(
                f"{status.get('phase', '?'):<10} {status.get('grasp', '-'):<16} tick {status.get('tick', '-')}"
                f"  IK position error {ik.get('position_error_m', float('nan')):.4f} m"
            )
    return seen


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the service's endpoint")
    p.add_argument("--robot-id", default="icub")
    p.add_argument("--count", type=int, default=10)
    args = p.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    main(conf, f"cds/{args.robot_id}/status", args.count)
