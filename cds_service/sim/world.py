"""The PyBullet world: the profile's robot, its table and graspable objects (no transport here).

The robot and the scene's placement come from the robot profile
(:mod:`~cds_service.kinematics.profile`). Joint commands are applied with position
control (per-joint force limits and gains from ``[sim]``). A control tick takes
``substeps`` physics steps when an object is within ``contact_margin_m`` of the robot
(grasp contacts need them) and ``free_substeps`` otherwise (free motion: nothing to
touch). The finger joints of each hand are driven through the profile's hand map: a
command is projected onto the motor space and back, so the simulated hand can only take
postures its motors can make (the iCub's 9 motors for 20 joints). Bad commands
(wrong length, NaN/inf, outside the position limits) are refused with a reason
and the robot holds its last accepted command.
"""

from __future__ import annotations

import ctypes
import math
import os
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._numeric import all_finite
from ..config import SimSection
from ..errors import ProtocolError
from ..kinematics.profile import ArmProfile, RobotProfile, load_profile
from ..kinematics.robot_model import RobotDescription, load_description, resolved_urdf_file, welded_urdf_text
from .interception import GRAVITY_M_S2


@contextmanager
def _silenced(fd: int = 1):
    """Silence the C library's stream ``fd`` (stdout: PyBullet prints every link it merges there)."""
    (sys.stdout if fd == 1 else sys.stderr).flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), fd)
        yield
    finally:
        _libc_flush()  # what the C library buffered goes to /dev/null, not to the restored stream later
        os.dup2(saved, fd)
        os.close(saved)


