"""One configuration for the service and the simulation client: TOML file, environment, flags.

Precedence: defaults < the robot profile's ``[config]`` table (the options its robot
and scene need, for example the Panda's task frame and workspace) < TOML file
(``--config``) < environment variables ``CDS_<SECTION>_<KEY>`` (for example
``CDS_SERVICE_RATE_HZ=1000``) < command-line flags. Every option, its default and its meaning is listed by ``cds config
--defaults`` and in ``docs/configuration.md``; an invalid value is refused with the
offending key and the valid range (:class:`~cds_service.errors.ConfigError`).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError

__all__ = [
    "ServiceSection",
    "ZenohSection",
    "SimSection",
    "IKSection",
    "RobotSection",
    "Ros2Section",
    "LoggingSection",
    "Config",
    "load_config",
    "defaults_toml",
]


def _opt(default, doc: str, *, range=None, choices=None, length=None, items=str):  # noqa: A002 - "range" reads best here
    meta = {"doc": doc, "range": range, "choices": choices, "length": length, "items": items}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: json.loads(json.dumps(default)), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class ServiceSection:
    """``[service]``: the control loop."""

    robot_id: str = _opt("icub", "robot id: keys are cds/<robot_id>/...")
    model: str = _opt("out/demo/grasp_set.json", "grasp set file (cds learn output)")
    rate_hz: float = _opt(200.0, "control rate [Hz] (CDS dt = 1 / rate_hz)", range=(1.0, 2000.0))
    clock: str = _opt(
        "realtime", "realtime: own timer; lockstep: one tick per joint-state message", choices=("realtime", "lockstep")
    )
    watchdog_timeout_s: float = _opt(
        0.1,
        "hold the posture when the joint state is older than this [s]; also the silence after which a sender that names no epoch may restart",
        range=(0.001, 10.0),
    )
    side: str = _opt(
        "", "the arm whose hand the CDS drives, by its name in the robot profile (empty: the profile's first)"
    )
    initial_grasp: str = _opt("", "grasp at start (empty: the first of the model file)")
    coupled: bool = _opt(True, "false runs the uncoupled baseline (each DS on its own)")
    clocked: bool = _opt(
        False,
        "true runs the time-indexed baseline: the hand on the master DS, the fingers replaying the"
        " demonstrations' mean trajectory over the nominal reach duration (overrides coupled)",
    )
    explicit_step: bool = _opt(
        True,
        "keep the gains predicted at a perturbation within Algorithm 1's explicit slave step"
        " (alpha beta dt L <= 0.5: alpha gives way first); false lets larger gains run the implicit step",
    )
    speed_scale: float = _opt(
        1.0,
        "scales the master DS's velocity: the hand reaches this many times faster (the learned field's"
        " direction and its stability unchanged)",
        range=(0.2, 5.0),
    )
    rise_gain: float = _opt(
        0.0,
        "lift of the master's velocity low beside the target, as a multiple of its speed: the hand comes round"
        " over the object instead of straight at it, the field's stability kept (0: the learned field as it is)",
        range=(0.0, 10.0),
    )
    rise_below_m: float = _opt(
        0.03, "the lift acts while the hand is less than this above the target [m]", range=(0.0, 0.5)
    )
    rise_beyond_m: float = _opt(0.02, "and farther than this from the target sideways [m]", range=(0.0, 0.5))
    rise_skip_grasps: list = _opt(
        [], "grasps the lift leaves out: a grasp whose hand comes from below (the iCub's palm-up catch)"
    )
    gains: list = _opt(
        [],
        "[alpha, beta] used at every perturbation instead of the ones predicted from the hand's speed"
        " (empty: predicted, paper Fig. 9)",
        length=(0, 2),
        items=float,
    )
    carry_speed_m_s: float = _opt(0.08, "speed of moves with the grasp held (hold: true) [m/s]", range=(0.001, 1.0))
    arrival_tolerance_m: float = _opt(
        0.005,
        "the coupling sees the hand as arrived within this distance [m] (0: the learned Psi = norm)",
        range=(0.0, 0.05),
    )
    epsilon: float = _opt(5e-3, "CDS convergence threshold on the velocities [m/s, rad/s]", range=(1e-9, 1.0))
    task_frame_yaw_deg: float = _opt(
        180.0, "rotation about world z of the frame the grasp models were learned in [deg]", range=(-360.0, 360.0)
    )
    target_max_age_s: float = _opt(
        2.0,
        "a stamp older (or further ahead) than this is refused [s]: against Unix time in real time, sim time in lockstep",
        range=(0.0, 3600.0),
    )
    workspace_min: list = _opt([-0.65, -0.15, -0.40], "workspace box, lower corner in the world frame [m]", length=3)
    workspace_max: list = _opt([0.05, 0.55, 0.35], "workspace box, upper corner in the world frame [m]", length=3)
    body_margin_m: float = _opt(
        0.02,
        "a target closer than this to a part of the robot's body (the profile's [body], but the reaching arm's own)"
        " is refused [m]",
        range=(0.0, 0.2),
    )
    table_margin_m: float = _opt(
        0.02,
        "a target over the profile's scene table less than this above its top is refused [m]",
        range=(0.0, 0.2),
    )
    scene_table: bool = _opt(True, "the profile's scene table is there: targets below its top are refused")
    reach_tolerance_m: float = _opt(
        0.02,
        "a target the hand surely stops more than this short of (farther from the arm's base than its chain of links"
        " is long) is refused [m]",
        range=(0.0, 1.0),
    )
    blocked_after_s: float = _opt(
        0.5,
        "a reach the IK has held back this long [s] (kept out of the body or the table, or short of the master's"
        " step by more than blocked_ik_error_m or of its orientation by more than blocked_ik_orientation_rad), the"
        " hand coming less than blocked_progress_m nearer the target,"
        " ends in phase blocked: the posture is held",
        range=(0.01, 60.0),
    )
    blocked_progress_m: float = _opt(
        0.005, "how much nearer the target [m] a held-back hand must come to go on reaching", range=(0.0, 0.1)
    )
    blocked_ik_error_m: float = _opt(
        0.001,
        "the IK is short of the master's step by more than this [m]: the joints' limits hold the hand back",
        range=(1e-5, 0.1),
    )
    blocked_ik_orientation_rad: float = _opt(
        0.1,
        "the IK is short of the slave's orientation by more than this [rad]: the joints' limits hold the hand back",
        range=(1e-4, 3.2),
    )
    stalled_after_s: float = _opt(
        1.0,
        "a reach whose hand came less than 1 mm nearer the target over this long [s], the master asking it to"
        " move (the robot does not follow: the physics, an obstacle, a hand holding it), is said to be stalled"
        " in the status, with its distance; the reach goes on",
        range=(0.05, 60.0),
    )
    teleop_timeout_s: float = _opt(
        0.25,
        "teleoperation's dead-man: no teleop message for this long [s] (the robot's clock), the hand holds where"
        " it is until the next",
        range=(0.01, 10.0),
    )
    pinch_grasps: list = _opt(["pinch"], "grasps controlled at the pinch frame (others: the power-grasp frame)")
    status_rate_hz: float = _opt(
        100.0, "telemetry rate [Hz]: status every max(1, rate_hz / status_rate_hz) ticks", range=(0.1, 2000.0)
    )
    recompute_on_message: bool = _opt(
        True,
        "realtime: a target or grasp accepted between ticks is answered at once, by recomputing the last tick"
        " (when that ends before the next tick) or else by running the next tick early (at most once a tick)",
    )
    cpu_affinity: list = _opt(
        [],
        "CPUs the control thread runs on (empty: any); a core of its own steadies its timing (Linux)",
        items=int,
    )


@dataclass
class ZenohSection:
    """``[zenoh]``: the session (defaults: embedded peer on loopback, no scouting)."""

    mode: str = _opt("peer", "session mode", choices=("peer", "client", "router"))
    listen: list = _opt(["tcp/127.0.0.1:7447"], "listen endpoints")
    connect: list = _opt([], "connect endpoints (for example a router: tcp/host:7447)")
    multicast_scouting: bool = _opt(False, "multicast scouting")
    gossip_scouting: bool = _opt(False, "gossip scouting")
    config_file: str = _opt("", "a zenoh JSON5 config (auth, access control, TLS); the keys above override it")
    tls_root_ca: str = _opt("", "CA certificate (PEM) that tls/ endpoints are verified against")
    tls_certificate: str = _opt("", "certificate (PEM) this session presents on its tls/ listen endpoints")
    tls_private_key: str = _opt("", "private key (PEM) of tls_certificate")
    tls_enable_mtls: bool = _opt(
        False,
        "mutual TLS: a listener asks every client for a certificate signed by tls_root_ca; a client presents its own",
    )
    tls_client_certificate: str = _opt("", "mutual TLS: the certificate (PEM) this session presents when it connects")
    tls_client_private_key: str = _opt("", "mutual TLS: the private key (PEM) of tls_client_certificate")

    def check_tls(self) -> None:
        """Refuse by name the TLS settings zenoh would refuse obscurely, or only at the first connection.

        Raises:
            ConfigError: a certificate without its key (or the reverse), a tls/ listen
                endpoint without them, or a file that does not exist.
        """
        if bool(self.tls_certificate) != bool(self.tls_private_key):
            raise ConfigError("[zenoh] tls_certificate and tls_private_key go together: set both or neither")
        if bool(self.tls_client_certificate) != bool(self.tls_client_private_key):
            raise ConfigError(
                "[zenoh] tls_client_certificate and tls_client_private_key go together: set both or neither"
            )
        if self.tls_enable_mtls and not self.tls_root_ca:
            raise ConfigError(
                "[zenoh] tls_enable_mtls = true needs tls_root_ca: the CA the certificates are checked against"
            )
        if self.tls_enable_mtls and self.connect and not self.tls_client_certificate:
            raise ConfigError(
                "[zenoh] tls_enable_mtls = true with connect endpoints needs tls_client_certificate and"
                " tls_client_private_key (docker/tls/make-client-cert.sh makes them)"
            )
        if self.mode != "client" and any(e.startswith("tls/") for e in self.listen) and not self.tls_certificate:
            raise ConfigError(
                f"[zenoh] listen = {self.listen}: a tls/ endpoint needs tls_certificate and tls_private_key"
            )
        for key, holds in (
            ("tls_root_ca", "CA certificate"),
            ("tls_certificate", "certificate"),
            ("tls_private_key", "private key"),
            ("tls_client_certificate", "certificate"),
            ("tls_client_private_key", "private key"),
        ):
            if getattr(self, key):
                _check_pem(key, getattr(self, key), holds)
        for cert, key in (("tls_certificate", "tls_private_key"), ("tls_client_certificate", "tls_client_private_key")):
            if getattr(self, cert) and getattr(self, key):
                _check_key_matches(getattr(self, cert), getattr(self, key), cert, key)
        if self.tls_root_ca:
            _check_is_ca(self.tls_root_ca)


def _pem_labels(path: Path) -> list[str]:
    """The labels of a PEM file's blocks (``CERTIFICATE``, ``PRIVATE KEY``, ...), in order."""
    text = path.read_bytes().decode("ascii", errors="replace")
    return re.findall(r"-----BEGIN ([A-Z0-9 ]+)-----", text)


