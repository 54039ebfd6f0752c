"""Learning the three mixtures of a CDS from goal-frame demonstrations."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import DataError, ShapeError
from ..learning._checks import as_points, gmm_n_parameters
from ..learning.constrained import fit_origin_gmm
from ..learning.gmr import GMR
from ..learning.metrics import velocity_rmse
from ..learning.seds import StableDS, fit_seds
from .coupling import as_coupling
from .model import CDSModel, Slave

__all__ = ["finite_difference_velocities", "learn_cds", "fit_stable_ds"]


def finite_difference_velocities(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Velocities of a sampled trajectory by central finite differences, shape like ``x``."""
    t = np.asarray(t, float).reshape(-1)
    x = as_points(x, "x")
    if len(t) != len(x):
        raise ShapeError(f"t has {len(t)} samples but x has {len(x)}")
    if len(t) < 2:
        raise DataError("a trajectory needs at least 2 samples to take velocities")
    if np.any(np.diff(t) <= 0):
        raise DataError("time stamps must be strictly increasing")
    return np.gradient(x, t, axis=0)


def fit_stable_ds(
    trajectories: Sequence[tuple[np.ndarray, np.ndarray]],
    n_components=None,
    k_max: int = 8,
    random_state=0,
    max_iter: int = 300,
    stability_margin: float = 0.3,
    gain_penalty: float = 1e-4,
):
    """SEDS over goal-frame trajectories [(t, x)]: velocities by finite differences, attractor 0.

    K by BIC over 1..k_max on about 25 points per trajectory (see ``fit_seds``). The
    stability margin is 30 % of the data's own rate (``fit_seds`` uses 1 % for the
    LASA benchmark): far from the demonstrations a robot must still come back in
    seconds, not minutes, and that is what the margin bounds. Slaves in many
    dimensions (the iCub's 9 finger motors) are only constrained along the demonstrated
    manifold; without a firm floor their other directions settle in tens of seconds,
    and without the small ridge on the gains (``gain_penalty``) they grow stiff
    (hundreds of 1/s, seen on the 9-D finger slaves) beyond what a 200 Hz loop integrates.
    """
    xs, vs = [], []
    for t, x in trajectories:
        xs.append(as_points(x, "x"))
        vs.append(finite_difference_velocities(t, x))
    X, V = np.vstack(xs), np.vstack(vs)
    if n_components is not None:
        # With few demonstrations in many dimensions, fall back to the largest K the
        # joint EM initialisation can be fitted with (recorded in fit_info).
        d = X.shape[1]
        fits = [k for k in range(1, int(n_components) + 1) if gmm_n_parameters(k, 2 * d) <= len(X)]
        if not fits:
            raise DataError(f"{len(X)} samples are too few for even one component in {2 * d} dimensions")
        requested, n_components = n_components, fits[-1]
    stride = max(1, int(np.median([len(x) for x in xs]) // 25))
    model = fit_seds(
        X,
        V,
        n_components,
        objective="mse",
        k_range=range(1, k_max + 1),
        max_iter=max_iter,
        random_state=random_state,
        bic_stride=stride,
        stability_margin=stability_margin,
        gain_penalty=gain_penalty,
    )
    if n_components is not None and n_components != requested:
        model.fit_info["K_requested"] = int(requested)
    return model


def learn_cds(
    times: Sequence[np.ndarray],
    master: Sequence[np.ndarray],
    slaves: dict[str, Sequence[np.ndarray]],
    *,
    coupling="norm",
    k_master: int | None = None,
    k_inference: int = 4,
    k_slave: int | None = None,
    k_max: int = 8,
    random_state=0,
    max_iter: int = 300,
    stability_margin: float = 0.3,
    slave_margins: dict[str, float] | None = None,
    progress=None,
) -> tuple[CDSModel, dict]:
    """Learn a CDS from N goal-frame demonstrations.

    Args:
        times: Per trial, time stamps of shape (T_n,) [s].
        master: Per trial, xi_m of shape (T_n, d_m).
        slaves: Slave name -> per trial xi_s of shape (T_n, d_s).
        coupling: ``"norm"``, ``"identity"``, a Coupling or a callable with Psi(0) = 0.
        k_master: K of the master SEDS model (BIC over 1..k_max when None).
        k_inference: K of each inference model.
        k_slave: K of each slave SEDS model (BIC over 1..k_max when None).
        k_max: Largest K tried by BIC.
        random_state: Seed of every EM initialisation.
        max_iter: L-BFGS-B iterations per SEDS stage.
        stability_margin: Floor on every DS's contraction rate, relative to the data's own
            rate (see :func:`fit_stable_ds`); larger converges faster and fits less closely.
        slave_margins: Slave name -> its own margin in place of ``stability_margin`` (a robot
            profile's ``[learning]``: a gripper's one-motor slave, say).
        progress: Optional ``progress(message)`` for the long steps.

    Returns:
        The model and a report: K, fit seconds, velocity RMSE of each DS,
        inference RMSE, and the stability check of each DS.
    """
    coupling = as_coupling(coupling)
    n = len(times)
    if n == 0 or len(master) != n or any(len(v) != n for v in slaves.values()):
        raise ShapeError("times, master and every slave must hold the same (non-zero) number of trials")
    say = progress or (lambda _msg: None)
    report: dict = {"trials": n}

    fit = _Fit(times, k_max, random_state, max_iter, stability_margin, _margins(slave_margins, slaves))
    t0 = time.perf_counter()
    say("master DS (SEDS)")
    m_model = fit.stable_ds(master, k_master)
    xm = np.vstack(master)
    report["master"] = fit.ds_report(m_model, master, t0)
    psi = np.array([coupling(x) for x in xm])
    built = []
    for name, trials in slaves.items():
        slave, report[name] = fit.slave(name, trials, psi, k_inference, k_slave, say)
        built.append(slave)
    psi_max = float(np.linalg.norm(psi, axis=1).max())
    report["psi_max"] = psi_max
    return CDSModel(m_model, tuple(built), coupling, psi_max), report


def _margins(slave_margins: dict[str, float] | None, slaves: dict) -> dict[str, float]:
    """The slaves' own stability margins, each naming a slave of the model (ShapeError otherwise)."""
    margins = dict(slave_margins or {})
    unknown = sorted(set(margins) - set(slaves))
    if unknown:
        raise ShapeError(f"slave_margins names no slave of this model: {unknown}; the slaves are {sorted(slaves)}")
    return margins


@dataclass(frozen=True)
class _Fit:
    """How :func:`learn_cds` fits each DS of one model, and reports on it."""

    times: Sequence[np.ndarray]
    k_max: int
    random_state: object
    max_iter: int
    stability_margin: float
    slave_margins: dict[str, float]

    def stable_ds(self, trials: Sequence[np.ndarray], k: int | None, margin: float | None = None) -> StableDS:
        return fit_stable_ds(
            list(zip(self.times, trials, strict=True)), k, self.k_max, self.random_state, self.max_iter,
            self.stability_margin if margin is None else margin,
        )  # fmt: skip

    def slave(self, name: str, trials, psi: np.ndarray, k_inference: int, k_slave: int | None, say):
        """One slave's inference model P(Psi(xi_m), xi_s) and DS, and its report."""
        t0 = time.perf_counter()
        xs = np.vstack(trials)
        if len(xs) != len(psi):
            raise ShapeError(f"slave {name!r} has {len(xs)} samples in all, the master {len(psi)}")
        say(f"{name}: inference model (origin-constrained GMM)")
        inf = fit_origin_gmm(psi, xs, k_inference, random_state=self.random_state)
        gmr = GMR(inf.gmm, inf.input_dims, inf.output_dims)
        say(f"{name}: slave DS (SEDS)")
        model = self.stable_ds(trials, k_slave, self.slave_margins.get(name))
        report = {
            "K_inference": k_inference,
            "inference_rmse": float(np.sqrt(np.mean((gmr.predict(psi) - xs) ** 2))),
            "inference_at_zero": float(np.abs(gmr.predict(np.zeros((1, psi.shape[1])))).max()),
        }
        return Slave(name, inf, model), report | self.ds_report(model, trials, t0)

    def ds_report(self, model: StableDS, trials: Sequence[np.ndarray], t0: float) -> dict:
        """K, velocity RMSE against the demonstrations' finite differences, stability, seconds since ``t0``."""
        x = np.vstack(trials)
        v = np.vstack([finite_difference_velocities(t, xi) for t, xi in zip(self.times, trials, strict=True)])
        return {
            "K": model.n_components,
            "velocity_rmse": velocity_rmse(model.velocity(x), v),
            "stability": model.stability().as_dict(),
            "seconds": time.perf_counter() - t0,
        }
