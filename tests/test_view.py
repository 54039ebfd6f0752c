"""`cds view` in a real headless browser: the robot is drawn, and it moves with the commands it receives."""

import os
import shutil
import subprocess
import time

import numpy as np
import pytest

pytest.importorskip("viser")
pytest.importorskip("yourdfpy")

from cds_service.service.protocol import Keys, encode_joint_command, encode_json  # noqa: E402
from cds_service.service.session import free_loopback_port  # noqa: E402

CHROMIUM = shutil.which("chromium")
if CHROMIUM is None and os.environ.get("CDS_BROWSER_TESTS"):  # .ci/run installs it and sets this
    raise RuntimeError("CDS_BROWSER_TESTS is set but there is no chromium on PATH")
needs_browser = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)


def _screenshot(url: str, path, tmp_path) -> np.ndarray:
    from PIL import Image

    r = subprocess.run(
        [
            CHROMIUM,
            "--headless=new",
            "--no-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            f"--user-data-dir={tmp_path / 'chromium'}",
            "--window-size=900,700",
            "--virtual-time-budget=20000",
            f"--screenshot={path}",
            url,
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 0 and path.is_file(), r.stderr[-2000:]
    return np.asarray(Image.open(path).convert("RGB"), dtype=float)


@pytest.fixture
def view():
    import zenoh

    from cds_service.config import ZenohSection
    from cds_service.service.bridges.view import LiveView
    from cds_service.service.session import zenoh_config

    port = free_loopback_port()
    session = zenoh.open(zenoh_config(ZenohSection(listen=[f"tcp/127.0.0.1:{port}"])))
    v = LiveView(session, "icub", port=free_loopback_port())
    yield v, session
    v.close()
    session.close()


def test_commands_target_and_status_reach_the_scene(view):
    v, session = view
    keys = Keys("icub")
    q = v.desc.clip(np.zeros(v.desc.n_joints))
    open_aperture = None
    for closing in (0.0, 1.2):  # the right hand's fingers open, then curled
        q = q.copy()
        for i, name in enumerate(v.desc.joint_names):
            if name.startswith("r_") and any(f in name for f in ("index", "middle", "thumb_distal", "thumb_prox")):
                q[i] = np.clip(closing, v.desc.lower[i], v.desc.upper[i])
        session.put(keys.joint_command, encode_joint_command(1, 1, 0.0, q))
        deadline = time.monotonic() + 3.0
        while v.commands == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        v.update()
        v.commands = 0
        if open_aperture is None:
            open_aperture = v.aperture_m()
    assert v.aperture_m() < open_aperture - 0.005  # the commanded fingers closed the drawn hand
    session.put(keys.target, encode_json({"position": [-0.35, 0.1, -0.03]}))
    session.put(keys.status, encode_json({"phase": "reaching", "grasp": "pinch", "xi_m": [0.1, 0.0, 0.0]}))
    deadline = time.monotonic() + 3.0
    while "reaching" not in v.phase.content and time.monotonic() < deadline:
        time.sleep(0.02)
        v.update()
    assert v.target.visible and np.allclose(v.target.position, [-0.35, 0.1, -0.03])
    assert "reaching" in v.phase.content and "pinch" in v.phase.content
    session.put(keys.status, b"{not json")  # a view never stops on a bad message
    time.sleep(0.2)
    v.update()
    assert "bad message" in v.phase.content


@needs_browser
def test_the_page_draws_the_robot_where_it_stands(view, tmp_path):
    v, _ = view
    for _attempt in range(3):  # a busy machine may take the screenshot before the meshes have streamed in
        v.robot.show_visual = True
        with_robot = _screenshot(v.url, tmp_path / "robot.png", tmp_path)
        v.robot.show_visual = False
        empty = _screenshot(v.url, tmp_path / "empty.png", tmp_path)
        changed = np.abs(with_robot - empty).sum(axis=2) > 30.0
        h, w = changed.shape
        robot_region = changed[int(0.15 * h) : int(0.7 * h), int(0.25 * w) : int(0.6 * w)]
        floor_region = changed[int(0.8 * h) :, : int(0.2 * w)]  # far from the robot and its shadow
        if robot_region.mean() > 0.10:
            break
    assert robot_region.mean() > 0.10, robot_region.mean()  # the robot fills the view where it stands
    assert floor_region.mean() < 0.02, floor_region.mean()


def test_the_view_draws_the_robot_of_its_profile():
    """The Panda from its profile: its joints, and its gripper's opening from the hand map's joints."""
    import zenoh

    from cds_service.config import ZenohSection
    from cds_service.kinematics.profile import load_profile
    from cds_service.service.bridges.view import LiveView
    from cds_service.service.session import zenoh_config

    hand = load_profile("panda").arm().hand
    session = zenoh.open(zenoh_config(ZenohSection(listen=[f"tcp/127.0.0.1:{free_loopback_port()}"])))
    v = LiveView(session, "panda", port=free_loopback_port(), profile="panda")
    try:
        assert v.desc.joint_names[:7] == tuple(f"panda_joint{i}" for i in range(1, 8))
        idx = v.desc.index(hand.joints)
        widths = []
        for width in (0.08, 0.02):
            q = v.desc.home()
            q[idx] = hand.to_joints([width])
            v.show_command(q)
            widths.append(v.aperture_m())
        np.testing.assert_allclose(widths, [0.08, 0.02], atol=1e-6)  # pad to pad, as the profile measures it
    finally:
        v.close()
        session.close()