def _check_pem(key: str, path: str, holds: str) -> None:
    """Refuse a TLS file that is missing, a directory, not PEM, or not what ``key`` needs."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"[zenoh] {key} = {path!r}: a directory, not a {holds} file (PEM)")
    if not p.is_file():
        raise ConfigError(f"[zenoh] {key} = {path!r}: no such file")
    labels = _pem_labels(p)
    if not labels:
        raise ConfigError(f"[zenoh] {key} = {path!r}: not a PEM file (no -----BEGIN ...----- block); a {holds} is")
    keys = [label for label in labels if label.endswith("PRIVATE KEY")]
    certs = [label for label in labels if label == "CERTIFICATE"]
    if holds == "private key" and not keys:
        swapped = " (the certificate and its key swapped?)" if certs else ""
        raise ConfigError(f"[zenoh] {key} = {path!r}: holds {', '.join(labels)}, not a private key{swapped}")
    if holds != "private key" and not certs:
        what = "a private key" if keys else ", ".join(labels)
        swapped = " (the certificate and its key swapped?)" if keys and key != "tls_root_ca" else ""
        raise ConfigError(f"[zenoh] {key} = {path!r}: holds {what}, not a {holds}{swapped}")
    if key == "tls_root_ca" and keys:
        raise ConfigError(
            f"[zenoh] {key} = {path!r}: holds a private key besides the certificate: a CA file for clients holds"
            " certificates only (keep the CA's key apart)"
        )


def _openssl(*args: str) -> str | None:
    """What ``openssl`` prints for ``args``, or None when it is not installed or fails."""
    import shutil
    import subprocess

    exe = shutil.which("openssl")
    if exe is None:
        return None
    r = subprocess.run([exe, *args], capture_output=True, text=True, timeout=10)
    return r.stdout if r.returncode == 0 else None


def _check_key_matches(certificate: str, private_key: str, cert_key: str, key_key: str) -> None:
    """Refuse a private key that is not the certificate's (checked with openssl where it is installed)."""
    cert_pub = _openssl("x509", "-in", certificate, "-noout", "-pubkey")
    key_pub = _openssl("pkey", "-in", private_key, "-pubout")
    if cert_pub is None or key_pub is None:
        return  # no openssl here, or a file it cannot read: zenoh judges at start
    if cert_pub.strip() != key_pub.strip():
        raise ConfigError(
            f"[zenoh] {key_key} = {private_key!r} is not the key of {cert_key} = {certificate!r}"
            " (their public keys differ)"
        )


