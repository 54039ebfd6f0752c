#!/usr/bin/env python3
"""Send one target or grasp to a running service and print its answer (docs/protocol.md).

python clients/send.py target -0.37 0.10 -0.035 [--hold]
python clients/send.py grasp power_palm_up
"""

import argparse
import json
import queue
import time

import zenoh


def main(conf: zenoh.Config, key: str, message: dict, timeout_s: float = 5.0) -> str:
    """Publish ``message`` on ``key`` (``cds/<robot>/target`` or ``.../grasp``); returns "accepted" or the reason."""
    prefix = key.rsplit("/", 1)[0]
    message = {"v": 1, **message, "seq": time.time_ns() // 1000}
    answers = queue.Queue()
    with zenoh.open(conf) as session:
        for kind in ("accepted", "errors"):
            session.declare_subscriber(
                f"{prefix}/{kind}", lambda s, k=kind: answers.put((k, json.loads(s.payload.to_bytes())))
            )
        pub = session.declare_publisher(key)
        deadline = time.monotonic() + timeout_s
        while not pub.matching_status.matching:  # the service's subscriber, once routing knows it
            if time.monotonic() > deadline:
                return f"no service subscribes to {key}"
            time.sleep(0.01)
        pub.put(json.dumps(message))
        while time.monotonic() < deadline:
            try:
                kind, answer = answers.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if answer.get("seq") == message["seq"]:
                return "accepted" if kind == "accepted" else answer.get("reason", "rejected")
    return f"no answer within {timeout_s:g} s"


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the service's endpoint")
    p.add_argument("--robot-id", default="icub")
    sub = p.add_subparsers(dest="what", required=True)
    t = sub.add_parser("target")
    t.add_argument("xyz", type=float, nargs=3)
    t.add_argument("--hold", action="store_true")
    g = sub.add_parser("grasp")
    g.add_argument("name")
    args = p.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    msg = {"position": args.xyz, "hold": args.hold} if args.what == "target" else {"grasp": args.name}
    answer = main(conf, f"cds/{args.robot_id}/{args.what}", msg)
    print(answer)
    raise SystemExit(0 if answer == "accepted" else 1)
