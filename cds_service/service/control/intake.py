"""Messages in: each wire message checked and turned into a typed input, or rejected with a reason.

Every function here is pure: ``(setup, state, message, now, unix_now) -> (state, Intake)``,
``now`` the message's arrival [s, monotonic] and ``unix_now`` Unix time [s]. The
state they return carries what taking a message changes: the per-sender order
(``LoopState.seqs``), the rejection count, and for a joint state or a reset the robot's
state itself. A target or grasp is not applied here: it comes back as the
:class:`~.state.Intake`'s ``input``, for the next tick (:func:`~.tick.step`).

Joint states carry their sender's session (``epoch``) and a u32 ``seq`` compared by
serial-number arithmetic (it may wrap). A state from a new session, or one that breaks
the sequence after the sequence in use has been silent for ``watchdog_timeout_s``, is a
restarted robot: it is taken at once, the command stream starts again from its measured
posture, and the reach is dropped. Targets and grasps are ordered per ``sender`` (at most
:data:`~.state.MAX_SENDERS` senders are remembered); their ``stamp`` is judged against
Unix time in real time, the simulation's time in lockstep.
"""

from __future__ import annotations

import numpy as np

from ...cds.rotations import quat_to_matrix
from ...errors import ProtocolError
from ..protocol import (
    GraspMsg,
    JointState,
    ResetMsg,
    TargetMsg,
    TeleopMsg,
    decode_grasp,
    decode_joint_state,
    decode_reset,
    decode_target,
    decode_teleop,
    excerpt,
    seq_after,
)
from .state import MAX_SENDERS, GraspIn, Intake, LoopSetup, LoopState, TargetIn, TeleopIn, without_reach

__all__ = ["error_record", "rejection", "joint_state", "target", "grasp", "reset"]


def error_record(key: str, reason: str, seq: int | None, t: float, unix_now: float, **extra) -> dict:
    """An error record for the errors key: ``t`` is the robot's time [s] it refers to."""
    return {"key": key, "reason": excerpt(reason), "seq": seq, "time": t, **extra, "unix_time": unix_now}


def rejection(s: LoopState, key: str, reason: str, seq: int | None, unix_now: float) -> tuple[LoopState, Intake]:
    """``s`` with one more rejection, and its error record."""
    return s.replace(rejected=s.rejected + 1), Intake(error=error_record(key, reason, seq, s.time, unix_now))


def _refused(s: LoopState, exc: ProtocolError, key: str, unix_now: float) -> tuple[LoopState, Intake]:
    return rejection(s, exc.key or key, str(exc), exc.seq, unix_now)


def _check_order(s: LoopState, key: str, seq: int | None, sender: str | None) -> None:
    """Order the messages of one named sender; a message without ``sender`` or ``seq`` is not ordered."""
    if seq is None or sender is None:
        return
    last = dict(s.seqs).get((key, sender))
    if last is not None and seq <= last:
        raise ProtocolError(f"out of order: seq {seq} after {last} from sender {sender!r}", key, seq)


def _remembered(seqs: tuple, key: str, seq: int | None, sender: str | None) -> tuple:
    """The order table with ``seq`` as the last of (key, sender), most recent last."""
    if seq is None or sender is None:
        return seqs
    kept = tuple(item for item in seqs if item[0] != (key, sender)) + (((key, sender), seq),)
    return kept[-MAX_SENDERS:]


def _check_stamp(setup: LoopSetup, s: LoopState, key: str, msg, unix_now: float) -> None:
    """Refuse a stamp older (or further ahead) than ``target_max_age_s``.

    The reference is Unix time in real time, the latest joint state's time in lockstep
    (before the first joint state a lockstep stamp cannot be judged and passes).
    """
    stamp, seq = msg.stamp, msg.seq
    max_age = setup.config.service.target_max_age_s
    if stamp is None or max_age <= 0:
        return
    if setup.config.service.clock == "lockstep":
        if s.robot is None:
            return
        reference, clock = s.robot.time, "the simulation time"
    else:
        reference, clock = unix_now, "Unix time"
    age = reference - stamp
    if age > max_age:
        raise ProtocolError(
            f"stale: stamp {stamp:.3f} s is {age:.3f} s older than {clock} {reference:.3f} s (max {max_age:g} s)",
            key,
            seq,
        )
    if age < -max_age:
        raise ProtocolError(
            f"stamp {stamp:.3f} s is {-age:.3f} s ahead of {clock} {reference:.3f} s (max {max_age:g} s):"
            " are the clocks synchronised?",
            key,
            seq,
        )