def _check_is_ca(root_ca: str) -> None:
    """Refuse a root CA file whose first certificate may not sign others (checked with openssl)."""
    text = _openssl("x509", "-in", root_ca, "-noout", "-ext", "basicConstraints")
    if text is not None and "CA:TRUE" not in text:
        raise ConfigError(
            f"[zenoh] tls_root_ca = {root_ca!r}: a certificate that is not a CA (no basicConstraints CA:TRUE):"
            " give the CA that signed the router's certificate"
        )


@dataclass
class SimSection:
    """``[sim]``: the PyBullet simulation client."""

    gui: bool = _opt(False, "PyBullet GUI instead of DIRECT (headless)")
    clock: str = _opt("lockstep", "lockstep with the service, or realtime", choices=("lockstep", "realtime"))
    substeps: int = _opt(6, "physics steps per control tick near objects (grasps need 6 at 100 Hz)", range=(1, 100))
    free_substeps: int = _opt(
        3, "physics steps per tick while no object is within contact_margin_m of the robot", range=(1, 100)
    )
    contact_margin_m: float = _opt(
        0.10, "robot-object distance below which a tick takes the full substeps [m]", range=(0.0, 1.0)
    )
    solver_iterations: int = _opt(50, "PyBullet constraint-solver iterations per physics step", range=(1, 1000))
    self_collision: bool = _opt(
        True,
        "the driven arm's links collide with the rest of the robot (the trunk, the head, the other arm), and its hand"
        " with its upper arm; pairs that touch at the home posture are left out (docs/safety.md)",
    )
    weld_idle_joints: bool = _opt(
        True,
        "weld the joints the service never moves (the other arm and hand, the neck) at the nominal posture"
        " in the physics: the same contacts, fewer joints to step",
    )
    arm_force_nm: float = _opt(40.0, "max motor torque of arm, torso and neck joints [N m]", range=(0.1, 1000.0))
    finger_force_nm: float = _opt(3.0, "max motor torque of finger joints [N m]", range=(0.01, 100.0))
    position_gain: float = _opt(1.0, "PyBullet position gain", range=(0.001, 10.0))
    finger_armature_kgm2: float = _opt(
        1e-5, "minimum rotational inertia of each finger link (stands in for motor armature) [kg m^2]", range=(0.0, 1.0)
    )
    velocity_gain: float = _opt(1.0, "PyBullet velocity gain", range=(0.0, 10.0))
    feed_forward: str = _opt(
        "command",
        "the joint velocity fed forward with each command: command (from the command before to this one) or"
        " measured (from the measured joints to this command: the joint reaches it in one period; a master closed"
        " on the measured hand makes the command one step ahead of the measured joints already)",
        choices=("command", "measured"),
    )
    command_timeout_s: float = _opt(
        2.0, "lockstep: give up waiting for a command after this [s] (wall clock)", range=(0.01, 600.0)
    )


