"""The grasp set G: named CDS models with their goal frames, learning, files, and a controller.

Goal frames of grasp g for a target at (p_T, R_T):

    xi_m = p_hand - p_T                                   [m]
    xi_f = q_fingers - q_final(g)                         [rad or m] (the hand's motors: the iCub's 9)
    xi_o = log(R_goal^T R_hand),  R_goal = R_T R_rel(g)    [rad] (axis-angle)

so all three converge to 0 at the grasp. Switching grasp keeps the physical
hand and fingers where they are and re-expresses them in the new grasp's frames
(grasp-type perturbation); moving the target re-expresses xi_m and xi_o in the
new target's frame (spatial perturbation). Nothing is re-planned.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._numeric import all_finite
from ..errors import ModelFormatError, ParameterError, ShapeError
from ..learning.serialization import model_from_dict, model_to_dict
from .alpha_beta import ALPHA_BETA_MIN, DEFAULT_FIT_DT, AlphaBetaModel, fit_alpha_beta_from_trials
from .coupling import as_coupling
from .goal_frame import goal_frame_trial
from .learn import learn_cds
from .model import CDSModel, CDSState, CouplingParams, Rise, Slave, explicit_gains, is_explicit, step
from .rotations import exp_so3, log_so3, project_to_so3, quat_to_matrix

__all__ = ["GraspModel", "GraspSet", "CDSController", "Command", "learn_grasp_set", "FORMAT", "VERSION"]

FORMAT = "cds-grasp-set"
VERSION = 1


@dataclass(frozen=True)
class GraspModel:
    """The CDS of one grasp type and its goal posture.

    Attributes:
        name: Grasp label.
        cds: Master plus slaves ``fingers`` (9) and ``orientation`` (3).
        final_fingers: q_final(g) [rad or m], shape (n_motors,) (the robot profile's hand).
        palm_rotation: R_rel(g), the hand orientation in the target frame at the grasp.
        object_size: Typical object width [m] (from the demonstrations).
        clock: The demonstrations' mean finger trajectory against normalised time, for the
            time-indexed baseline (``CDSController(..., clocked=True)``); None in files
            written before it was learned.
    """

    name: str
    cds: CDSModel
    final_fingers: np.ndarray
    palm_rotation: np.ndarray
    object_size: float = 0.0
    clock: FingerClock | None = None

    def __post_init__(self):
        if self.cds.slave_names != ("fingers", "orientation"):
            raise ShapeError(
                f"grasp {self.name!r}: slaves must be ('fingers', 'orientation'), got {self.cds.slave_names}"
            )
        if np.shape(self.final_fingers) != (self.cds.slave("fingers").n_dims,):
            raise ShapeError(
                f"grasp {self.name!r}: final_fingers must have shape ({self.cds.slave('fingers').n_dims},)"
            )

    def to_goal(self, hand_pos, hand_R, fingers, target_pos, target_R):
        """Physical state -> (xi_m, (xi_f, xi_o)).

        A rotation has two rotation vectors near a half turn: angle t about a, and
        angle 2 pi - t about -a (``exp_so3`` maps both to the same matrix). The one
        returned is the one nearer the orientation the inference model expects at
        this ``xi_m``, so that a hand that starts a half turn from the goal turns the
        way the demonstrations turned, instead of the coupling pulling the slave
        across the sphere (a command that jumps by nearly pi).
        """
        R_goal = np.asarray(target_R) @ self.palm_rotation
        xi_m = np.asarray(hand_pos, float) - np.asarray(target_pos, float)
        xi_o = log_so3(R_goal.T @ np.asarray(hand_R, float))
        angle = float(np.linalg.norm(xi_o))
        if angle > np.pi / 2:
            other = xi_o * (1.0 - 2.0 * np.pi / angle)
            expected = self.cds.infer(xi_m)[1]
            if np.linalg.norm(other - expected) < np.linalg.norm(xi_o - expected):
                xi_o = other
        return xi_m, (np.asarray(fingers, float) - self.final_fingers, xi_o)

    def goal_rotation(self, target_R) -> np.ndarray:
        """R_goal = R_T R_rel(g): the hand orientation at the grasp of a target with orientation ``target_R``."""
        return np.asarray(target_R) @ self.palm_rotation

    def from_goal(self, xi_m, xi_s, target_pos, target_R, R_goal=None):
        """(xi_m, (xi_f, xi_o)) -> physical (hand_pos, hand_R, fingers).

        ``R_goal`` may be given when already known (:meth:`goal_rotation` of ``target_R``).
        """
        if R_goal is None:
            R_goal = self.goal_rotation(target_R)
        return np.asarray(target_pos) + xi_m, R_goal @ exp_so3(xi_s[1]), self.final_fingers + xi_s[0]


@dataclass(frozen=True)
class FingerClock:
    """What a controller without the CDS does with the fingers: replay them on a clock.

    Attributes:
        duration_s: The nominal reach-and-grasp duration [s]: the median over the unperturbed
            demonstrations of the time until the hand is within 5 mm of the target and every
            finger motor within 0.05 rad of the final posture.
        xi_f: The demonstrations' mean finger state (motors less the final posture [rad]) at
            ``len(xi_f)`` evenly spaced instants of normalised time 0..1, shape (n, 9).
    """

    duration_s: float
    xi_f: np.ndarray

    def at(self, elapsed_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The finger state and its velocity [rad/s] ``elapsed_s`` after the start (held after the end)."""
        n = len(self.xi_f)
        u = min(max(elapsed_s / self.duration_s, 0.0), 1.0) * (n - 1)
        i = min(int(u), n - 2)
        w = u - i
        x = (1.0 - w) * self.xi_f[i] + w * self.xi_f[i + 1]
        v = (self.xi_f[i + 1] - self.xi_f[i]) * ((n - 1) / self.duration_s) if u < n - 1 else np.zeros_like(x)
        return x, v

    @classmethod
    def learn(cls, data, samples: int = 51, arrived_m: float = 0.005, closed_rad: float = 0.05) -> FingerClock:
        """From goal-frame trials ``(t, xi_m, xi_f, xi_o)``: the median duration and the mean finger state."""
        durations, curves = [], []
        grid = np.linspace(0.0, 1.0, samples)
        for t, xi_m, xi_f, _ in data:
            done = (np.linalg.norm(xi_m, axis=1) < arrived_m) & (np.abs(xi_f).max(axis=1) < closed_rad)
            near = np.flatnonzero(done)
            end = t[near[0]] if near.size else t[-1]
            durations.append(end - t[0])
            tau = (t - t[0]) / max(end - t[0], 1e-9)
            curves.append(np.stack([np.interp(grid, tau, xi_f[:, j]) for j in range(xi_f.shape[1])], axis=1))
        return cls(float(np.median(durations)), np.mean(curves, axis=0))


class GraspSet:
    """Named grasp models plus the alpha/beta predictor (paper Fig. 9).

    Raises:
        ParameterError: an empty set, or an unknown grasp on lookup (the message lists the names).
    """

    def __init__(self, grasps: dict[str, GraspModel], alpha_beta: AlphaBetaModel | None = None, report=None):
        if not grasps:
            raise ParameterError("a grasp set needs at least one grasp")
        self.grasps = dict(grasps)
        self.alpha_beta = alpha_beta or AlphaBetaModel.default()
        self.report = dict(report or {})

    @property
    def names(self) -> list[str]:
        """Grasp names."""
        return list(self.grasps)

    def __getitem__(self, name: str) -> GraspModel:
        if name not in self.grasps:
            raise ParameterError(f"unknown grasp {name!r}; this grasp set has {self.names}")
        return self.grasps[name]

    def __contains__(self, name) -> bool:
        return name in self.grasps

    # -- files -------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready dict (format ``cds-grasp-set`` v1, docs/model-format.md)."""
        grasps = {}
        for name, g in self.grasps.items():
            if g.cds.coupling.name not in ("norm", "identity"):
                raise ModelFormatError(f"grasp {name!r}: a custom coupling {g.cds.coupling.name!r} cannot be saved")
            grasps[name] = {
                "coupling": g.cds.coupling.name,
                **({"psi_max": g.cds.psi_max} if math.isfinite(g.cds.psi_max) else {}),
                "master": model_to_dict(g.cds.master),
                "slaves": {
                    s.name: {"inference": model_to_dict(s.inference_gmm), "dynamics": model_to_dict(s.dynamics)}
                    for s in g.cds.slaves
                },
                "final_fingers": g.final_fingers.tolist(),
                "palm_rotation": np.asarray(g.palm_rotation).tolist(),
                "object_size": float(g.object_size),
            }
            if g.clock is not None:
                grasps[name]["clock"] = {"duration_s": g.clock.duration_s, "xi_f": g.clock.xi_f.tolist()}
        return {
            "format": FORMAT,
            "version": VERSION,
            "grasps": grasps,
            "alpha_beta": self.alpha_beta.to_dict(),
            "report": self.report,
        }

    @classmethod
    def from_dict(cls, data: dict, where: str = "grasp set") -> GraspSet:
        """Rebuild from :meth:`to_dict` output; raises ModelFormatError naming the bad part."""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ModelFormatError(
                f"{where}: format must be {FORMAT!r}, got {data.get('format') if isinstance(data, dict) else data!r}"
            )
        if data.get("version") != VERSION:
            raise ModelFormatError(f"{where}: unsupported version {data.get('version')!r}; this build reads {VERSION}")
        grasps = {}
        for name, g in (data.get("grasps") or {}).items():
            w = f"{where}: grasp {name!r}"
            try:
                slaves = tuple(
                    Slave(
                        sn,
                        model_from_dict(sd["inference"], f"{w}.{sn}.inference"),
                        model_from_dict(sd["dynamics"], f"{w}.{sn}.dynamics"),
                    )
                    for sn, sd in g["slaves"].items()
                )
                cds = CDSModel(
                    model_from_dict(g["master"], f"{w}.master"),
                    slaves,
                    as_coupling(g["coupling"]),
                    g.get("psi_max", math.inf),  # files from before the bound: unbounded
                )
                grasps[name] = GraspModel(
                    name,
                    cds,
                    np.asarray(g["final_fingers"], float),
                    np.asarray(g["palm_rotation"], float),
                    float(g.get("object_size", 0.0)),
                    _clock_from(g.get("clock"), w),
                )
            except KeyError as exc:
                raise ModelFormatError(f"{w}: missing field {exc}") from None
            except (ParameterError, ShapeError) as exc:
                raise ModelFormatError(f"{w}: {exc}") from None
        if not grasps:
            raise ModelFormatError(f"{where}: no grasps")
        return cls(grasps, AlphaBetaModel.from_dict(data.get("alpha_beta")), data.get("report"))

    def save(self, path) -> Path:
        """Write the grasp set as JSON (the folder made if it is not there)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path) -> GraspSet:
        """Read a file written by :meth:`save`.

        Raises:
            ModelFormatError: the file is missing, is a directory, or is not a grasp set; the
                message names the path.
        """
        path = Path(path)
        if path.is_dir():
            raise ModelFormatError(
                f"{path}: a directory, not a grasp-set file (a Docker bind mount of a file that did not exist"
                " creates an empty directory in its place: run `make demo` or `cds learn` to make the model first)"
            )
        if not path.exists():
            raise ModelFormatError(f"{path}: no such grasp-set file (make one with `make demo` or `cds learn`)")
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ModelFormatError(f"{path}: cannot be read as JSON: {exc}") from None
        return cls.from_dict(data, str(path))


def _clock_from(data, where: str) -> FingerClock | None:
    if data is None:
        return None
    try:
        duration, xi_f = float(data["duration_s"]), np.asarray(data["xi_f"], float)
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFormatError(f"{where}.clock: malformed ({exc})") from None
    if not (math.isfinite(duration) and duration > 0) or xi_f.ndim != 2 or len(xi_f) < 2 or not all_finite(xi_f):
        raise ModelFormatError(f"{where}.clock: needs duration_s > 0 and at least 2 finite rows of xi_f")
    return FingerClock(duration, xi_f)


# ---------------------------------------------------------------------------------
# Learning


def learn_grasp_set(
    trials,
    *,
    k_inference: int = 5,
    k_master=None,
    k_slave=3,
    random_state=0,
    fit_alpha_beta: bool = True,
    stability_margin: float = 1.0,
    finger_stability_margin: float | None = None,
    progress=None,
    map_fn=None,
    fit_dt: float = DEFAULT_FIT_DT,
) -> GraspSet:
    """Learn one CDS per grasp from the unperturbed trials, and alpha/beta from the perturbed ones.

    ``map_fn(fn, items)`` runs the fits of the perturbed trials' alpha and beta (the slow
    step; default: the builtin ``map``; :func:`cds_service.parallel.mapper` runs them on Ray), with the
    slave stepped at ``fit_dt`` [s], the service's period (default 0.01 s: 100 Hz), so
    that the gains are fitted at the rate they are used at.

    ``stability_margin`` floors every DS's contraction rate at that fraction of the
    data's own rate (see :func:`~cds_service.cds.learn.fit_stable_ds`). The default,
    1.0, is for the robot: with 0.3 the learned reaches crept over their last
    millimetres and the fingers took 8-10 s to settle on the iCub model (measured with
    a kinematic robot at 200 Hz); with 1.0 they settle in about 5 s, at the price of
    about twice the velocity RMSE on the demonstrations. ``finger_stability_margin``, when
    given, is the finger slave's own (a robot profile's ``[learning]``, see docs/robots.md).
    """
    say = progress or (lambda _m: None)
    by_grasp: dict[str, list] = {}
    for tr in trials:
        if not tr.perturbed:
            by_grasp.setdefault(tr.grasp, []).append(tr)
    if not by_grasp:
        raise ParameterError("no unperturbed trials to learn from")
    grasps, report = {}, {}
    for name, trs in by_grasp.items():
        grasps[name], report[name] = _learn_grasp(
            name, trs, k_master, k_inference, k_slave, random_state, stability_margin, finger_stability_margin,
            lambda m, name=name: say(f"{name}: {m}"),
        )  # fmt: skip
    gs = GraspSet(grasps, report={"grasps": report})
    if fit_alpha_beta:
        perturbed = [tr for tr in trials if tr.perturbed and tr.grasp in grasps]
        if perturbed:
            say(f"alpha/beta from {len(perturbed)} perturbed trial(s)")
            gs.alpha_beta = fit_alpha_beta_from_trials(gs, perturbed, progress=say, map_fn=map_fn, dt=fit_dt)
            gs.report["alpha_beta"] = gs.alpha_beta.to_dict()
    return gs


def _learn_grasp(name, trs, k_master, k_inference, k_slave, random_state, stability_margin, finger_margin, say):
    """One grasp's model from its unperturbed trials, in its goal frame; (model, report)."""
    t0 = time.perf_counter()
    final = np.mean([tr.fingers[-5:].mean(axis=0) for tr in trs], axis=0)
    rel = project_to_so3(sum(quat_to_matrix(tr.target_quat[-1]).T @ quat_to_matrix(tr.hand_quat[-1]) for tr in trs))
    data = [goal_frame_trial(tr, final, rel) for tr in trs]
    model, rep = learn_cds(
        [d[0] for d in data],
        [d[1] for d in data],
        {"fingers": [d[2] for d in data], "orientation": [d[3] for d in data]},
        coupling="norm",
        k_master=k_master,
        k_inference=k_inference,
        k_slave=k_slave,
        random_state=random_state,
        stability_margin=stability_margin,
        slave_margins=None if finger_margin is None else {"fingers": finger_margin},
        progress=say,
    )
    rep["seconds"] = time.perf_counter() - t0
    size = float(np.mean([tr.object_size for tr in trs]))
    return GraspModel(name, model, final, rel, size, FingerClock.learn(data)), rep


