"""``cds view``: a live view of one robot in the browser, served with viser.

The page shows the robot (the committed URDF, loaded by yourdfpy with its .dae meshes
through pycollada) moving with the service's joint commands, the target (red) and
the simulated objects (from ``cds/<id>/sim/objects``), the CDS phase and grasp, and a
live plot of the hand's distance from the target (``|xi_m|`` of the status) and the
thumb-index aperture (the distance between the two fingertips, from the commanded
joints by forward kinematics) against the robot's clock, over about ``history_s``
seconds of status messages.

Zenoh's callbacks only keep the latest payloads; :meth:`LiveView.update` (the main
thread) decodes them and updates the scene, at ``rate_hz``.
"""

from __future__ import annotations

import collections
import contextlib
import io
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ...errors import CDSError, ProtocolError
from ...kinematics.profile import load_profile
from ...kinematics.robot_model import load_description, resolved_urdf_text
from ..protocol import Keys, decode_joint_command, decode_reply

__all__ = ["LiveView", "CAMERA_POSITION", "CAMERA_LOOK_AT"]

#: The initial camera: in front of the robot and to its right, looking at the right hand's workspace [m, world].
CAMERA_POSITION = (-0.72, -0.42, 0.26)
CAMERA_LOOK_AT = (-0.10, 0.04, -0.02)
_TARGET_COLOR = (230, 60, 60)
_OBJECT_COLOR = (60, 170, 90)


def _viser():
    try:
        import viser
        import yourdfpy
        from viser.extras import ViserUrdf
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise ImportError("cds view needs viser and yourdfpy: pip install 'cds_service[view]'") from exc
    return viser, yourdfpy, ViserUrdf


