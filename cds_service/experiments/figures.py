"""``cds figures``: the paper's 2D example (Sec. III-B) as PNG figures (Figs. 3-7).

Master xi_x, slave xi_f, Psi = identity, learned from synthetic demonstrations
(:mod:`cds_service.demos.example2d`). A perturbation pushes xi_x away from the goal
(+0.15) at t = 0.6 s, as in the paper's Figs. 5 and 7.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cds.model import CDSState, CouplingParams, rollout
from ..demos.example2d import learn_example

__all__ = ["write_figures", "perturbed_run"]

PUSH = 0.15
PUSH_AT = 0.6  # [s]
DT = 0.02


def _ellipses(ax, gmm, dims, color):
    from matplotlib.patches import Ellipse

    for mu, cov in zip(gmm.means[:, dims], gmm.covariances[np.ix_(range(gmm.n_components), dims, dims)], strict=True):
        w, v = np.linalg.eigh(cov)
        angle = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
        ax.add_patch(
            Ellipse(mu, 4 * np.sqrt(w[1]), 4 * np.sqrt(w[0]), angle=angle, fc=color, ec="k", alpha=0.35, lw=0.8)
        )


def perturbed_run(model, alpha=1.0, beta=1.0, coupled=True, start=(0.3, -0.9), push=PUSH, push_at=PUSH_AT, n=250):
    """A reproduction from ``start`` with xi_x pushed by ``push`` at ``push_at`` seconds."""
    params = CouplingParams(alpha=alpha, beta=beta, dt=DT)
    k_push = int(round(push_at / DT))

    def perturb(i, s):
        if push and i == k_push:
            return CDSState(s.xi_m + push, s.xi_s, s.xi_m_dot, s.xi_s_dot, s.xi_s_tilde, s.t, False)
        return s

    return rollout(
        model,
        CDSState.initial([start[0]], [[start[1]]]),
        params,
        n,
        coupled=coupled,
        stop_at_convergence=False,
        perturb=perturb,
    )


def figure_saver(out: Path, paths: list):
    """A ``save(fig, name)`` that writes ``fig`` to ``out / name``, closes it and appends the path to ``paths``."""
    import matplotlib.pyplot as plt

    def save(fig, name):
        p = out / name
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths.append(p)

    return save


def write_figures(out_dir, random_state=0) -> list[Path]:
    """Write fig3..fig7 PNGs to ``out_dir``; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model, _, (times, xs, fs) = learn_example(random_state)
    paths: list[Path] = []
    save = figure_saver(out, paths)
    save(_fig3(model, times, xs, fs), "fig3_gmms.png")
    save(_fig4(model, xs, fs), "fig4_reproductions.png")
    save(_fig5(model), "fig5_alpha_beta.png")
    save(_fig6(model), "fig6_streamlines.png")
    save(_fig7(model), "fig7_coupled_vs_uncoupled.png")
    return paths


def _fig3(model, times, xs, fs):
    """Fig. 3: Demonstrations and the three GMMs."""
    import matplotlib.pyplot as plt

    master, slave = model.master, model.slaves[0]
    fig, ax = plt.subplots(1, 4, figsize=(15, 3.6))
    vx = [np.gradient(x[:, 0], t) for t, x in zip(times, xs, strict=True)]
    vf = [np.gradient(f[:, 0], t) for t, f in zip(times, fs, strict=True)]
    for x, f in zip(xs, fs, strict=True):
        ax[0].plot(x[:, 0], f[:, 0], "r.-", ms=2, lw=0.6)
    ax[0].set(title="(a) demonstrations", xlabel=r"$\xi_x$", ylabel=r"$\xi_f$")
    for x, v in zip(xs, vx, strict=True):
        ax[1].plot(x[:, 0], v, "r.", ms=2)
    _ellipses(ax[1], master.to_gmm(), [0, 1], "tab:green")
    ax[1].set(title=r"(b) master $P(\xi_x, \dot\xi_x)$", xlabel=r"$\xi_x$", ylabel=r"$\dot\xi_x$")
    for x, f in zip(xs, fs, strict=True):
        ax[2].plot(x[:, 0], f[:, 0], "r.", ms=2)
    _ellipses(ax[2], slave.inference_gmm.gmm, [0, 1], "tab:blue")
    grid = np.linspace(0, 0.4, 100)[:, None]
    ax[2].plot(grid[:, 0], slave.inference.predict(grid)[:, 0], "b-", lw=2, label=r"$E[\xi_f|\xi_x]$")
    ax[2].plot([0], [0], "k*", ms=10)
    ax[2].legend(fontsize=8)
    ax[2].set(title=r"(c) inference $P(\xi_x, \xi_f)$", xlabel=r"$\xi_x$", ylabel=r"$\tilde\xi_f$")
    for f, v in zip(fs, vf, strict=True):
        ax[3].plot(f[:, 0], v, "r.", ms=2)
    _ellipses(ax[3], slave.dynamics.to_gmm(), [0, 1], "tab:purple")
    ax[3].set(title=r"(d) slave $P(\xi_f, \dot\xi_f)$", xlabel=r"$\xi_f$", ylabel=r"$\dot\xi_f$")
    fig.suptitle("Fig. 3: the three GMMs of the 2D example (synthetic demonstrations)")
    return fig


