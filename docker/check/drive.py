"""`make deploy-check`'s operator: drive the running stack from the host, through the router.

With the operator's credentials (docker/config/operator.toml, and the ``CDS_ZENOH_*``
variables of the environment, e.g. the TLS endpoint and CA): wait for the sim's joint
states, ask the service's health queryable, send a grasp and a target with `cds send`,
and check that the robot moves. ``--refused ENDPOINT`` (repeatable): the operator, with
its credentials, must fail to open a session there (a plain tcp listener left beside
TLS). Exit 0 when all holds; otherwise a message naming the step.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cds_service.config import load_config
from cds_service.errors import ConfigError
from cds_service.service.protocol import Keys, decode_joint_state
from cds_service.service.session import open_session

OPERATOR = Path("docker/config/operator.toml")
TARGET = ("-0.36", "0.10", "-0.03")  # on the table in front of the right hand (world frame, m)


def _cds(*args: str) -> None:
    r = subprocess.run(["cds", *args, "--config", str(OPERATOR)], capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        sys.exit(f"deploy-check: `cds {' '.join(args)}` failed: {r.stderr.strip() or r.stdout.strip()}")
    print(f"  cds {' '.join(args)}: {r.stdout.strip().splitlines()[-1] if r.stdout.strip() else 'ok'}")


def _refused(config, endpoint: str) -> None:
    try:
        session = open_session(dataclasses.replace(config.zenoh, connect=[endpoint]))
    except ConfigError as exc:
        print(f"  {endpoint}: no session: {str(exc).splitlines()[0]}")
        return
    session.close()
    sys.exit(f"deploy-check: the operator opened a session on {endpoint}, which must not accept one")


def main() -> None:
    """Drive the stack; exit non-zero with a reason when a step fails."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--refused", action="append", default=[], metavar="ENDPOINT")
    args = parser.parse_args()
    config = load_config(OPERATOR)
    print(f"  the operator connects to {config.zenoh.connect}")
    for endpoint in args.refused:
        _refused(config, endpoint)
    keys = Keys(config.service.robot_id)
    states: list[np.ndarray] = []
    with open_session(config.zenoh) as session:
        session.declare_subscriber(
            keys.joint_state, lambda s: states.append(decode_joint_state(s.payload.to_bytes()).positions)
        )
        deadline = time.monotonic() + 60.0
        while not states and time.monotonic() < deadline:
            time.sleep(0.1)
        if not states:
            sys.exit("deploy-check: no joint state from the sim within 60 s")
        print(f"  joint states from the sim: {len(states)} so far")
        _cds("health")
        q0 = states[-1].copy()
        _cds("send", "grasp", "power_palm_down")
        _cds("send", "target", *TARGET)
        time.sleep(4.0)
        moved = float(np.abs(states[-1] - q0).max())
        if moved < 0.05:
            sys.exit(f"deploy-check: the robot moved only {moved:.3f} rad in 4 s after the target")
        print(f"  the robot moved: the largest joint change is {moved:.2f} rad")


if __name__ == "__main__":
    main()