def _libc_flush() -> None:
    """Flush the C library's stdio buffers (its stdout is block-buffered when not a terminal)."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - a platform without a C library to flush
        pass


try:
    with _silenced(2):  # its build time, printed to stderr when it is imported
        import pybullet as pb
except ImportError as exc:  # pragma: no cover - depends on the installed extras
    raise ImportError("the simulation needs pybullet: pip install 'cds_service[robot]'") from exc

__all__ = ["ObjectSpec", "OBJECTS", "SimWorld"]


@dataclass(frozen=True)
class ObjectSpec:
    """A graspable object: ``size`` is its width across the grasp [m] (diameter or side).

    ``soft`` gives a deformable object's contact (stiffness [N/m], damping [N s/m]);
    None is Bullet's rigid contact. ``rolling_friction`` is Bullet's rolling friction
    coefficient [m]: a ball of radius r rolls down a slope steeper than atan(coefficient / r).
    """

    name: str
    shape: str  # "cylinder" (axis along world y), "box" or "sphere"
    size: float
    length: float
    mass: float
    rgba: tuple
    soft: tuple[float, float] | None = None
    rolling_friction: float = 0.0005


OBJECTS = {
    "cylinder": ObjectSpec("cylinder", "cylinder", 0.03, 0.14, 0.08, (0.85, 0.35, 0.2, 1.0)),
    "cube": ObjectSpec("cube", "box", 0.022, 0.022, 0.02, (0.2, 0.5, 0.9, 1.0)),
    # A foam ball (a 30 g ball arriving at 5 m/s stops within about a centimetre), which rolls
    # down slopes of more than about 6 deg (Bullet's rigid ball bounced off the palm at 5 m/s).
    "ball": ObjectSpec("ball", "sphere", 0.04, 0.04, 0.03, (0.3, 0.75, 0.3, 1.0), (5000.0, 30.0), 0.002),
}


class SimWorld:
    """Robot, table and objects in one PyBullet client.

    Args:
        settings: The ``[sim]`` section (GUI, substeps, forces, gains).
        dt: Control period [s]; physics runs at dt / substeps (dt / free_substeps away from objects).
        profile: The robot profile (a shipped name, a path or a loaded one; default: the iCub).
        side: The arm the service drives (its name in the profile; "": the first); with
            ``weld_idle_joints`` every joint but that arm's IK joints and its hand's is welded at
            the home posture (its state reads the home posture, commands to it are checked and
            then have no effect). None simulates every joint.
    """

    def __init__(
        self,
        settings: SimSection | None = None,
        dt: float = 0.01,
        profile: str | Path | RobotProfile | None = None,
        side: str | None = "",
    ):
        self.settings = SimSection() if settings is None else settings
        self.dt = dt
        self.client = pb.connect(pb.GUI if self.settings.gui else pb.DIRECT)
        c = self.client
        pb.setGravity(0, 0, -GRAVITY_M_S2, physicsClientId=c)  # the real one: nothing in the scene is slowed
        pb.setTimeStep(dt / self.settings.substeps, physicsClientId=c)
        self._substeps_now = self.settings.substeps
        pb.setPhysicsEngineParameter(numSolverIterations=self.settings.solver_iterations, physicsClientId=c)
        self.profile = load_profile(profile)
        #: The arm the service drives (the profile's first when ``side`` is None: every joint is simulated).
        self.arm: ArmProfile = self.profile.arm(side)
        self.scene = self.profile.scene
        self.description: RobotDescription = load_description(self.profile)
        names = self.description.joint_names
        nominal = self.description.home()
        welded = {}
        if self.settings.weld_idle_joints and side is not None:
            moved = {*self.arm.joints, *self.arm.hand.joints}
            welded = {n: float(nominal[i]) for i, n in enumerate(names) if n not in moved}
        text = welded_urdf_text(welded, self.profile) if welded else None
        file = resolved_urdf_file(self.profile, text=text)
        self.robot, self._frames = _load_merged(file, c, _SELF_COLLISION if self.settings.self_collision else 0)
        by_name, self.links = {}, {}
        for j in range(pb.getNumJoints(self.robot, physicsClientId=c)):
            info = pb.getJointInfo(self.robot, j, physicsClientId=c)
            by_name[info[1].decode()] = j
            self.links[info[12].decode()] = j
        base = pb.getBodyInfo(self.robot, physicsClientId=c)[0].decode()
        self._link_names = {-1: base} | {j: name for name, j in self.links.items()}
        #: Which joints of the description the physics moves (the others are welded at ``nominal``).
        self.moving = np.array([n not in welded for n in names])
        self._welded_q = nominal
        self.joint_ids = [by_name[n] for n, m in zip(names, self.moving, strict=True) if m]
        self._hands = [(arm.hand, self.description.index(arm.hand.joints)) for arm in self.profile.arms.values()]
        finger = np.zeros(self.description.n_joints, dtype=bool)
        for _, idx in self._hands:
            finger[idx] = True
        self.forces = np.where(finger, self.settings.finger_force_nm, self.settings.arm_force_nm)[self.moving]
        self._dress_links()
        self._table()
        self.stands: list[int] = []
        self.objects: dict[str, int] = {}
        for spec in OBJECTS.values():
            self.objects[spec.name] = self._object(spec)
        self.command = nominal.copy()
        self.reset_robot(self.command)
        #: The robot's link pairs that collide with each other (link names; empty: self-collision off).
        self.self_pairs: list[tuple[str, str]] = self._self_collision() if self.settings.self_collision else []
        #: Whether the physics has been stepped since the world was built.
        self.stepped = False
        self._sides: tuple[frozenset[str], frozenset[str]] | None = None

    # -- building ------------------------------------------------------------------------------------
    def _self_collision(self, touching_m: float = 0.005) -> list[tuple[str, str]]:
        """Leave only the driven arm's links against the rest of the robot to collide; returns those pairs.

        The arm's links are those its joints and its hand's move, but the joints it shares with
        another arm (a torso). A pair closer than ``touching_m``
        at the home posture (where the robot stands, so they meet by construction: a shoulder in
        the chest) is left out, as is every pair of the rest. Within the arm only the hand (its
        palm, the held link, and its fingers) collides, and only with the links more than
        :data:`_WRIST_LINKS` up its chain from the palm (the upper arm, the shoulder): a grasp
        closes fingers on each other, and the wrist's and the forearm's links meet the palm at
        its joints. MoveIt leaves out its 'Default' and 'Adjacent' pairs the same way.
        """
        c, r = self.client, self.robot
        shared = {n for a in self.profile.arms.values() if a is not self.arm for n in a.joints}
        moved = (set(self.arm.joints) | set(self.arm.hand.joints)) - shared
        arm_links: set[int] = set()
        rest = {-1}
        infos = [pb.getJointInfo(r, j, physicsClientId=c) for j in range(pb.getNumJoints(r, physicsClientId=c))]
        for j, info in enumerate(infos):
            (arm_links if info[1].decode() in moved else rest).add(j)
        palm = self._frames[self.arm.held_link][0] if self.arm.held_link in self._frames else None
        hand = {j for j, info in enumerate(infos) if info[1].decode() in self.arm.hand.joints}
        far = set()  # the arm's links the hand may meet: more than _WRIST_LINKS above the palm
        if palm is not None and palm in arm_links:
            hand.add(palm)
            up, steps = infos[palm][16], 0
            while up >= 0:
                steps += 1
                if steps > _WRIST_LINKS and up in arm_links:
                    far.add(up)
                up = infos[up][16]
        links = sorted(arm_links | rest)
        kept = []
        for k, i in enumerate(links):
            for j in links[k + 1 :]:
                across = (i in arm_links) != (j in arm_links)
                within = (i in hand and j in far) or (j in hand and i in far)
                keep = (across or within) and not self._touching(i, j, touching_m)
                pb.setCollisionFilterPair(r, r, i, j, int(keep), physicsClientId=c)
                if keep:
                    kept.append((self._link_names[i], self._link_names[j]))
        return kept

    def _touching(self, i: int, j: int, within: float) -> bool:
        return bool(pb.getClosestPoints(self.robot, self.robot, within, i, j, physicsClientId=self.client))

    def _dress_links(self) -> None:
        """The links' colours, and the hands' friction and finger armature."""
        c = self.client
        for j in range(-1, pb.getNumJoints(self.robot, physicsClientId=c)):
            pb.changeVisualShape(self.robot, j, rgbaColor=(0.78, 0.78, 0.8, 1.0), physicsClientId=c)
        armature = self.settings.finger_armature_kgm2
        finger_joints = {j for arm in self.profile.arms.values() for j in arm.hand.joints}
        infos = [
            pb.getJointInfo(self.robot, j, physicsClientId=c)
            for j in range(pb.getNumJoints(self.robot, physicsClientId=c))
        ]
        fingers = {info[12].decode() for info in infos if info[1].decode() in finger_joints}  # their child links
        palms = {arm.held_link for arm in self.profile.arms.values()}
        for name, j in self.links.items():
            if armature > 0 and name in fingers:
                # PyBullet has no joint armature. A phalanx of a few grams has ~1e-7 kg m^2 of
                # inertia, and at full motor torque it chatters (measured up to 100 rad/s on idle
                # fingers) and throws held objects out; the geared, tendon-driven iCub finger
                # has far more inertia at the joint than its link. A floor on the link inertia
                # stands in for it.
                inertia = pb.getDynamicsInfo(self.robot, j, physicsClientId=c)[2]
                pb.changeDynamics(
                    self.robot, j, localInertiaDiagonal=[max(v, armature) for v in inertia], physicsClientId=c
                )
            if name in fingers or name in palms:
                pb.changeDynamics(self.robot, j, lateralFriction=2.0, spinningFriction=0.005, physicsClientId=c)
                pb.changeVisualShape(self.robot, j, rgbaColor=(0.93, 0.8, 0.65, 1.0), physicsClientId=c)

    def _table(self) -> None:
        c, scene = self.client, self.scene
        half = scene.table_half
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=(0.55, 0.42, 0.3, 1.0), physicsClientId=c)
        centre = (*scene.table_centre, scene.table_top_z - half[2])
        self.table = pb.createMultiBody(0, col, vis, centre, physicsClientId=c)
        pb.changeDynamics(self.table, -1, lateralFriction=0.6, physicsClientId=c)
        # The floor: an object that leaves the table comes to rest there, in the camera's view,
        # instead of falling for as long as the trial lasts. The robot does not touch it.
        half = (5.0, 5.0, 0.01)
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=(0.75, 0.75, 0.72, 1.0), physicsClientId=c)
        self.floor = pb.createMultiBody(0, col, vis, (0.0, 0.0, scene.floor_z - half[2]), physicsClientId=c)
        pb.changeDynamics(self.floor, -1, lateralFriction=0.8, rollingFriction=0.01, physicsClientId=c)
        for j in range(-1, pb.getNumJoints(self.robot, physicsClientId=c)):
            pb.setCollisionFilterPair(self.robot, self.floor, j, -1, 0, physicsClientId=c)

    def _object(self, spec: ObjectSpec) -> int:
        c = self.client
        if spec.shape == "cylinder":
            col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=spec.size / 2, height=spec.length, physicsClientId=c)
            vis = pb.createVisualShape(
                pb.GEOM_CYLINDER, radius=spec.size / 2, length=spec.length, rgbaColor=spec.rgba, physicsClientId=c
            )
        elif spec.shape == "box":
            half = [spec.size / 2] * 3
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=spec.rgba, physicsClientId=c)
        else:
            col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=spec.size / 2, physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=spec.size / 2, rgbaColor=spec.rgba, physicsClientId=c)
        body = pb.createMultiBody(spec.mass, col, vis, (0.0, -2.0, 0.5), physicsClientId=c)  # parked off the table
        pb.changeDynamics(
            body,
            -1,
            lateralFriction=1.2,
            spinningFriction=0.002,
            rollingFriction=spec.rolling_friction,
            restitution=0.0,
            physicsClientId=c,
        )
        if spec.soft is not None:
            stiffness, damping = spec.soft
            pb.changeDynamics(body, -1, contactStiffness=stiffness, contactDamping=damping, physicsClientId=c)
        return body

    def set_stands(self, name: str, centre) -> None:
        """Put the stand(s) for object ``name`` under ``centre`` (top at ``centre`` minus half the object).

        A cylinder rests across two posts at its ends (the fingers wrap it between them);
        other objects sit on one thin post. Stands collide with objects only, not with the
        robot (a simulation fixture: the object rests on it, the fingers pass through).
        """
        for body in self.stands:
            pb.removeBody(body, physicsClientId=self.client)
        self.stands = []
        spec = OBJECTS[name]
        top = float(centre[2]) - spec.size / 2
        table_top = self.scene.table_top_z
        height = top - table_top
        if height <= 0.002:
            return
        if spec.shape == "cylinder":
            offsets, half_xy = [(0.0, -spec.length / 2 + 0.01), (0.0, spec.length / 2 - 0.01)], (0.03, 0.008)
        else:
            offsets, half_xy = [(0.0, 0.0)], (0.025, 0.025)
        half = (half_xy[0], half_xy[1], height / 2)
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=self.client)
        vis = pb.createVisualShape(
            pb.GEOM_BOX, halfExtents=half, rgbaColor=(0.4, 0.4, 0.45, 1.0), physicsClientId=self.client
        )
        for dx, dy in offsets:
            pos = (float(centre[0]) + dx, float(centre[1]) + dy, table_top + height / 2)
            body = pb.createMultiBody(0, col, vis, pos, physicsClientId=self.client)
            pb.changeDynamics(body, -1, lateralFriction=0.6, physicsClientId=self.client)
            # A fixture for the object only: the robot's links pass through it, so a stand that
            # moves with a jumping object can never hit the hand.
            for link in range(-1, pb.getNumJoints(self.robot, physicsClientId=self.client)):
                pb.setCollisionFilterPair(self.robot, body, link, -1, 0, physicsClientId=self.client)
            self.stands.append(body)

    # -- state ---------------------------------------------------------------------------------------
    def reset_robot(self, q) -> None:
        """Teleport the robot to joint positions ``q`` [rad] (canonical order), at rest, commanded there."""
        q = self.description.clip(np.asarray(q, dtype=float))
        q[~self.moving] = self._welded_q[~self.moving]
        for j, v in zip(self.joint_ids, q[self.moving], strict=True):
            pb.resetJointState(self.robot, j, float(v), 0.0, physicsClientId=self.client)
        self.command = q.copy()
        self.command_velocity = np.zeros_like(q)

    def place(self, name: str, position, upright_cylinder: bool = False) -> None:
        """Put object ``name`` at ``position`` [m], at rest (cylinders lie along world y)."""
        quat = (0.0, 0.0, 0.0, 1.0)
        if OBJECTS[name].shape == "cylinder" and not upright_cylinder:
            quat = pb.getQuaternionFromEuler((math.pi / 2, 0.0, 0.0))
        pb.resetBasePositionAndOrientation(
            self.objects[name], list(map(float, position)), quat, physicsClientId=self.client
        )
        pb.resetBaseVelocity(self.objects[name], (0, 0, 0), (0, 0, 0), physicsClientId=self.client)

    def throw(self, name: str, velocity) -> None:
        """Set object ``name`` moving at ``velocity`` [m/s] from where it is (then only gravity and contacts act)."""
        v = np.asarray(velocity, dtype=float).reshape(3)
        if not all_finite(v):
            raise ProtocolError(f"throw velocity holds NaN or inf: {v.tolist()}")
        pb.resetBaseVelocity(self.objects[name], v.tolist(), (0, 0, 0), physicsClientId=self.client)

    def park(self, name: str) -> None:
        """Move object ``name`` off the table, at rest."""
        k = list(self.objects).index(name)
        self.place(name, (0.5, -1.0 - 0.3 * k, 0.5))

    def park_all(self) -> None:
        """Move every object off the table."""
        for name in self.objects:
            self.park(name)

    def object_position(self, name: str) -> np.ndarray:
        """Position [m] of an object's centre."""
        return np.array(pb.getBasePositionAndOrientation(self.objects[name], physicsClientId=self.client)[0])

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured positions [rad] and velocities [rad/s], canonical order."""
        states = pb.getJointStates(self.robot, self.joint_ids, physicsClientId=self.client)
        q, v = self._welded_q.copy(), np.zeros(self.description.n_joints)
        q[self.moving] = [s[0] for s in states]
        v[self.moving] = [s[1] for s in states]
        return q, v

    def link_pose(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """World position [m] and rotation matrix of a link frame of the URDF (merged ones included)."""
        if link not in self._frames:
            raise KeyError(f"unknown link {link!r}")
        j, offset, turn = self._frames[link]
        c = self.client
        if j == -1:
            pos, orn = pb.getBasePositionAndOrientation(self.robot, physicsClientId=c)
        else:
            pos, orn = pb.getLinkState(self.robot, j, computeForwardKinematics=True, physicsClientId=c)[4:6]
        if offset is not None:
            pos, orn = pb.multiplyTransforms(pos, orn, offset, turn)
        return np.array(pos), np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)

    def link_position(self, link: str) -> np.ndarray:
        """World position [m] of a link frame (:meth:`link_pose` without the rotation)."""
        return self.link_pose(link)[0]

    def hold(self, link: str, max_force_n: float | None = None) -> int:
        """Fix the robot's ``link`` (merged ones included) where it is, as a hand held in place; returns the constraint.

        The hold exerts at most ``max_force_n`` [N] (default: the arm's ``held_force_n``, more than
        the arm pushes with). :meth:`release` lets it go.
        """
        if link not in self._frames:
            raise KeyError(f"unknown link {link!r}")
        j, offset, turn = self._frames[link]
        c = self.client
        pos, orn = pb.getLinkState(self.robot, j, physicsClientId=c)[4:6]
        in_link = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        if offset is not None:  # a fixed frame merged into link j: hold it at its own pose
            pos, orn = pb.multiplyTransforms(pos, orn, offset, turn)
            in_link = (offset, turn)
        # PyBullet places a constraint's parent frame in the link's centre-of-mass frame, not its
        # URDF frame: a merged link's centre of mass moves (the Panda's hand shifts link 7's by 5 cm).
        com = pb.getDynamicsInfo(self.robot, j, physicsClientId=c)[3:5]
        parent_pos, parent_orn = pb.multiplyTransforms(*pb.invertTransform(*com), *in_link)
        constraint = pb.createConstraint(
            self.robot, j, -1, -1, pb.JOINT_FIXED, (0, 0, 0), parent_pos, pos, parent_orn, orn, physicsClientId=c
        )
        force = self.arm.held_force_n if max_force_n is None else max_force_n  # the profile's, by default
        pb.changeConstraint(constraint, maxForce=force, physicsClientId=c)
        return constraint

    def release(self, constraint: int) -> None:
        """Let go of what :meth:`hold` holds (its constraint)."""
        pb.removeConstraint(constraint, physicsClientId=self.client)

    def contacts(self, a: int, b: int) -> dict[str, float]:
        """The links of body ``b`` that touch body ``a`` now, each with its summed normal force [N]."""
        out: dict[str, float] = {}
        for point in pb.getContactPoints(a, b, physicsClientId=self.client):
            name = self._link_names.get(point[4], str(point[4]))
            out[name] = out.get(name, 0.0) + float(point[9])
        return out

    def nearest_link(self, a: int, b: int, within: float) -> tuple[float, str | None]:
        """How close body ``b``'s nearest link comes to body ``a`` [m] and its name; (inf, None) beyond ``within``.

        The physics' closest points at the bodies' poses now, without a step (negative: they overlap).
        """
        points = pb.getClosestPoints(a, b, distance=float(within), physicsClientId=self.client)
        if not points:
            return math.inf, None
        nearest = min(points, key=lambda point: point[8])
        return float(nearest[8]), self._link_names.get(nearest[4], str(nearest[4]))

    def hand_sides(self) -> tuple[frozenset[str], frozenset[str]]:
        """The driven hand's two sides, by the physics' link names: an object held is touched by both.

        One side is the finger of the aperture's first pinch fingertip (the thumb; a gripper's
        first jaw), every link from that tip up its chain of hand joints; the other is the rest
        of the hand (the palm the finger hangs from, the other fingers). A fingertip on the
        hand's own body (a fixed jaw) is that body, and the other side the moving fingers.
        """
        if self._sides is None:
            c, robot = self.client, self.robot
            infos = [
                pb.getJointInfo(robot, j, physicsClientId=c) for j in range(pb.getNumJoints(robot, physicsClientId=c))
            ]
            parent = {j: info[16] for j, info in enumerate(infos)}
            hand_joints = set(self.arm.hand.joints)
            tip = self._frames[self.arm.aperture.tips[self.arm.aperture.pinch[0]][0]][0]
            chain, j = set(), tip
            while j != -1 and infos[j][1].decode() in hand_joints:
                chain.add(j)
                j = parent[j]
            base = j if chain else tip  # the palm the finger hangs from, or the fixed jaw's body itself

            def under(k: int) -> bool:
                while k != base and k != -1:
                    k = parent[k]
                return k == base

            hand = {k for k in [-1, *parent] if under(k)}
            finger = chain or {tip}
            names = self._link_names
            self._sides = frozenset(names[k] for k in finger), frozenset(names[k] for k in hand - finger)
        return self._sides

    def gripped(self, name: str) -> bool:
        """Whether the hand holds object ``name`` now.

        Held: touched by both sides of the hand (:meth:`hand_sides`), or off the table and its
        stands with the hand alone touching it (a ball caught in the palm).
        """
        body = self.objects[name]
        touching = self.contacts(body, self.robot).keys()
        finger, rest = self.hand_sides()
        if touching & finger and touching & rest:
            return True
        on_hand = bool(touching) and touching <= finger | rest
        return (
            on_hand and not self.in_contact(body, self.table) and not any(self.in_contact(body, s) for s in self.stands)
        )

    def in_contact(self, a: int, b: int, link_a: int | None = None) -> bool:
        """True when bodies ``a`` and ``b`` touch (optionally only link ``link_a`` of ``a``)."""
        kw = {} if link_a is None else {"linkIndexA": link_a}
        return len(pb.getContactPoints(a, b, physicsClientId=self.client, **kw)) > 0

    def resting_height(self, size: float) -> float:
        """The height [m] of the centre of an object ``size`` wide resting on a stand (the scene's)."""
        return self.scene.table_top_z + self.scene.stand_height + size / 2 + 5e-4

    def aperture(self, kind: str) -> float:
        """The driven hand's opening [m] across a grasp of ``kind`` (the profile's measure, on the physics' links)."""
        a = self.arm.aperture
        frame = None if kind == "pinch" else self.link_pose(self.arm.frame("power"))
        return a.measure(kind, self.link_pose, frame)

    # -- commands and stepping -----------------------------------------------------------------------
    def check_command(self, q) -> np.ndarray:
        """The command as an array, or :class:`ProtocolError` naming what is wrong with it."""
        q = np.asarray(q, dtype=float)
        d = self.description
        if q.shape != (d.n_joints,):
            raise ProtocolError(f"command has {q.size} joints, the robot has {d.n_joints}")
        if not all_finite(q):
            raise ProtocolError("command holds NaN or inf")
        bad = np.flatnonzero((q < d.lower - 1e-9) | (q > d.upper + 1e-9))
        if bad.size:
            names = [d.joint_names[i] for i in bad[:3]]
            raise ProtocolError(f"command outside the position limits at {names}")
        return q

    def apply_command(self, q) -> None:
        """Validate, couple the fingers, and set the position targets (raises ProtocolError; then the robot holds)."""
        q = self.check_command(q).copy()
        for hand, idx in self._hands:
            q[idx] = hand.to_joints(hand.to_motors(q[idx]))
        q = self.description.clip(q)
        q[~self.moving] = self._welded_q[~self.moving]  # welded: a command cannot move them
        # Velocity feed-forward for the next period only, bounded by the joint velocity limits: from the
        # command before (the default) or from where the joints are (sim.feed_forward = "measured").
        v = self.description.velocity
        start = self.joint_state()[0] if self.settings.feed_forward == "measured" else self.command
        self.command_velocity = np.clip((q - start) / self.dt, -v, v)
        self.command = q

    def step(self) -> None:
        """One control period: position control towards the command, ``substeps`` (or ``free_substeps``) physics steps."""
        s, c = self.settings, self.client
        pb.setJointMotorControlArray(
            self.robot,
            self.joint_ids,
            pb.POSITION_CONTROL,
            targetPositions=self.command[self.moving].tolist(),
            targetVelocities=self.command_velocity[self.moving].tolist(),
            forces=self.forces.tolist(),
            positionGains=[s.position_gain] * len(self.joint_ids),
            velocityGains=[s.velocity_gain] * len(self.joint_ids),
            physicsClientId=c,
        )
        self.command_velocity = np.zeros_like(self.command)  # consumed: hold still unless commanded again
        n = s.substeps if s.free_substeps >= s.substeps or self._near_contact() else s.free_substeps
        if n != self._substeps_now:
            pb.setTimeStep(self.dt / n, physicsClientId=c)
            self._substeps_now = n
        for _ in range(n):
            pb.stepSimulation(physicsClientId=c)
        self.stepped = True

    def _near_contact(self) -> bool:
        """True when an object is within ``contact_margin_m`` of the robot (or touching it)."""
        margin = self.settings.contact_margin_m
        return any(
            pb.getClosestPoints(self.robot, body, margin, physicsClientId=self.client) for body in self.objects.values()
        )

    def render(self, size=(480, 360), target=None, distance=None, yaw=None, pitch=None) -> np.ndarray:
        """Offscreen RGB image of the scene (tiny renderer, works headless), shape (height, width, 3), uint8.

        The camera's defaults are the profile's (``[scene] camera``): ``target`` [m], ``distance`` [m],
        ``yaw`` and ``pitch`` [deg].
        """
        cam = self.scene.camera
        target = cam["target"] if target is None else target
        distance = cam["distance"] if distance is None else distance
        yaw = cam["yaw"] if yaw is None else yaw
        pitch = cam["pitch"] if pitch is None else pitch
        view = pb.computeViewMatrixFromYawPitchRoll(
            list(target), distance, yaw, pitch, 0.0, 2, physicsClientId=self.client
        )
        proj = pb.computeProjectionMatrixFOV(50.0, size[0] / size[1], 0.05, 5.0, physicsClientId=self.client)
        _, _, rgba, _, _ = pb.getCameraImage(
            size[0], size[1], view, proj, renderer=pb.ER_TINY_RENDERER, physicsClientId=self.client
        )
        return np.reshape(np.asarray(rgba, dtype=np.uint8), (size[1], size[0], 4))[:, :, :3]

    def snapshot(self, path: str | Path, size=(480, 360), **view) -> Path:
        """Offscreen image of the scene (see :meth:`render`) as a PNG."""
        import matplotlib.image

        image = self.render(size, **view)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        matplotlib.image.imsave(path, image)
        return path

    def close(self) -> None:
        """Disconnect the PyBullet client."""
        if self.client is not None:
            pb.disconnect(self.client)
            self.client = None


#: How many links up the arm's chain from the palm its hand does not collide with (the wrist's and the forearm's).
_WRIST_LINKS = 3

#: Loading flags of a robot whose links collide with each other (the pairs are then chosen: SimWorld._self_collision).
_SELF_COLLISION = pb.URDF_USE_SELF_COLLISION | pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT


def _load_merged(file, client: int, flags: int = 0):
    """Load the robot with its fixed links merged into their parents (PyBullet's URDF_MERGE_FIXED_LINKS).

    The bodies, masses and collision shapes are the same; the multibody has only the links
    of movable joints (30 instead of 80 with the idle joints welded: a free physics step
    took 0.43 ms instead of 0.55 ms, measured). Returns the body and, for every link of the
    URDF, ``(merged link index, offset position, offset quaternion)`` (the offset is None
    for a link that is still there), measured on the unmerged robot at its zero posture.
    """
    full = pb.loadURDF(str(file), useFixedBase=True, physicsClientId=client)
    n = pb.getNumJoints(full, physicsClientId=client)
    infos = [pb.getJointInfo(full, j, physicsClientId=client) for j in range(n)]
    base = pb.getBodyInfo(full, physicsClientId=client)[0].decode()

    def pose(j):
        if j == -1:
            return pb.getBasePositionAndOrientation(full, physicsClientId=client)
        return pb.getLinkState(full, j, computeForwardKinematics=True, physicsClientId=client)[4:6]

    def kept(j):  # the link a link is merged into: its nearest ancestor on a movable joint (or the base)
        while j != -1 and infos[j][2] == pb.JOINT_FIXED:
            j = infos[j][16]
        return j

    anchors = {}
    for j in range(n):
        a = kept(j)
        if a != j:
            inv = pb.invertTransform(*pose(a))
            anchors[infos[j][12].decode()] = (a, pb.multiplyTransforms(*inv, *pose(j)))
    kept_names = {-1: base} | {j: infos[j][12].decode() for j in range(n) if kept(j) == j}
    pb.removeBody(full, physicsClientId=client)
    with _silenced():
        robot = pb.loadURDF(
            str(file), useFixedBase=True, flags=pb.URDF_MERGE_FIXED_LINKS | flags, physicsClientId=client
        )
    index = {
        pb.getJointInfo(robot, j, physicsClientId=client)[12].decode(): j
        for j in range(pb.getNumJoints(robot, physicsClientId=client))
    }
    by_kept = {j: -1 if j == -1 else index[name] for j, name in kept_names.items()}
    frames = {name: (by_kept[j], None, None) for j, name in kept_names.items()}
    frames |= {name: (by_kept[a], offset[0], offset[1]) for name, (a, offset) in anchors.items()}
    return robot, frames
