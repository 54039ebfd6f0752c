"""A ROS 2 peer on another eclipse-zenoh release (its own virtualenv) drives the service over rmw_zenoh's wire.

Outside the default suite: it needs an interpreter with that release, given as
``CDS_INTEROP_PYTHON`` (``make interop`` builds the virtualenvs and runs this for each).
"""

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

PYTHON = os.environ.get("CDS_INTEROP_PYTHON")
pytestmark = pytest.mark.skipif(not PYTHON, reason="CDS_INTEROP_PYTHON names no interpreter (make interop)")
PEER = Path(__file__).resolve().parents[1] / "interop" / "ros_peer.py"


def test_a_ros_peer_on_another_zenoh_release_moves_the_robot_and_reads_the_commands(small_grasp_set):
    pytest.importorskip("placo")
    from rigs import Rig

    rig = Rig(small_grasp_set, **{"ros2.enabled": True})
    stop = threading.Event()

    def robot():  # a lockstep kinematic robot: every state answered by a command
        while not stop.is_set():
            rig.robot.step()

    th = threading.Thread(target=robot, daemon=True)
    th.start()
    try:
        endpoint = rig.config.zenoh.listen[0]
        target = [f"{v:.4f}" for v in rig.target_near_hand()]
        run = subprocess.run(
            [PYTHON, str(PEER), "--connect", endpoint, "--target", *target, "--grasp", "pinch"],
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        stop.set()
        th.join(10.0)
        phase, grasp = rig.loop.phase, rig.loop.controller.grasp
        rig.close()
    assert run.stdout.strip(), run.stderr
    found = json.loads(run.stdout.strip().splitlines()[-1])
    print(json.dumps(found), file=sys.stderr)
    assert found["ok"], found
    assert found["joints"] == len(rig.loop.desc.joint_names)
    assert phase in ("reaching", "converged") and grasp == "pinch"  # the old release's messages were applied