def _acknowledgement(s: LoopState, key: str, seq: int | None, sender: str | None) -> dict:
    ack = {"key": key, "seq": seq, "time": s.time}
    return ack if sender is None else ack | {"sender": sender}


def joint_state(
    setup: LoopSetup, s: LoopState, message: JointState | bytes, now: float, unix_now: float
) -> tuple[LoopState, Intake]:
    """Take a joint state (decoded, or its wire bytes) that arrived at ``now`` [s, monotonic]."""
    key, n = setup.keys.joint_state, setup.desc.n_joints
    try:
        robot = message if isinstance(message, JointState) else decode_joint_state(message, n, key)
        if robot.positions.shape != (n,):
            raise ProtocolError(f"joint state has {robot.positions.size} joints, the robot has {n}", key, robot.seq)
        restart = _is_restart(setup, s, robot, now)
    except ProtocolError as exc:
        return _refused(s, exc, key, unix_now)
    if restart:
        s = without_reach(setup, s.replace(restarts=s.restarts + 1))
    return s.replace(robot=robot, robot_arrival=now), Intake(dropped=restart)


def _is_restart(setup: LoopSetup, s: LoopState, robot: JointState, now: float) -> bool:
    """True for a restarted sender; raises ProtocolError for a state out of sequence."""
    last, key = s.robot, setup.keys.joint_state
    if last is None:
        return False
    if robot.epoch != last.epoch:
        return True
    if seq_after(robot.seq, last.seq) and robot.time >= last.time:
        return False
    if now - s.robot_arrival >= setup.config.service.watchdog_timeout_s:
        return True  # the sequence it breaks has gone silent: a sender that restarted without a new epoch
    if not seq_after(robot.seq, last.seq):
        raise ProtocolError(f"out of order: seq {robot.seq} after {last.seq} (epoch {robot.epoch})", key, robot.seq)
    raise ProtocolError(f"out of order: time {robot.time:.6f} s before {last.time:.6f} s", key, robot.seq)


def target(
    setup: LoopSetup, s: LoopState, message: TargetMsg | bytes, now: float, unix_now: float
) -> tuple[LoopState, Intake]:
    """Take a target (decoded, or its wire bytes): inside the workspace, out of the body and the table, in order, not stale."""
    key = setup.keys.target
    try:
        msg = message if isinstance(message, TargetMsg) else decode_target(message, key)
        p = msg.position
        _check_pose(setup, s, key, p, msg.seq, "target")
        _check_stamp(setup, s, key, msg, unix_now)
        _check_order(s, key, msg.seq, msg.sender)
    except ProtocolError as exc:
        return _refused(s, exc, key, unix_now)
    R = np.eye(3) if msg.quat is None else quat_to_matrix(msg.quat)
    taken = TargetIn(p, R, msg.hold, msg.object, msg.seq)
    s = s.replace(seqs=_remembered(s.seqs, key, msg.seq, msg.sender))
    return s, Intake(input=taken, accepted=_acknowledgement(s, key, msg.seq, msg.sender))