# ---------------------------------------------------------------------------------
# Run time


def _vector(value, n: int, name: str) -> np.ndarray:
    if type(value) is np.ndarray and value.shape == (n,) and value.dtype == np.float64:  # the per-tick case
        if all_finite(value):
            return value.copy()
    arr = np.asarray(value, dtype=float).reshape(-1) if np.ndim(value) else None
    if arr is None or arr.shape != (n,):
        raise ShapeError(f"{name} must have {n} entries, got {np.shape(value)}")
    if not all_finite(arr):
        raise ParameterError(f"{name} holds NaN or inf: {arr.tolist()}")
    return arr.copy()


def _rotation(value, name: str) -> np.ndarray:
    if value is None:
        return np.eye(3)
    R = np.asarray(value, dtype=float)
    if R.shape != (3, 3) or not all_finite(R):
        raise ShapeError(f"{name} must be a finite 3x3 rotation matrix, got shape {R.shape}")
    if np.abs(R @ R.T - _EYE).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ParameterError(f"{name} is not a rotation (R R^T != I or det < 0)")
    return R.copy()


_EYE = np.eye(3)


@dataclass
class Command:
    """What the controller asks of the robot for the next tick."""

    hand_pos: np.ndarray
    hand_rotation: np.ndarray
    fingers: np.ndarray
    state: CDSState
    grasp: str
    alpha: float
    beta: float
    converged: bool