class LiveView:
    """A viser server showing one robot, fed from its Zenoh keys.

    Args:
        session: A zenoh session on the robot's network.
        robot_id: The robot.
        host, port: Where the page is served (``http://host:port``).
        side: The arm whose hand's aperture is plotted (its name in the profile; "": the first).
        history_s: The plot's time window [s].
        profile: The robot profile (a shipped name, a path or a loaded one; default: the iCub).
    """

    def __init__(
        self,
        session,
        robot_id: str,
        host: str = "127.0.0.1",
        port: int = 8080,
        side: str = "",
        history_s=10.0,
        profile=None,
    ):
        viser, yourdfpy, ViserUrdf = _viser()
        self.keys = Keys(robot_id)
        self.profile = load_profile(profile)
        self.arm = self.profile.arm(side)
        self.desc = load_description(self.profile)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner, whatever verbose says: we say the URL
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.url = f"http://{host}:{self.server.get_port()}"
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = CAMERA_POSITION, CAMERA_LOOK_AT, (0.0, 0.0, 1.0)
        with tempfile.TemporaryDirectory() as tmp:  # yourdfpy wants files: the URDF with absolute mesh paths
            path = Path(tmp) / "robot.urdf"
            path.write_text(resolved_urdf_text(self.profile))
            self.urdf = yourdfpy.URDF.load(str(path), load_meshes=True, build_scene_graph=True)
        self.robot = ViserUrdf(self.server, self.urdf, root_node_name="/robot")
        self._urdf_names = list(self.robot.get_actuated_joint_names())
        self._index = {n: i for i, n in enumerate(self._urdf_names)}
        self.server.scene.add_grid("/ground", width=2.0, height=2.0, position=(0.0, 0.0, -0.1))
        self.target = self.server.scene.add_icosphere("/target", radius=0.012, color=_TARGET_COLOR, visible=False)
        self.objects: dict = {}
        self.phase = self.server.gui.add_markdown("**phase** waiting · **grasp** -")
        self._t0 = time.monotonic()
        self._history: collections.deque = collections.deque(maxlen=int(history_s * 30))
        self.plot = self.server.gui.add_uplot(
            data=(np.zeros(2), np.zeros(2), np.zeros(2)),
            series=(
                {"label": "t [s]"},
                {"label": "hand distance [cm]", "stroke": "red"},
                {"label": "aperture [cm]", "stroke": "blue"},
            ),
            title="hand distance and grip aperture",
            scales={"x": {"time": False}},
            aspect=1.6,
        )
        self.commands = 0
        self._latest: dict[str, bytes] = {}
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(getattr(self.keys, name), lambda s, name=name: self._keep(name, s))
            for name in ("joint_command", "target", "status", "objects")
        ]
        self.show_command(self.desc.home())  # until the first command

    def _keep(self, name: str, sample) -> None:
        with self._lock:
            self._latest[name] = sample.payload.to_bytes()
            if name == "joint_command":
                self.commands += 1

    def show_command(self, positions) -> None:
        """Pose the robot with joint positions in the service's (canonical) order."""
        cfg = np.zeros(len(self._urdf_names))
        for name, q in zip(self.desc.joint_names, np.asarray(positions, float), strict=True):
            i = self._index.get(name)
            if i is not None:
                cfg[i] = q
        self.robot.update_cfg(cfg)
        self.urdf.update_cfg(cfg)

    def aperture_m(self) -> float:
        """The pinch aperture of the pose last shown [m] (the profile's measure)."""

        def pose(link: str):
            T = self.urdf.get_transform(link, self.urdf.base_link)
            return T[:3, 3], T[:3, :3]

        return self.arm.aperture.measure("pinch", pose)

    def update(self) -> None:
        """Apply the latest command, target, objects and status to the page."""
        with self._lock:
            latest, self._latest = self._latest, {}
        try:
            if "joint_command" in latest:
                self.show_command(decode_joint_command(latest["joint_command"], self.desc.n_joints).positions)
            if "target" in latest:
                body = decode_reply(latest["target"])
                self.target.position = tuple(float(v) for v in body["position"])
                self.target.visible = True
            if "objects" in latest:
                self._show_objects(decode_reply(latest["objects"]).get("objects") or {})
            if "status" in latest:
                self._show_status(decode_reply(latest["status"]))
        except (ProtocolError, KeyError, TypeError, ValueError) as exc:  # a view never stops on a bad message
            self.phase.content = f"**bad message**: {exc}"

    def _show_objects(self, objects: dict) -> None:
        for name, pos in objects.items():
            if name not in self.objects:
                self.objects[name] = self.server.scene.add_icosphere(
                    f"/objects/{name}", radius=0.02, color=_OBJECT_COLOR
                )
            self.objects[name].position = tuple(float(v) for v in pos)

    def _show_status(self, status: dict) -> None:
        self.phase.content = f"**phase** {status.get('phase')} · **grasp** {status.get('grasp')}"
        xi_m = status.get("xi_m")
        if xi_m is None:  # no reach yet: nothing to plot (uPlot draws nothing at all with a NaN)
            return
        t = status.get("time")  # the robot's clock (simulation time in lockstep), else ours
        t = float(t) if isinstance(t, (int, float)) else time.monotonic() - self._t0
        self._history.append((t, 100 * float(np.linalg.norm(xi_m)), 100 * self.aperture_m()))
        if len(self._history) >= 2:
            t, d, a = (np.array(col) for col in zip(*self._history, strict=True))
            self.plot.data = (t, d, a)

    def run(self, duration_s: float | None = None, rate_hz: float = 30.0) -> None:
        """Update the page until ``duration_s`` (or Ctrl-C)."""
        deadline = None if duration_s is None else time.monotonic() + duration_s
        try:
            while deadline is None or time.monotonic() < deadline:
                self.update()
                time.sleep(1.0 / rate_hz)
        except KeyboardInterrupt:
            pass

    def close(self) -> None:
        """Stop serving and undeclare the subscriptions."""
        for s in self._subs:
            s.undeclare()
        with contextlib.redirect_stdout(io.StringIO()):  # "(viser) Server stopped"
            self.server.stop()


def check_view_extras() -> None:
    """CDSError naming the install command when viser or yourdfpy is missing."""
    try:
        _viser()
    except ImportError as exc:
        raise CDSError(str(exc)) from None
