"""The CDS model of one grasp and its reproduction step (Algorithm 1)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._numeric import all_finite
from ..errors import DataError, ParameterError, ShapeError
from ..learning.gmr import GMR, StackedGMR
from ..learning.seds import StableDS
from ..learning.serialization import LabeledGMM
from .coupling import Coupling, as_coupling

__all__ = [
    "Slave",
    "CDSModel",
    "CDSState",
    "CouplingParams",
    "Rise",
    "step",
    "rollout",
    "Trajectory",
    "EXPLICIT_STEP_LIMIT",
    "is_explicit",
    "explicit_gains",
]

#: Algorithm 1's explicit slave increment is used while alpha * beta * dt * L <= this (L = max_k ||A_k||_2).
EXPLICIT_STEP_LIMIT = 0.5


def is_explicit(alpha: float, beta: float, dt: float, lipschitz: float) -> bool:
    """True when the slave increment with these gains is Algorithm 1's explicit step (see :meth:`Slave.increment`).

    Gains that :func:`explicit_gains` put on the limit are on it: their product may round a few
    ulps above it (0.5000000000000001), and a relative 1e-12 lets them through.
    """
    return alpha * beta * dt * lipschitz <= EXPLICIT_STEP_LIMIT * (1.0 + 1e-12)


def explicit_gains(alpha: float, beta: float, dt: float, lipschitz: float, alpha_min: float) -> tuple[float, float]:
    """The gains nearest (alpha, beta) for which the step stays explicit: alpha beta dt L <= 0.5.

    alpha (the reaction's speed) gives way first, down to ``alpha_min``; beta (its
    amplitude) only below that. At the tick ``dt`` the reaction is then as fast as an
    explicit Euler step of the slave DS can follow without overshooting (its time
    constant no shorter than about two ticks), and alpha and beta keep the separate
    meanings of Algorithm 1.
    """
    limit = EXPLICIT_STEP_LIMIT / (dt * lipschitz) if lipschitz > 0 else math.inf
    if alpha * beta <= limit:
        return alpha, beta
    alpha = max(alpha_min, limit / beta)
    return alpha, min(beta, limit / alpha)


@dataclass(frozen=True)
class Slave:
    """One slave sub-system: its inference model and its dynamics.

    Attributes:
        name: For example ``"fingers"`` or ``"orientation"``.
        inference_gmm: The mixture P(Psi(xi_m), xi_s) with E[xi_s | 0] = 0.
        dynamics: SEDS model of P(xi_s, xi_s_dot), attractor at 0.
        inference: Its regression Psi -> xi_s~ (built from ``inference_gmm``).
    """

    name: str
    inference_gmm: LabeledGMM
    dynamics: StableDS
    inference: GMR = field(init=False, repr=False, compare=False)

    lipschitz: float = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        g = self.inference_gmm
        object.__setattr__(self, "inference", GMR(g.gmm, g.input_dims, g.output_dims))
        # max_k ||A_k||_2 bounds how fast the slave DS can move: used to keep the
        # explicit Euler increment stable for large alpha * beta * dt.
        object.__setattr__(self, "lipschitz", float(np.linalg.norm(self.dynamics.A, ord=2, axis=(1, 2)).max()))

    def increment(self, x: np.ndarray, tilde: np.ndarray, alpha: float, beta: float, dt: float):
        """Coupled slave increment: returns (x_next, xi_s_dot).

        While alpha * beta * dt * L <= 0.5 (L = max_k ||A_k||_2) this is Algorithm 1 to
        the letter: xi_s_dot = f_s(beta (x - tilde)), x_next = x + alpha xi_s_dot dt.
        Beyond that an explicit step could overshoot and diverge, so the step is
        linearly implicit: with the DS's local gain A = sum_k h_k A_k at
        beta (x - tilde), solve (I - c A) x_next = x - c A tilde, c = alpha beta dt.
        Because A + A^T < 0, (I - c A)^-1 contracts in the 2-norm for every c > 0:
        the step is stable for any alpha, beta and dt. xi_s_dot is then the mean
        velocity over the tick, (x_next - x) / (alpha dt).
        """
        z = beta * (x - tilde)
        if is_explicit(alpha, beta, dt, self.lipschitz):
            v = self.dynamics.velocity_one(z)
            return x + (alpha * dt) * v, v
        A, _ = self.dynamics.local_gain_one(z)
        c = alpha * beta * dt
        M = -c * A
        M[np.diag_indices_from(M)] += 1.0
        x_next = np.linalg.solve(M, x - c * (A @ tilde))
        return x_next, (x_next - x) / (alpha * dt)

    @property
    def n_dims(self) -> int:
        """Dimension of xi_s."""
        return self.dynamics.n_dims


@dataclass(frozen=True)
class CDSModel:
    """Master DS, coupling and slaves of one grasp.

    Raises:
        ParameterError: Psi(0) != 0, or a DS whose attractor is not the origin.
        ShapeError: dimensions of the parts disagree.
    """

    master: StableDS
    slaves: tuple[Slave, ...]
    coupling: Coupling = field(default=None)  # type: ignore[assignment]
    #: The largest ||Psi|| the demonstrations reached. The inference is asked at most that far
    #: out: beyond it the mixture's linear extrapolation says nothing the demonstrations did
    #: (an object a metre away would close the fingers past their final posture), so a hand
    #: farther away is treated as the farthest demonstrated one (the start of the reach).
    psi_max: float = math.inf
    # Derived in __post_init__ (not arguments, not compared):
    _shapes: tuple = field(init=False, repr=False, compare=False)
    _spans: tuple = field(init=False, repr=False, compare=False)
    _slave_sums: Any = field(init=False, repr=False, compare=False)
    _stacked_inference: Any = field(init=False, repr=False, compare=False)
    _stacked_dynamics: Any = field(init=False, repr=False, compare=False)
    _lipschitz: float = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        coupling = as_coupling("norm" if self.coupling is None else self.coupling)
        object.__setattr__(self, "coupling", coupling)
        object.__setattr__(self, "slaves", tuple(self.slaves))
        psi_max = self.psi_max
        if isinstance(psi_max, bool) or not isinstance(psi_max, int | float) or not psi_max > 0.0:
            raise ParameterError(f"psi_max must be a positive number (inf: unbounded), got {psi_max!r}")
        object.__setattr__(self, "psi_max", float(psi_max))
        d_c = coupling.check(self.master.n_dims)
        if np.abs(self.master.attractor).max() > 0:
            raise ParameterError("the master DS must have its attractor at the origin (goal frame)")
        if not self.slaves:
            raise ShapeError("a CDS model needs at least one slave")
        names = [s.name for s in self.slaves]
        if len(set(names)) != len(names):
            raise ParameterError(f"slave names must be unique, got {names}")
        for s in self.slaves:
            if s.inference.n_inputs != d_c:
                raise ShapeError(
                    f"slave {s.name!r}: inference model takes {s.inference.n_inputs} input(s) but "
                    f"Psi ({coupling.name}) gives {d_c}"
                )
            if s.inference.n_outputs != s.dynamics.n_dims:
                raise ShapeError(
                    f"slave {s.name!r}: inference gives {s.inference.n_outputs} dims, dynamics has {s.dynamics.n_dims}"
                )
            if np.abs(s.dynamics.attractor).max() > 0:
                raise ParameterError(f"slave {s.name!r}: the DS must have its attractor at the origin (goal frame)")
        object.__setattr__(self, "_shapes", ((self.master.n_dims,), *((s.n_dims,) for s in self.slaves)))
        # The control-loop fast path: every slave's inference (they share Psi) in one stacked
        # query, and every slave's DS (on the concatenated slave state) in another.
        bounds = np.cumsum([0, *(s.n_dims for s in self.slaves)])
        spans = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        object.__setattr__(self, "_spans", spans)
        sums = np.zeros((len(spans), bounds[-1]))
        for i, sp in enumerate(spans):
            sums[i, sp] = 1.0
        object.__setattr__(self, "_slave_sums", sums)
        object.__setattr__(
            self, "_stacked_inference", StackedGMR([s.inference for s in self.slaves], [range(d_c)] * len(spans), d_c)
        )
        object.__setattr__(
            self,
            "_stacked_dynamics",
            StackedGMR([s.dynamics._gmr for s in self.slaves], [range(sp.start, sp.stop) for sp in spans], bounds[-1]),
        )
        object.__setattr__(self, "_lipschitz", max(s.lipschitz for s in self.slaves))

    @property
    def slave_names(self) -> tuple[str, ...]:
        """Names of the slaves, in order."""
        return tuple(s.name for s in self.slaves)

    def slave(self, name: str) -> Slave:
        """The slave called ``name``."""
        for s in self.slaves:
            if s.name == name:
                return s
        raise ParameterError(f"unknown slave {name!r}; this model has {list(self.slave_names)}")

    def psi(self, xi_m: np.ndarray) -> np.ndarray:
        """Psi(xi_m), shortened to ``psi_max`` where it reaches beyond the demonstrations."""
        psi = self.coupling(np.asarray(xi_m, float))
        norm = float(np.linalg.norm(psi))
        return psi * (self.psi_max / norm) if norm > self.psi_max else psi

    def infer(self, xi_m: np.ndarray) -> tuple[np.ndarray, ...]:
        """xi_s~ = E[xi_s | Psi(xi_m)] for every slave (Psi bounded by ``psi_max``)."""
        psi = self.psi(xi_m)
        return tuple(s.inference.predict_one(psi) for s in self.slaves)


@dataclass(frozen=True)
class Rise:
    """A lift of the master's velocity that brings the hand round over the object, the field's stability kept.

    Where the hand is low beside its target (less than ``below_m`` above it and more than
    ``beyond_m`` from it sideways, in the master's frame, z up), the velocity f(x) gains
    ``gain * |f(x)| * w(x) * P(x) e_z``: an upward push made orthogonal to x (``P(x) = I - x x^T
    / |x|^2``), with ``w`` rising linearly from 0 to 1 over ``width_m`` past each threshold. It
    turns the hand's direction from the target upwards on the sphere it is on, and leaves
    ``x^T x_dot`` as the learned field has it: the learned master decreases ``V = |x|^2``
    everywhere but at the target (SEDS), so the lifted one does too, and it keeps the same
    single attractor. After a late target jump the hand, at the object's height, then goes
    over the object instead of straight at it. ``gain`` 0 is the learned field unchanged.
    """

    gain: float = 0.0
    below_m: float = 0.03
    beyond_m: float = 0.02
    width_m: float = 0.01

    def __post_init__(self):
        for name in ("gain", "below_m", "beyond_m", "width_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise ParameterError(f"rise {name} must be a number, got {value!r}")
            if not (math.isfinite(value) and (value > 0 if name == "width_m" else value >= 0)):
                raise ParameterError(
                    f"rise {name} must be a finite number {'> 0' if name == 'width_m' else '>= 0'}, got {value}"
                )
            object.__setattr__(self, name, float(value))

    def weight(self, x: np.ndarray) -> float:
        """Where the lift acts: 1 low beside the target, 0 above ``below_m`` or within ``beyond_m`` sideways."""
        low = min(1.0, max(0.0, (self.below_m - float(x[2])) / self.width_m))
        side = min(1.0, max(0.0, (math.hypot(float(x[0]), float(x[1])) - self.beyond_m) / self.width_m))
        return low * side

    def apply(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The lifted velocity at master state ``x`` (3-D, the target at 0) from the learned one ``v``."""
        if self.gain == 0.0 or x.shape != (3,):
            return v
        w = self.weight(x)
        r2 = float(x.dot(x))
        if w == 0.0 or r2 == 0.0:
            return v
        up = -(float(x[2]) / r2) * x
        up[2] += 1.0  # e_z with its component along x taken out
        return v + (self.gain * w * math.sqrt(float(v.dot(v)))) * up


@dataclass(frozen=True)
class CouplingParams:
    """Parameters of a reproduction.

    Attributes:
        alpha: Speed of the slave's reaction (> 0).
        beta: Amplitude of the slave's reaction (> 0).
        dt: Time step [s] (> 0).
        epsilon: Convergence threshold on ||xi_dot|| (> 0).
        speed_scale: The master DS's velocity is scaled by this (> 0): a faster or slower
            reach along the same learned field, still globally stable.
        rise: The lift of the master's velocity low beside the target (:class:`Rise`; its
            default, gain 0, is the learned field unchanged).
    """

    alpha: float = 1.0
    beta: float = 1.0
    dt: float = 0.01
    epsilon: float = 1e-3
    speed_scale: float = 1.0
    rise: Rise = field(default_factory=Rise)

    def __post_init__(self):
        if not isinstance(self.rise, Rise):
            raise ParameterError(f"rise must be a Rise, got {self.rise!r}")
        for name in ("alpha", "beta", "dt", "epsilon", "speed_scale"):
            value = getattr(self, name)
            if type(value) is float and 0.0 < value < math.inf:  # the common case, checked cheaply
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise ParameterError(f"{name} must be a number > 0, got {value!r}")
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be a finite number > 0, got {value}")
            object.__setattr__(self, name, float(value))


@dataclass(frozen=True)
class CDSState:
    """The state of a CDS in the goal frames of its grasp.

    Attributes:
        xi_m: Master state, shape (d_m,).
        xi_s: Slave states, one array per slave.
        xi_m_dot: Master velocity of the last step.
        xi_s_dot: Slave velocities of the last step (before the alpha boost).
        xi_s_tilde: The inferred slave states of the last step.
        t: Time since the start [s].
        converged: Both velocities below epsilon at the last step.
    """

    xi_m: np.ndarray
    xi_s: tuple[np.ndarray, ...]
    xi_m_dot: np.ndarray | None = None
    xi_s_dot: tuple[np.ndarray, ...] | None = None
    xi_s_tilde: tuple[np.ndarray, ...] | None = None
    t: float = 0.0
    converged: bool = False

    @classmethod
    def initial(cls, xi_m, xi_s) -> CDSState:
        """A state at rest: the given positions, zero velocities."""
        xi_m = np.array(xi_m, dtype=float).reshape(-1)
        xi_s = tuple(np.array(s, dtype=float).reshape(-1) for s in xi_s)
        return cls(xi_m, xi_s, np.zeros_like(xi_m), tuple(np.zeros_like(s) for s in xi_s), None, 0.0, False)


def check_state(model: CDSModel, state: CDSState) -> None:
    """Raise if ``state`` does not fit ``model`` or holds NaN/inf."""
    xi_s = state.xi_s
    if (
        state.xi_m.shape != model._shapes[0]
        or len(xi_s) != len(model.slaves)
        or any(x.shape != shape for x, shape in zip(xi_s, model._shapes[1:], strict=False))
    ):
        _explain_shapes(model, state)
    # One cheap test for every part: a sum of finite entries is finite unless it
    # overflows, so only a non-finite sum needs the entry-wise check.
    total = float(state.xi_m.sum()) + sum(float(x.sum()) for x in xi_s)
    if not math.isfinite(total) and not (np.all(np.isfinite(state.xi_m)) and all(np.all(np.isfinite(x)) for x in xi_s)):
        raise DataError("the CDS state holds NaN or inf")


def _explain_shapes(model: CDSModel, state: CDSState) -> None:
    if state.xi_m.shape != (model.master.n_dims,):
        raise ShapeError(f"xi_m must have shape ({model.master.n_dims},), got {state.xi_m.shape}")
    if len(state.xi_s) != len(model.slaves):
        raise ShapeError(
            f"the model has {len(model.slaves)} slave(s) {list(model.slave_names)}, the state has {len(state.xi_s)}"
        )
    for s, x in zip(model.slaves, state.xi_s, strict=True):
        if x.shape != (s.n_dims,):
            raise ShapeError(f"slave {s.name!r} state must have shape ({s.n_dims},), got {x.shape}")


def step(
    model: CDSModel,
    state: CDSState,
    params: CouplingParams,
    *,
    coupled: bool = True,
    xi_m_measured: np.ndarray | None = None,
    object_offset: np.ndarray | None = None,
) -> CDSState:
    """One tick of Algorithm 1 (coupled) or of the uncoupled baseline.

    Args:
        model: The grasp's CDS.
        state: The current state.
        params: alpha, beta, dt, epsilon.
        coupled: False runs every sub-system on its own DS with no inference (the
            paper's baseline), from the same models.
        xi_m_measured: When given, the master state is measured (closed loop on the
            real hand) instead of taken from ``state``; the step still commands
            xi_m + xi_m_dot dt.
        object_offset: Where the object is relative to the target, in the master's
            frame, when they differ: the hand goes to the target (say, the point
            where it intercepts a falling object) while the slaves are inferred from
            Psi(xi_m - object_offset), the hand's offset from the object itself (the
            paper's ball catch, Sec. V). None (the default) is Algorithm 1 as it
            stands: the object is at the target.

    Returns the next state; raises ShapeError or DataError for a state, measurement or
    offset that does not fit the model.
    """
    check_state(model, state)
    xi_m = state.xi_m if xi_m_measured is None else _measured(xi_m_measured, state.xi_m.shape)
    dt = params.dt
    # Increment master.
    xi_m_dot = model.master.velocity_one(xi_m)
    if params.rise.gain:
        xi_m_dot = params.rise.apply(xi_m, xi_m_dot)
    if params.speed_scale != 1.0:
        xi_m_dot = params.speed_scale * xi_m_dot
    xi_m_next = xi_m + dt * xi_m_dot
    spans = model._spans
    x = np.concatenate(state.xi_s) if len(spans) > 1 else state.xi_s[0]
    tilde = seen = None
    if coupled:
        seen = xi_m_next if object_offset is None else xi_m_next - _offset(object_offset, xi_m.shape)
        # Infer slave (all slaves at once), then increment slave with alpha and beta.
        tilde = _inferred(model, seen)
        if not is_explicit(params.alpha, params.beta, dt, model._lipschitz):  # large gains: stable implicit steps
            return _step_per_slave(model, state, params, xi_m_next, xi_m_dot, tilde, seen)
        z = x - tilde
        z *= params.beta
        v = model._stacked_dynamics.predict_one(z)
        x_next = x + (params.alpha * dt) * v
    else:
        v = model._stacked_dynamics.predict_one(x)
        x_next = x + dt * v
    return _stacked_state(model, state, params, xi_m_next, xi_m_dot, x_next, v, tilde, seen)


def _stacked_state(model: CDSModel, state, params, xi_m_next, xi_m_dot, x_next, v, tilde, seen) -> CDSState:
    """The next state from the stacked slaves' increment (``x_next``, velocity ``v``).

    A velocity that overflowed takes the guarded per-mixture path instead.
    """
    speeds = model._slave_sums.dot(v * v).tolist()  # ||xi_s_dot||^2 per slave
    if not math.isfinite(sum(speeds)):
        return _step_per_slave(model, state, params, xi_m_next, xi_m_dot, tilde, seen)
    eps2 = params.epsilon**2
    spans = model._spans
    return CDSState(
        xi_m_next,
        tuple(map(x_next.__getitem__, spans)),
        xi_m_dot,
        tuple(map(v.__getitem__, spans)),
        None if tilde is None else tuple(map(tilde.__getitem__, spans)),
        state.t + params.dt,
        float(xi_m_dot @ xi_m_dot) < eps2 and max(speeds) < eps2,
    )


def _inferred(model: CDSModel, seen: np.ndarray) -> np.ndarray:
    """E[xi_s | Psi(seen)] of every slave at once (stacked)."""
    scalar = model.coupling.scalar
    if scalar is not None:
        return model._stacked_inference.predict_scalar(min(scalar(seen), model.psi_max))  # a norm: >= 0
    return model._stacked_inference.predict_one(model.psi(seen))


def _measured(xi_m_measured, shape: tuple) -> np.ndarray:
    """The measured master state, checked against the state's ``shape``."""
    xi_m = np.asarray(xi_m_measured, dtype=float).reshape(-1)
    if xi_m.shape != shape or not all_finite(xi_m):
        raise DataError(f"measured xi_m must be finite with shape {shape}, got {xi_m}")
    return xi_m


def _offset(object_offset, shape: tuple) -> np.ndarray:
    """The object's offset from the target, checked against the master's ``shape``."""
    offset = np.asarray(object_offset, dtype=float).reshape(-1)
    if offset.shape != shape or not all_finite(offset):
        raise DataError(f"object_offset must be finite with shape {shape}, got {offset}")
    return offset


def _step_per_slave(model, state, params, xi_m_next, xi_m_dot, tilde, seen) -> CDSState:
    """The slaves of one step one by one, each with the guarded GMR and its stable increment.

    Used when the gains call for the linearly implicit increment and when the stacked
    query overflowed; ``tilde`` is the stacked inference at Psi(``seen``) (both None when
    uncoupled).
    """
    eps = params.epsilon
    converged = math.sqrt(xi_m_dot @ xi_m_dot) < eps
    new_s, new_v, tildes = [], [], []
    for s, x, sp in zip(model.slaves, state.xi_s, model._spans, strict=True):
        if tilde is not None:
            t = tilde[sp]
            if not all_finite(t):
                t = s.inference.predict(model.coupling(seen)[None, :])[0]
            x_next, v = s.increment(x, t, params.alpha, params.beta, params.dt)
            tildes.append(t)
        else:
            v = s.dynamics.velocity_one(x)
            x_next = x + v * params.dt
        new_s.append(x_next)
        new_v.append(v)
        converged = converged and math.sqrt(v @ v) < eps
    return CDSState(
        xi_m_next,
        tuple(new_s),
        xi_m_dot,
        tuple(new_v),
        tuple(tildes) if tildes else None,
        state.t + params.dt,
        converged,
    )


@dataclass
class Trajectory:
    """A recorded reproduction: arrays over ticks."""

    t: np.ndarray
    xi_m: np.ndarray
    xi_s: list[np.ndarray]
    xi_m_dot: np.ndarray
    xi_s_dot: list[np.ndarray]
    xi_s_tilde: list[np.ndarray] | None
    converged_at: int | None


def rollout(
    model: CDSModel,
    state: CDSState,
    params: CouplingParams,
    n_steps: int,
    *,
    coupled: bool = True,
    stop_at_convergence: bool = True,
    perturb=None,
) -> Trajectory:
    """Run :func:`step` up to ``n_steps`` times and record every state.

    Args:
        model: The CDS.
        state: The initial state.
        params: alpha, beta, dt, epsilon.
        n_steps: Maximum number of ticks.
        coupled: False runs the uncoupled baseline.
        stop_at_convergence: Stop at the first converged tick.
        perturb: Optional ``perturb(i, state) -> state`` called before each step
            (the "if perturbation" branch of Algorithm 1: move xi_m, change params...).
            It may return ``(state, params)`` to change alpha and beta too.
    """
    states = [state]
    converged_at = None
    for i in range(int(n_steps)):
        if perturb is not None:
            out = perturb(i, state)
            if isinstance(out, tuple):
                state, params = out
            else:
                state = out
            states[-1] = state
        state = step(model, state, params, coupled=coupled)
        states.append(state)
        if state.converged and converged_at is None:
            converged_at = i + 1
            if stop_at_convergence:
                break
    n_slaves = len(model.slaves)
    zeros = [np.zeros(s.n_dims) for s in model.slaves]
    return Trajectory(
        t=np.array([s.t for s in states]),
        xi_m=np.array([s.xi_m for s in states]),
        xi_s=[np.array([s.xi_s[j] for s in states]) for j in range(n_slaves)],
        xi_m_dot=np.array([s.xi_m_dot if s.xi_m_dot is not None else np.zeros_like(s.xi_m) for s in states]),
        xi_s_dot=[
            np.array([s.xi_s_dot[j] if s.xi_s_dot is not None else zeros[j] for s in states]) for j in range(n_slaves)
        ],
        xi_s_tilde=(
            [
                np.array([s.xi_s_tilde[j] if s.xi_s_tilde else np.full(model.slaves[j].n_dims, np.nan) for s in states])
                for j in range(n_slaves)
            ]
            if coupled
            else None
        ),
        converged_at=converged_at,
    )
