"""The paper's alpha/beta figures on the robot's learned grasp (``cds figures --model M --demos D``).

- ``alpha_beta_profile.png``: the fit cost over (log alpha, log beta) on three perturbed
  demonstrations, with lines of constant alpha beta. A valley along them means that
  only the gain alpha beta is identifiable (see :mod:`~cds_service.cds.alpha_beta`).
- ``fig5_robot.png``: the paper's Fig. 5 on the learned ``power_palm_down`` grasp. These
  are kinematic rollouts of the CDS, with a target jump in the closing phase, sweeping
  alpha at beta = 1, beta at alpha = 1, and beta at a fixed gain alpha beta = 1 (beta's
  own effect: the curves coincide where only the gain counts), the last also on
  ``power_palm_up``, whose slave bends at the errors of its recorded perturbed trials. The plots show the index proximal joint and
  the thumb-index tip distance (the robot's forward kinematics), against the time from
  the jump.
- ``fig8_robot.png``: the paper's Fig. 8. It shows the index proximal angle through the
  perturbed demonstrations, aligned on the onset, as a mean with a +-1 SD band. Beside
  it are the CDS's inferred angle (the master closed on each recording) and the CDS
  reproduction at the gains the grasp set predicts.
- ``fig9_robot.png``: the paper's Fig. 9. It shows the fitted gain and beta against the
  hand speed before the jump, held-out trials marked, with the lines the grasp set uses.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from ..errors import ParameterError
from ..kinematics.profile import load_profile

__all__ = ["write_robot_figures", "kinematic_jump", "sweep_top", "HandAperture", "INDEX_PROXIMAL"]

#: The motor the iCub's figures plot (its index proximal: the one driving the profile's re-opening joint).
INDEX_PROXIMAL = load_profile().arm().reopen_motor
_GRASP = "power_palm_down"
#: The grasp of the synthetic set whose finger slave bends at the errors of its recorded
#: perturbed trials (beta's own effect 537-817 mrad on make demo's, against 0.0 on the other
#: two). Its Fig. 5 column shows whether it also bends where the robot's own reaction goes.
_BENDING_GRASP = "power_palm_up"


class HandAperture:
    """The pinch aperture [m] of one hand from its finger motors (the profile's measure, pinocchio forward kinematics)."""

    def __init__(self, profile=None, side: str = ""):
        import pinocchio as pin

        from ..kinematics.robot_model import resolved_urdf_text

        self._pin = pin
        prof = load_profile(profile)
        self.arm = prof.arm(side)
        self.model = pin.buildModelFromXML(resolved_urdf_text(prof))
        self.data = self.model.createData()
        self._q_idx = [self.model.joints[self.model.getJointId(n)].idx_q for n in self.arm.hand.joints]

    def __call__(self, motors) -> float:
        """The aperture [m] at finger motors ``motors``, shape (n_motors,)."""
        q = self._pin.neutral(self.model)
        q[self._q_idx] = self.arm.hand.to_joints(np.asarray(motors, float))
        self._pin.framesForwardKinematics(self.model, self.data, q)

        def pose(link: str):
            T = self.data.oMf[self.model.getFrameId(link, self._pin.BODY)]  # a joint may share a link's name
            return T.translation, T.rotation

        return self.arm.aperture.measure("pinch", pose)


def kinematic_jump(
    grasp_set, trial, alpha: float, beta: float, dt: float = 0.01, jump_at_m: float = 0.03, grasp: str = _GRASP
):
    """A CDS rollout of ``grasp`` from ``trial``'s start, the target jumping 8 cm sideways when the hand is ``jump_at_m`` away.

    From the jump on the slave runs at (alpha, beta) (explicit step kept: the gains must
    satisfy alpha beta dt L <= 0.5). Returns (time from the jump [s], finger motors (n, 9)).
    """
    import dataclasses

    from ..cds.grasp_set import CDSController
    from ..cds.model import is_explicit

    ctrl = CDSController(grasp_set, grasp, dt=dt, explicit_step=False)
    ctrl.reset(
        trial.hand_pos[0], _rot(trial.hand_quat[0]), trial.fingers[0], trial.target_pos[0], _rot(trial.target_quat[0])
    )
    if not is_explicit(alpha, beta, dt, ctrl.model.cds._lipschitz):
        raise ParameterError(
            f"alpha {alpha} and beta {beta} break the explicit step at dt {dt} (alpha beta dt L > 0.5)"
        )
    t, fingers, t_jump = [], [], None
    for k in range(int(4.0 / dt)):
        hand, _, q = ctrl.physical()
        if t_jump is None and np.linalg.norm(hand - trial.target_pos[0]) < jump_at_m:
            t_jump = k * dt
            ctrl.set_target(trial.target_pos[0] + np.array([0.0, 0.08, 0.0]))
            ctrl.params = dataclasses.replace(ctrl.params, alpha=alpha, beta=beta)
        t.append(k * dt)
        fingers.append(q)
        ctrl.tick()
    if t_jump is None:
        raise ParameterError(f"the hand never came within {jump_at_m} m of the target: no jump")
    return np.array(t) - t_jump, np.array(fingers)


def sweep_top(grasp_set, dt: float = 0.01) -> float:
    """The largest alpha (or beta, the other at 1) of the Fig. 5 sweep: 4, or less where the step would not be explicit."""
    from ..cds.model import EXPLICIT_STEP_LIMIT

    lipschitz = grasp_set[_GRASP].cds._lipschitz
    return min(4.0, 0.95 * EXPLICIT_STEP_LIMIT / (dt * lipschitz))


def _rot(quat):
    from ..cds.rotations import quat_to_matrix

    return quat_to_matrix(np.asarray(quat, float))


def write_robot_figures(grasp_set, trials, out_dir, profile=None) -> list[Path]:
    """Write the four figures (see the module docstring) of ``profile``'s hand (default: the iCub's) to ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")

    from .figures import figure_saver

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    save = figure_saver(out, paths)
    gm = grasp_set[_GRASP]
    perturbed = sorted((t for t in trials if t.perturbed and t.grasp == _GRASP), key=lambda t: t.name)
    unperturbed = [t for t in trials if not t.perturbed and t.grasp == _GRASP]
    if perturbed:
        save(_profile_figure(gm, perturbed), "alpha_beta_profile.png")
    if unperturbed:
        save(_fig5_robot(grasp_set, trials, unperturbed, profile), "fig5_robot.png")
    if perturbed:
        save(_fig8_robot(grasp_set, gm, perturbed, load_profile(profile).arm().reopen_motor), "fig8_robot.png")
    if grasp_set.alpha_beta.trials:
        save(_fig9_robot(grasp_set), "fig9_robot.png")
    return paths


def _profile_figure(gm, perturbed):
    """The fit cost's profile over (log alpha, log beta)."""
    import matplotlib.pyplot as plt

    from ..cds.alpha_beta import cost_profile, reaction_data

    grid = np.linspace(math.log(0.1), math.log(10.0), 25)
    fig, axes = plt.subplots(1, min(3, len(perturbed)), figsize=(4.2 * min(3, len(perturbed)), 3.8), squeeze=False)
    for ax, tr in zip(axes[0], perturbed[:3], strict=False):
        data = reaction_data(gm, tr)
        C = cost_profile(data, grid, grid)
        im = ax.contourf(grid, grid, np.log10(np.sqrt(C)), levels=20, cmap="viridis")
        for c in (0.25, 1.0, 4.0):
            ax.plot(grid, math.log(c) - grid, "w--", lw=0.8)
        ax.set(xlabel="log beta", ylabel="log alpha", title=f"{tr.name}", xlim=grid[[0, -1]], ylim=grid[[0, -1]])
        fig.colorbar(im, ax=ax, label="log10 RMS finger error [rad]")
    fig.suptitle(
        "Fit cost over (alpha, beta): constant along alpha beta = c (dashed; blank: beyond the explicit step)",
        fontsize=9,
    )
    return fig


def _fig5_robot(grasp_set, trials, unperturbed, profile=None):
    """Fig. 5 on the robot: sweep alpha at beta = 1, beta at alpha = 1, and beta at a fixed gain.

    At c = alpha beta = 1 (alpha = 1 / beta) the sweep shows beta's own effect, none where only c counts.
    """
    import matplotlib.pyplot as plt

    from ..cds.alpha_beta import ALPHA_BETA_MAX

    aperture = HandAperture(profile)
    motor = aperture.arm.reopen_motor
    top = sweep_top(grasp_set)
    values = (top / 8, top / 4, top / 2, top)
    fixed_c = tuple(b for b in (0.3, 0.6, 1.0, 1.6) if 1.0 / b <= ALPHA_BETA_MAX)
    sweeps = [
        (_GRASP, unperturbed[0], "alpha", "beta = 1", [((v, 1.0), f"alpha = {v:.2g}") for v in values]),
        (_GRASP, unperturbed[0], "beta", "alpha = 1", [((1.0, v), f"beta = {v:.2g}") for v in values]),
        (_GRASP, unperturbed[0], "beta", "c = 1", [((1.0 / b, b), f"beta = {b:.2g}") for b in fixed_c]),
    ]
    # The slave that bends at its recorded trials' errors, when the set has one: does beta act
    # on its own in the robot's reaction, where the fingers stay near the inferred posture?
    bending = next((t for t in trials if not t.perturbed and t.grasp == _BENDING_GRASP), None)
    if bending is not None and _BENDING_GRASP in grasp_set.names:
        runs = [((1.0 / b, b), f"beta = {b:.2g}") for b in fixed_c]
        sweeps.append((_BENDING_GRASP, bending, "beta", "c = 1", runs))
    fig, axes = plt.subplots(2, len(sweeps), figsize=(4.7 * len(sweeps), 6), sharex=True, squeeze=False)
    for col, (grasp, start, name, fixed, runs) in enumerate(sweeps):
        peaks = []
        for (a, b), label in runs:
            t, f = kinematic_jump(grasp_set, start, a, b, grasp=grasp)
            keep = (t >= -0.2) & (t <= 1.2)
            ap = np.array([1000 * aperture(q) for q in f[keep]])
            peaks.append(ap[t[keep] >= 0].max())
            axes[0, col].plot(t[keep], np.degrees(f[keep, motor]), label=label)
            axes[1, col].plot(t[keep], ap, label=label)
        axes[0, col].set_title(
            f"{grasp}: sweep {name} ({fixed})\npeak aperture after the jump {min(peaks):.1f}-{max(peaks):.1f} mm",
            fontsize=9,
        )
        axes[0, col].set_ylabel("index proximal [deg]")
        axes[1, col].set_ylabel("thumb-index tip distance [mm]")
        axes[1, col].set_xlabel("time from the target jump [s]")
        for ax in axes[:, col]:
            ax.axvline(0.0, color="r", lw=1)
            ax.legend(fontsize=7)
    fig.suptitle("Fig. 5 on the robot: kinematic CDS rollouts, target jump 3 cm from the target")
    return fig


def _fig8_robot(grasp_set, gm, perturbed, motor: int = INDEX_PROXIMAL):
    """Fig. 8: the inferred angle against the recorded one through the perturbation."""
    import matplotlib.pyplot as plt

    from ..cds.alpha_beta import mean_speed_before
    from ..cds.goal_frame import goal_frame_trial

    cds = gm.cds
    j = cds.slave_names.index("fingers")
    slave = cds.slave("fingers")
    span = np.arange(-0.4, 1.0, 0.02)
    rec, inf, rep = [], [], []
    for tr in perturbed:
        t, xi_m, xi_f, _ = goal_frame_trial(tr, gm.final_fingers, gm.palm_rotation)
        rel = t - tr.onset_time
        dt = float(np.mean(np.diff(t)))
        tilde = np.array([cds.infer(x)[j] for x in xi_m])
        alpha, beta = grasp_set.alpha_beta.predict(mean_speed_before(tr))
        x = xi_f[tr.onset_index].copy()
        run = np.full_like(xi_f, np.nan)
        run[tr.onset_index] = x
        for i in range(tr.onset_index + 1, len(t)):
            x, _ = slave.increment(x, tilde[i], alpha, beta, dt)
            run[i] = x
        base = gm.final_fingers[motor]
        rec.append(np.interp(span, rel, base + xi_f[:, motor], left=np.nan, right=np.nan))
        inf.append(np.interp(span, rel, base + tilde[:, motor], left=np.nan, right=np.nan))
        rep.append(np.interp(span, rel, base + run[:, motor], left=np.nan, right=np.nan))
    rec, inf, rep = (np.degrees(np.array(v)) for v in (rec, inf, rep))
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    m, sd = _nanmean(rec), _nanstd(rec)
    ax.fill_between(span, m - sd, m + sd, color="tab:gray", alpha=0.3, label="demonstrations, mean +- 1 SD")
    ax.plot(span, m, color="k", lw=1.5, label="demonstrations, mean")
    ax.plot(span, _nanmean(inf), "--", color="tab:blue", label="CDS inferred (master on the recording)")
    ax.plot(span, _nanmean(rep), color="tab:orange", label="CDS reproduction at the predicted gains")
    ax.axvline(0.0, color="r", lw=1)
    ax.set(xlabel="time from the target jump [s]", ylabel="index proximal [deg]")
    ax.set_title(f"Fig. 8 on {_GRASP}: {len(perturbed)} perturbed demonstrations", fontsize=9)
    ax.legend(fontsize=7)
    return fig


def _fig9_robot(grasp_set):
    """Fig. 9: the fitted gains against the speed before the jump."""
    import matplotlib.pyplot as plt

    rows = grasp_set.alpha_beta.trials
    ab = grasp_set.alpha_beta
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, key, fit in ((axes[0], "gain", ab.gain_vs_speed), (axes[1], "beta", ab.beta_vs_speed)):
        for held, marker in ((False, "o"), (True, "x")):
            sel = [r for r in rows if bool(r.get("held_out")) == held and (key == "gain" or r["beta_identified"])]
            ax.plot([r["mean_speed"] for r in sel], [r[key] for r in sel], marker, ls="none",
                    label=("held out" if held else "fitted") + f" ({len(sel)})")  # fmt: skip
        if fit is not None and fit.n:
            xs = np.linspace(fit.x_min, fit.x_max, 10)
            ax.plot(xs, [fit.predict(x) for x in xs], "k-", lw=1,
                    label=f"used: slope {fit.slope:.2f}, p {fit.p_value:.2g}")  # fmt: skip
        ax.set(xlabel="mean hand speed before the jump [m/s]", ylabel=key if key == "beta" else "c = alpha beta")
        ax.legend(fontsize=7)
    axes[0].set_title("the gain c (identifiable)", fontsize=9)
    axes[1].set_title("beta, on the trials that identify it", fontsize=9)
    return fig


def _nanmean(a) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # times no trial covers stay NaN
        return np.nanmean(a, axis=0)


def _nanstd(a) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanstd(a, axis=0)