@dataclass
class IKSection:
    """``[ik]``: the IK and the weights of the whole-body IK."""

    solver: str = _opt(
        "placo",
        "placo: the torso-inclusive QP (the profile's constraints, velocity limits); dls: damped least squares"
        " on Pinocchio (the baseline of cds bench ik)",
        choices=("placo", "dls"),
    )
    position_weight: float = _opt(1000.0, "hand position task weight", range=(0.0, 1e6))
    orientation_weight: float = _opt(0.1, "hand orientation task weight (soft)", range=(0.0, 1e6))
    posture_weight: float = _opt(1e-5, "posture regularisation weight", range=(0.0, 1e6))
    avoid: bool = _opt(
        True,
        "keep the reaching arm out of the rest of the body and the table (the profile's [body] capsules and"
        " scene table, as hard constraints of the QP; docs/safety.md); the dls solver does not",
    )
    body_margin_m: float = _opt(
        0.01, "gap kept between the reaching arm's parts and the rest of the body [m]", range=(0.0, 0.1)
    )
    table_margin_m: float = _opt(
        0.01,
        "gap kept between the reaching arm's parts and the table top (with service.scene_table) [m]",
        range=(0.0, 0.1),
    )


@dataclass
class Ros2Section:
    """``[ros2]``: ROS 2 topics over Zenoh, as rmw_zenoh speaks them (``docs/ros2.md``)."""

    enabled: bool = _opt(False, "also publish and subscribe the ROS 2 topics (needs the ros2 extra: rosbags)")
    domain_id: int = _opt(0, "ROS_DOMAIN_ID of the ROS 2 graph", range=(0, 232))
    namespace: str = _opt("", "the topics' namespace (empty: /<robot_id>)")
    clock: str = _opt(
        "auto",
        "publish the robot's clock on /clock (ROS nodes then run with use_sim_time): auto = in lockstep,"
        " where the simulation's clock drives the service",
        choices=("auto", "on", "off"),
    )

    def check(self) -> None:
        """Refuse a namespace ROS 2 would refuse (ConfigError naming it)."""
        chunk = r"[A-Za-z_][A-Za-z0-9_]*"
        if self.namespace and not re.fullmatch(rf"/?{chunk}(/{chunk})*/?", self.namespace):
            raise ConfigError(
                f"[ros2] namespace = {self.namespace!r}: ROS 2 names are /-separated tokens of letters,"
                " digits and underscores, each starting with a letter or underscore"
            )