@dataclass
class CDSController:
    """Runs the CDS of the active grasp tick by tick and takes perturbations.

    The physical state (hand pose, fingers) is what persists; goal-frame states
    are re-derived on every target move or grasp switch, and alpha and beta are
    then predicted from the mean hand speed since the start of the reach.

    Args:
        grasp_set: The grasp set G.
        grasp: The active grasp.
        dt: Tick [s].
        epsilon: Convergence threshold.
        coupled: False runs the uncoupled baseline from the same models.
        alpha, beta: Before any perturbation.
        explicit_step: Keep the predicted gains within Algorithm 1's explicit slave step at
            ``dt`` (:func:`~cds_service.cds.model.explicit_gains`); False lets large gains
            run the linearly implicit step.
        clocked: The time-indexed baseline, what is built without the CDS: the hand runs the
            same master DS, the orientation its own DS (uncoupled), and the fingers replay
            the demonstrations' mean trajectory on a clock (:class:`FingerClock`) started at
            :meth:`reset`: it keeps time, but does not see the hand. Needs a grasp set
            with clocks.
        speed_scale: The master DS's velocity scale (:class:`~cds_service.cds.model.CouplingParams`).
        rise: The lift of the master's velocity low beside the target (:class:`~cds_service.cds.model.Rise`;
            the default is the learned field unchanged).
        gains: (alpha, beta) used at every perturbation instead of the predicted ones
            (None: predicted from the hand's mean speed, paper Fig. 9).
    """

    grasp_set: GraspSet
    grasp: str
    dt: float = 0.01
    epsilon: float = 1e-3
    coupled: bool = True
    alpha: float = 1.0
    beta: float = 1.0
    explicit_step: bool = True
    clocked: bool = False
    speed_scale: float = 1.0
    gains: tuple[float, float] | None = None
    rise: Rise = field(default_factory=Rise)
    _state: CDSState | None = field(default=None, init=False, repr=False)
    _target: tuple = field(default=(), init=False, repr=False)  # (position, rotation) once reset
    _path_length: float = field(default=0.0, init=False, repr=False)
    _elapsed: float = field(default=0.0, init=False, repr=False)
    _last_hand: np.ndarray | None = field(default=None, init=False, repr=False)
    _object_offset: np.ndarray | None = field(default=None, init=False, repr=False)
    n_perturbations: int = field(default=0, init=False)

    def __post_init__(self):
        self.grasp_set[self.grasp]  # raises on an unknown grasp
        if self.clocked:
            missing = [n for n, g in self.grasp_set.grasps.items() if g.clock is None]
            if missing:
                raise ParameterError(
                    f"the clocked baseline needs finger clocks; grasps {missing} have none (learn again)"
                )
        if self.gains is not None:
            if len(self.gains) != 2:
                raise ParameterError(f"gains must be (alpha, beta), got {self.gains!r}")
            CouplingParams(*self.gains)  # raises on a gain that is not a finite number > 0
            self.gains = (float(self.gains[0]), float(self.gains[1]))
        self.params = CouplingParams(self.alpha, self.beta, self.dt, self.epsilon, self.speed_scale, self.rise)

    def __copy__(self) -> CDSController:
        # A shallow copy (the control loop keeps one each tick, to recompute it), without
        # copy's generic protocol: steps and perturbations rebind fields, never write into them.
        new = object.__new__(CDSController)
        new.__dict__.update(self.__dict__)
        return new

    @property
    def model(self) -> GraspModel:
        """The active grasp's model."""
        return self.grasp_set[self.grasp]

    @property
    def state(self) -> CDSState:
        """The current CDS state (goal frames of the active grasp)."""
        if self._state is None:
            raise ParameterError("call reset() before using the controller")
        return self._state

    @property
    def started(self) -> bool:
        """True once :meth:`reset` has been called."""
        return self._state is not None

    @property
    def mode(self) -> str:
        """``"coupled"`` (Algorithm 1), ``"uncoupled"`` or ``"clocked"`` (the two baselines)."""
        return "clocked" if self.clocked else "coupled" if self.coupled else "uncoupled"

    @property
    def explicit(self) -> bool:
        """True when the next slave increment is Algorithm 1's explicit step (False: the implicit fallback)."""
        p = self.params
        return is_explicit(p.alpha, p.beta, p.dt, self.model.cds._lipschitz)

    def aims_at(self, target_pos, target_rotation=None) -> bool:
        """True when the reach's target is this one (the same position and rotation, to the bit)."""
        if self._state is None:
            return False
        return self._is_target(_vector(target_pos, 3, "target_pos"), _rotation(target_rotation, "target_rotation"))

    def _is_target(self, pos: np.ndarray, rot: np.ndarray) -> bool:
        """:meth:`aims_at` for a position and rotation already checked."""
        return bool(np.array_equal(pos, self._target[0]) and np.array_equal(rot, self._target[1]))

    @property
    def mean_hand_speed(self) -> float:
        """Mean hand speed since the start of the reach [m/s]."""
        return self._path_length / self._elapsed if self._elapsed > 0 else 0.0

    def reset(self, hand_pos, hand_rotation, fingers, target_pos, target_rotation=None) -> None:
        """Start a reach from a physical state towards a target.

        Raises:
            ShapeError, ParameterError: a wrong shape, NaN/inf or a non-rotation;
                the controller is left as it was.
        """
        hand_pos = _vector(hand_pos, 3, "hand_pos")
        hand_rotation = _rotation(hand_rotation, "hand_rotation")
        fingers = _vector(fingers, len(self.model.final_fingers), "fingers")
        target = (_vector(target_pos, 3, "target_pos"), _rotation(target_rotation, "target_rotation"))
        self._target = target
        self._object_offset = None
        xi_m, xi_s = self.model.to_goal(hand_pos, hand_rotation, fingers, *self._target)
        self._state = CDSState.initial(xi_m, xi_s)
        self._path_length, self._elapsed = 0.0, 0.0
        self._last_hand = hand_pos
        self.params = CouplingParams(self.alpha, self.beta, self.dt, self.epsilon, self.speed_scale, self.rise)

    def physical(self):
        """The current (hand_pos, hand_rotation, fingers) in the world frame."""
        s = self.state
        return self.model.from_goal(s.xi_m, s.xi_s, *self._target)

    def _perturbed(self, new_grasp: str, new_target) -> None:
        hand_pos, hand_R, fingers = self.physical()
        self.grasp = new_grasp
        self._target = new_target
        xi_m, xi_s = self.model.to_goal(hand_pos, hand_R, fingers, *new_target)
        s = self.state
        self._state = CDSState(xi_m, xi_s, s.xi_m_dot, s.xi_s_dot, None, s.t, False)
        if self.gains is None:
            alpha, beta = self.grasp_set.alpha_beta.predict(self.mean_hand_speed)
        else:
            alpha, beta = self.gains
        if self.explicit_step:
            alpha, beta = explicit_gains(alpha, beta, self.dt, self.model.cds._lipschitz, ALPHA_BETA_MIN)
        self.params = CouplingParams(alpha, beta, self.dt, self.epsilon, self.speed_scale, self.rise)
        self.n_perturbations += 1

    def set_target(self, target_pos, target_rotation=None, object_pos=None) -> bool:
        """Spatial perturbation: the target moved (applies on the next tick).

        ``object_pos`` says where the object is when it is not at the target yet: the
        hand goes to the target (where it will intercept the object) and the slaves
        follow the hand's distance from the object (see :func:`~cds_service.cds.model.step`).
        Re-sending the same target with a new ``object_pos`` (an object tracked as it
        moves towards the target) is not a perturbation: only the object is updated.

        Returns:
            True when the target moved (a perturbation), False when only the object was updated.

        Raises:
            ShapeError, ParameterError: a bad target; the controller is left as it was.
        """
        target = (_vector(target_pos, 3, "target_pos"), _rotation(target_rotation, "target_rotation"))
        offset = None if object_pos is None else _vector(object_pos, 3, "object_pos") - target[0]
        self.state  # noqa: B018 - raises before reset()
        same = self._is_target(*target)
        self._object_offset = offset
        if not same:
            self._perturbed(self.grasp, target)
        return not same

    def _on_the_clock(self, s: CDSState) -> CDSState:
        """The step's state with the fingers where the clock has them one tick after the elapsed time."""
        clock = self.model.clock
        if clock is None:
            raise ModelFormatError(f"grasp {self.grasp!r} has no finger clock (a file from before it was learned)")
        xi_f, v_f = clock.at(self._elapsed + self.dt)
        eps2 = self.epsilon**2
        # A state from before any step has no velocities: at rest.
        master_dot = s.xi_m_dot if s.xi_m_dot is not None else np.zeros_like(s.xi_m)
        slave_dots = s.xi_s_dot or tuple(np.zeros_like(x) for x in s.xi_s)
        # Converged: the hand and the palm at rest, and the clock run out (the replay has ended).
        rest = [float(v @ v) < eps2 for v in (master_dot, *slave_dots[1:])]
        converged = all(rest) and self._elapsed + self.dt >= clock.duration_s
        return CDSState(s.xi_m, (xi_f, *s.xi_s[1:]), s.xi_m_dot, (v_f, *slave_dots[1:]), None, s.t, converged)

    def set_grasp(self, name: str) -> None:
        """Grasp-type perturbation: switch to another grasp of the set, keeping the physical state."""
        self.grasp_set[name]
        self.state  # noqa: B018 - raises before reset()
        self._perturbed(name, self._target)

    def tick(self, measured_hand_pos=None) -> Command:
        """One CDS step; with ``measured_hand_pos`` the master is closed on the measured hand."""
        state = self.state  # raises before reset()
        measured = (
            None if measured_hand_pos is None else _vector(measured_hand_pos, 3, "measured_hand_pos") - self._target[0]
        )
        self._state = step(
            self.model.cds,
            state,
            self.params,
            coupled=self.mode == "coupled",
            xi_m_measured=measured,
            object_offset=self._object_offset,
        )
        if self.clocked:
            self._state = self._on_the_clock(self._state)
        hand_pos, hand_R, fingers = self.physical()
        d = hand_pos - self._last_hand
        self._path_length += math.sqrt(d.dot(d))
        self._elapsed += self.dt
        self._last_hand = hand_pos
        return Command(
            hand_pos,
            hand_R,
            fingers,
            self._state,
            self.grasp,
            self.params.alpha,
            self.params.beta,
            self._state.converged,
        )