def _fig4(model, xs, fs):
    """Fig. 4: Reproductions with a perturbation, several alpha."""
    import matplotlib.pyplot as plt

    grid = np.linspace(0, 0.4, 100)[:, None]
    slave = model.slaves[0]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for x, f in zip(xs, fs, strict=True):
        ax.plot(x[:, 0], f[:, 0], color="0.8", lw=1)
    ax.plot(grid[:, 0], slave.inference.predict(grid)[:, 0], "b-", lw=2, label=r"$\tilde\xi_f(\xi_x)$")
    for a, c in zip([0.3, 1.0, 3.0, 10.0], ["tab:orange", "tab:green", "tab:red", "k"], strict=True):
        tr = perturbed_run(model, alpha=a)
        ax.plot(tr.xi_m[:, 0], tr.xi_s[0][:, 0], "--", color=c, lw=1.5, label=rf"$\alpha$={a}")
    ax.plot([0], [0], "k*", ms=12)
    ax.set(
        title=r"Fig. 4: reproductions, push of $\xi_x$ at 0.6 s, several $\alpha$", xlabel=r"$\xi_x$", ylabel=r"$\xi_f$"
    )
    ax.legend(fontsize=8)
    return fig


def _fig5(model):
    """Fig. 5: xi_f against time around the perturbation, for alpha and for beta."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4))
    for a in [0.5, 1.0, 2.0, 5.0]:
        tr = perturbed_run(model, alpha=a)
        ax[0].plot(tr.t, tr.xi_s[0][:, 0], label=rf"$\alpha$={a}")
    for b in [0.5, 1.0, 2.0, 5.0]:
        tr = perturbed_run(model, beta=b)
        ax[1].plot(tr.t, tr.xi_s[0][:, 0], label=rf"$\beta$={b}")
    for a_, title in zip(
        ax,
        [r"speed of re-opening grows with $\alpha$ ($\beta$=1)", r"amplitude grows with $\beta$ ($\alpha$=1)"],
        strict=True,
    ):
        a_.axvline(PUSH_AT, color="r")
        a_.set(title=title, xlabel="t [s]", ylabel=r"$\xi_f$", xlim=(0, 3))
        a_.legend(fontsize=8)
    fig.suptitle(r"Fig. 5: $\xi_f$ around a perturbation (red line: $\xi_x$ pushed away from the goal)")
    return fig


def _fig6(model):
    """Fig. 6: Streamlines of the coupled system in the (xi_x, xi_f) plane."""
    import matplotlib.pyplot as plt

    grid = np.linspace(0, 0.4, 100)[:, None]
    master, slave = model.master, model.slaves[0]
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    gx, gf = np.meshgrid(np.linspace(-0.05, 0.45, 40), np.linspace(-1.3, 0.2, 40))
    for a_, alpha in zip(ax, [0.5, 5.0], strict=True):
        U, W = np.zeros_like(gx), np.zeros_like(gx)
        for i in np.ndindex(gx.shape):
            x = np.array([gx[i]])
            U[i] = master.velocity_one(x)[0]
            tilde = slave.inference.predict_one(x + U[i] * DT)
            W[i] = alpha * slave.dynamics.velocity_one(1.0 * (np.array([gf[i]]) - tilde))[0]
        a_.streamplot(gx, gf, U, W, density=1.3, color="tab:blue", linewidth=0.7)
        a_.plot(grid[:, 0], slave.inference.predict(grid)[:, 0], "r-", lw=1.5)
        a_.plot([0], [0], "k*", ms=12)
        a_.set(title=rf"$\alpha$ = {alpha}", xlabel=r"$\xi_x$", ylabel=r"$\xi_f$")
    fig.suptitle(
        r"Fig. 6: streamlines; larger $\alpha$ pulls the state faster onto the demonstrated $(\xi_x, \xi_f)$ relation (red)"
    )
    return fig


def _fig7(model):
    """Fig. 7: Coupled vs uncoupled."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    co, un = perturbed_run(model, coupled=True), perturbed_run(model, coupled=False)
    ax[0].plot(co.xi_m[:, 0], co.xi_s[0][:, 0], "b-", label="coupled")
    ax[0].plot(un.xi_m[:, 0], un.xi_s[0][:, 0], "b:", label="uncoupled")
    ax[0].plot([0], [0], "k*", ms=12)
    ax[0].set(title="(a) state space", xlabel=r"$\xi_x$", ylabel=r"$\xi_f$")
    ax[0].legend()
    for tr, ls, name in [(co, "-", "coupled"), (un, ":", "uncoupled")]:
        ax[1].plot(tr.t, tr.xi_m[:, 0], "g" + ls, label=rf"$\xi_x$ {name}")
        ax[1].plot(tr.t, tr.xi_s[0][:, 0], "m" + ls, label=rf"$\xi_f$ {name}")
    ax[1].axvline(PUSH_AT, color="r")
    ax[1].set(title="(b) against time", xlabel="t [s]", xlim=(0, 4))
    ax[1].legend(fontsize=8)
    fig.suptitle("Fig. 7: the same push with and without coupling")
    return fig