@dataclass
class RobotSection:
    """``[robot]``: the robot, as one profile (``docs/robots.md``)."""

    profile: str = _opt("icub", "robot profile: a shipped name (cds robot --list) or a profile file's path")


@dataclass
class LoggingSection:
    """``[logging]``."""

    level: str = _opt("INFO", "log level", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


_SECTIONS = {
    "robot": RobotSection,
    "service": ServiceSection,
    "zenoh": ZenohSection,
    "sim": SimSection,
    "ik": IKSection,
    "ros2": Ros2Section,
    "logging": LoggingSection,
}


@dataclass
class Config:
    """Every option of the service and the simulation client."""

    robot: RobotSection = field(default_factory=RobotSection)
    service: ServiceSection = field(default_factory=ServiceSection)
    zenoh: ZenohSection = field(default_factory=ZenohSection)
    sim: SimSection = field(default_factory=SimSection)
    ik: IKSection = field(default_factory=IKSection)
    ros2: Ros2Section = field(default_factory=Ros2Section)
    logging: LoggingSection = field(default_factory=LoggingSection)

    def to_dict(self) -> dict:
        """Plain nested dict (for the config query and for writing TOML)."""
        return dataclasses.asdict(self)

    def set(self, dotted: str, value: Any) -> None:
        """Set ``section.key`` with validation (values from TOML, environment or flags)."""
        section, _, key = dotted.partition(".")
        if section not in _SECTIONS:
            raise ConfigError(f"unknown section [{section}]{_did_you_mean(section, _SECTIONS, 'sections')}")
        sec = getattr(self, section)
        fields = {f.name: f for f in dataclasses.fields(sec)}
        if key not in fields:
            raise ConfigError(f"unknown key {key!r} in [{section}]{_did_you_mean(key, fields, 'keys')}")
        setattr(sec, key, _validate(f"[{section}] {key}", fields[key], value))


def _did_you_mean(name: str, known, what: str) -> str:
    """``: did you mean 'x'?`` for the nearest of ``known``, else the list of them."""
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.75)
    return f": did you mean {close[0]!r}?" if close else f"; {what}: {list(known)}"