def grasp(
    setup: LoopSetup, s: LoopState, message: GraspMsg | bytes, now: float, unix_now: float
) -> tuple[LoopState, Intake]:
    """Take a grasp selection (decoded, or its wire bytes): a grasp of the model, in order, not stale."""
    key = setup.keys.grasp
    try:
        msg = message if isinstance(message, GraspMsg) else decode_grasp(message, key)
        if msg.grasp not in setup.grasp_set.names:
            raise ProtocolError(
                f"unknown grasp {msg.grasp!r}; the model has {list(setup.grasp_set.names)}", key, msg.seq
            )
        _check_stamp(setup, s, key, msg, unix_now)
        _check_order(s, key, msg.seq, msg.sender)
    except ProtocolError as exc:
        return _refused(s, exc, key, unix_now)
    s = s.replace(seqs=_remembered(s.seqs, key, msg.seq, msg.sender))
    return s, Intake(input=GraspIn(msg.grasp, msg.seq), accepted=_acknowledgement(s, key, msg.seq, msg.sender))


def teleop(
    setup: LoopSetup, s: LoopState, message: TeleopMsg | bytes, now: float, unix_now: float
) -> tuple[LoopState, Intake]:
    """Take a teleoperation message (decoded, or its wire bytes), its closure turned into finger motors.

    Its pose is checked as a target's (workspace, body, table), its grasp against the robot
    profile's postures; in order, not stale.
    """
    key = setup.keys.teleop
    try:
        msg = message if isinstance(message, TeleopMsg) else decode_teleop(message, key)
        grasp = msg.grasp or s.controller.grasp
        if grasp not in setup.postures:
            raise ProtocolError(f"no grasp {grasp!r} in the robot profile; it has {list(setup.postures)}", key, msg.seq)
        if msg.position is not None:
            _check_pose(setup, s, key, msg.position, msg.seq, "teleop pose")
        _check_stamp(setup, s, key, msg, unix_now)
        _check_order(s, key, msg.seq, msg.sender)
    except ProtocolError as exc:
        return _refused(s, exc, key, unix_now)
    posture = setup.postures[grasp]
    motors = posture.open + msg.closure * (posture.closed - posture.open)
    R = None if msg.quat is None else quat_to_matrix(msg.quat)
    taken = TeleopIn(msg.position, R, motors, grasp, msg.closure, msg.active, msg.seq)
    s = s.replace(seqs=_remembered(s.seqs, key, msg.seq, msg.sender))
    return s, Intake(input=taken, accepted=_acknowledgement(s, key, msg.seq, msg.sender))


def _check_pose(setup: LoopSetup, s: LoopState, key: str, p: np.ndarray, seq: int | None, what: str) -> None:
    """ProtocolError unless ``p`` is inside the workspace and out of the body and the table."""
    if not bool(np.all((setup.ws_min <= p) & (p <= setup.ws_max))):
        raise ProtocolError(
            f"{what} {p.round(4).tolist()} is outside the workspace {setup.ws_min.tolist()}..{setup.ws_max.tolist()}",
            key,
            seq,
        )
    why = None if setup.keep_out is None else setup.keep_out.reason(p, None if s.robot is None else s.robot.positions)
    if why is not None:
        raise ProtocolError(why, key, seq)


def reset(
    setup: LoopSetup, s: LoopState, message: ResetMsg | bytes, now: float, unix_now: float
) -> tuple[LoopState, Intake]:
    """Start over: the state a new loop starts with, bar the counters and the grasp.

    The next joint state is taken as it is (the robot may have been moved by hand or
    teleported in simulation); the next target starts a new reach. Every sender's
    sequence is forgotten (the reset's own sender keeps its order).
    """
    key = setup.keys.reset
    try:
        msg = message if isinstance(message, ResetMsg) else decode_reset(message, key)
        _check_order(s, key, msg.seq, msg.sender)
    except ProtocolError as exc:
        return _refused(s, exc, key, unix_now)
    kept = {f: getattr(s, f) for f in ("tick_count", "faults", "restarts", "rejected")}
    s = LoopState.fresh(setup.new_controller(s.controller.grasp), **kept)
    s = s.replace(seqs=_remembered((), key, msg.seq, msg.sender))
    return s, Intake(accepted=_acknowledgement(s, key, msg.seq, msg.sender), dropped=True)