def _default_of(f: dataclasses.Field) -> Any:
    """A field's default value (from its default or its default factory)."""
    if f.default is not dataclasses.MISSING:
        return f.default
    factory: Any = f.default_factory
    return factory()


def _validate(name: str, f: dataclasses.Field, value: Any):
    meta = f.metadata
    default = _default_of(f)
    kind = type(default)
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name} = {value!r}: must be true or false")
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{name} = {value!r}: must be a finite number")
        value = float(value)
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} = {value!r}: must be an integer")
    elif kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} = {value!r}: must be a string")
    elif kind is list:
        if not isinstance(value, list):
            raise ConfigError(f"{name} = {value!r}: must be a list")
        if meta["length"] is not None:
            lengths = meta["length"] if isinstance(meta["length"], tuple) else (meta["length"],)
            if len(value) not in lengths or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in value
            ):
                n = " or ".join(str(k) for k in lengths)
                raise ConfigError(f"{name} = {value!r}: must be a list of {n} finite numbers")
            value = [float(x) for x in value]
            if meta["items"] is float and any(x <= 0 for x in value):
                raise ConfigError(f"{name} = {value!r}: every number must be > 0")
        elif meta["items"] is int:
            if not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in value):
                raise ConfigError(f"{name} = {value!r}: must be a list of integers >= 0")
        elif not all(isinstance(x, str) for x in value):
            raise ConfigError(f"{name} = {value!r}: must be a list of strings")
    if meta["range"] is not None:
        lo, hi = meta["range"]
        if not (lo <= value <= hi):
            raise ConfigError(f"{name} = {value!r}: must be in [{lo:g}, {hi:g}]")
    if meta["choices"] is not None and value not in meta["choices"]:
        raise ConfigError(f"{name} = {value!r}: must be one of {list(meta['choices'])}")
    return value


def _parse_env(raw: str, f: dataclasses.Field):
    default = _default_of(f)
    if isinstance(default, str):
        return raw
    try:
        value = tomllib.loads(f"x = {raw}")["x"]
        return [value] if isinstance(default, list) and not isinstance(value, list) else value
    except tomllib.TOMLDecodeError:
        if isinstance(default, list):
            parts = [s.strip() for s in raw.split(",") if s.strip()]
            if f.metadata["items"] is int:
                return [int(s) if s.isdigit() else s for s in parts]
            return parts
        return raw


#: Where the shipped robot profiles are (package data of :mod:`cds_service.kinematics`, which reads them).
_PROFILES = Path(__file__).resolve().parent / "kinematics" / "profiles"


def profile_config(profile: str) -> dict[str, Any]:
    """The ``[config]`` table of a robot profile (a shipped name or a file): ``"section.key" = value`` defaults.

    Raises:
        ConfigError: the profile cannot be read (naming it), or a key of the table is not ``section.key``.
    """
    path = _PROFILES / f"{profile}.toml" if (_PROFILES / f"{profile}.toml").is_file() else Path(profile)
    try:
        table = tomllib.loads(path.read_text()).get("config", {})
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"[robot] profile = {profile!r}: cannot read {path}: {exc}") from None
    if not isinstance(table, dict):
        raise ConfigError(f'{path}: config: must be a table of "section.key" = value')
    for dotted in table:
        section, _, key = dotted.partition(".")
        if section not in _SECTIONS or section == "robot" or not key:
            raise ConfigError(
                f'{path}: config.{dotted}: not a "section.key" of {[s for s in _SECTIONS if s != "robot"]}'
            )
    return table


def _read_toml(path: str | Path) -> dict:
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None


def _chosen_profile(data: dict, env, overrides: dict) -> str:
    """The robot profile the file, the environment and the overrides choose (later ones win)."""
    profile = RobotSection().profile
    robot = data.get("robot")
    if isinstance(robot, dict) and isinstance(robot.get("profile"), str):
        profile = robot["profile"]
    profile = env.get("CDS_ROBOT_PROFILE", profile)
    value = overrides.get("robot.profile")
    return value if isinstance(value, str) and value else profile


def _set_all(config: Config, path, data: dict) -> None:
    """Set every key of the file's ``data``; every problem found, in one error (one problem: its own message)."""
    problems = []
    for section, values in data.items():
        if not isinstance(values, dict):
            problems.append(f"{path}: top-level {section!r} must be a [section]; sections: {list(_SECTIONS)}")
            continue
        for key, value in values.items():
            try:
                config.set(f"{section}.{key}", value)
            except ConfigError as exc:
                problems.append(str(exc))
    if len(problems) == 1:
        raise ConfigError(problems[0])
    if problems:
        raise ConfigError(f"{path}: {len(problems)} problems:\n  " + "\n  ".join(problems))


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None, environ=None) -> Config:
    """Defaults, the robot profile's ``[config]``, the TOML file, ``CDS_<SECTION>_<KEY>`` variables, then ``overrides``.

    ``overrides`` maps "section.key" to a value (None: not given).

    Raises:
        ConfigError: an unreadable file, an unknown section or key, or a value out of range.
    """
    config = Config()
    data = _read_toml(path) if path is not None else {}
    env = os.environ if environ is None else environ
    for dotted, value in profile_config(_chosen_profile(data, env, overrides or {})).items():
        config.set(dotted, value)
    if path is not None:
        _set_all(config, path, data)
    for section, cls in _SECTIONS.items():
        for f in dataclasses.fields(cls):
            var = f"CDS_{section.upper()}_{f.name.upper()}"
            if var in env:
                try:
                    config.set(f"{section}.{f.name}", _parse_env(env[var], f))
                except ConfigError as exc:
                    raise ConfigError(f"{var}: {exc}") from None
    for dotted, value in (overrides or {}).items():
        if value is not None:
            config.set(dotted, value)
    config.zenoh.check_tls()
    config.ros2.check()
    svc = config.service
    if any(lo >= hi for lo, hi in zip(svc.workspace_min, svc.workspace_max, strict=True)):
        raise ConfigError(
            f"[service] workspace_min {svc.workspace_min} must be below workspace_max {svc.workspace_max}"
        )
    return config


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def defaults_toml() -> str:
    """Every option with its default and meaning, as a commented TOML file."""
    lines = ["# cds_service configuration: every option, its default and meaning.", ""]
    for section, cls in _SECTIONS.items():
        lines.append(f"[{section}]")
        for f in dataclasses.fields(cls):
            meta = f.metadata
            default = _default_of(f)
            extra = ""
            if meta["range"] is not None:
                extra = f" (range {meta['range'][0]:g}..{meta['range'][1]:g})"
            if meta["choices"] is not None:
                extra = f" (one of {', '.join(meta['choices'])})"
            lines.append(f"# {meta['doc']}{extra}")
            lines.append(f"{f.name} = {_toml_value(default)}")
        lines.append("")
    return "\n".join(lines)
