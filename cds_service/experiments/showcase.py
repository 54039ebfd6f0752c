"""The learning showcase behind ``cds demo`` (until the closed-loop demo lands).

Learns a few LASA shapes with SEDS, prints the benchmark table (SEDS beside the
published SEDS figures and an unconstrained GMR), writes the model files and
streamline plots (PNG) of every learned system to the output folder.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..bench.lasa import format_table, run_lasa, write_json
from ..datasets.lasa import load_lasa_shape
from ..demos.format import DEFAULT_PERTURBED, DEFAULT_UNPERTURBED
from ..learning.serialization import load_model

__all__ = ["run_learning_showcase", "plot_streamlines"]


def plot_streamlines(ax, model, demos, title: str) -> None:
    """Streamlines of a 2-D DS, its demonstrations and reproductions from their starts."""
    pts = np.vstack([p for p, _ in demos])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.15 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 60), np.linspace(lo[1], hi[1], 60))
    v = model.velocity(np.column_stack([gx.ravel(), gy.ravel()]))
    speed = np.linalg.norm(v, axis=1).reshape(gx.shape)
    ax.streamplot(
        gx,
        gy,
        v[:, 0].reshape(gx.shape),
        v[:, 1].reshape(gx.shape),
        color=speed,
        cmap="Blues",
        density=1.2,
        linewidth=0.7,
        arrowsize=0.7,
    )
    for pos, _ in demos:
        ax.plot(pos[:, 0], pos[:, 1], "r.", ms=1.5)
        path = model.integrate(pos[0], 0.01, 3000, tol=0.1)
        ax.plot(path[:, 0], path[:, 1], "k-", lw=1.2)
    ax.plot(*model.attractor, "k*", ms=12)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def run_learning_showcase(out_dir, shapes=("Angle", "CShape", "Sine", "GShape"), map_fn=None) -> list[Path]:
    """Learn ``shapes`` (through ``map_fn``, see :func:`~cds_service.bench.lasa.run_lasa`), print the table, write models, JSON and PNGs; returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    models_dir = out / "models"
    out.mkdir(parents=True, exist_ok=True)
    print(f"cds demo: learning {len(shapes)} LASA shape(s) with SEDS -> {out}", flush=True)
    results = run_lasa(
        shapes,
        map_fn=map_fn,
        models_out=str(models_dir),
        progress=lambda r: print(f"  learned {r.shape:<12} K={r.K} in {r.fit_seconds:.1f} s", flush=True),
    )
    print()
    print(format_table(results))
    write_json(results, out / "lasa_metrics.json")

    written = []
    n = len(results)
    cols = min(n, 4)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax, r in zip(axes.ravel(), results, strict=False):
        model = load_model(models_dir / f"{r.shape}.json")
        train, test = load_lasa_shape(r.shape).split()
        plot_streamlines(ax, model, train + test, f"{r.shape} (K={r.K}), test RMSE {r.rmse_test:.2f}")
        single, sax = plt.subplots(figsize=(5, 5))
        plot_streamlines(sax, model, train + test, f"{r.shape}: SEDS, K={r.K}")
        path = out / f"streamlines_{r.shape}.png"
        single.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(single)
        written.append(path)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.suptitle("SEDS on LASA: streamlines (blue), demonstrations (red), reproductions (black)", fontsize=10)
    path = out / "lasa_streamlines.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    written.append(path)
    print(f"\nwrote {len(written)} plot(s), {len(results)} model file(s) and lasa_metrics.json to {out}")
    return written


def _finger_axis(prof, grasp: str) -> tuple[int, float, float, str]:
    """The plotted motor (the profile's re-opening one), its sign, display scale and unit.

    The sign makes the value grow as the hand closes; the unit is [deg] for radians, [mm] for metres.
    """
    arm = prof.arm()
    j = arm.reopen_motor
    posture = prof.grasps[grasp]
    sign = 1.0 if posture.closed[j] >= posture.open[j] else -1.0
    radians = float(arm.hand.ranges[j, 1] - arm.hand.ranges[j, 0]) > 0.5
    scale, unit = (math.degrees(1.0), "deg") if radians else (1000.0, "mm")
    return j, sign, scale, unit


def _jump_runs(grasp_set, grasp, jump, onset_s, dt, random_state, prof, j, sign) -> dict:
    """The CDS alone (no robot), coupled and uncoupled, from a demonstration's start, the target jumping at onset."""
    from ..cds.grasp_set import CDSController
    from ..cds.rotations import quat_to_matrix
    from ..demos.generator import generate_trial

    tr = generate_trial(grasp, random_state=random_state, profile=prof)
    start = (tr.hand_pos[0], quat_to_matrix(tr.hand_quat[0]), tr.fingers[0], tr.target_pos[0])
    new_target = tr.target_pos[0] + np.asarray(jump)
    runs = {}
    for coupled in (True, False):
        ctrl = CDSController(grasp_set, grasp, dt=dt, coupled=coupled)
        ctrl.reset(*start)
        t, index, dist, target = [], [], [], start[3]
        for i in range(int(4.0 / dt)):
            if i == int(round(onset_s / dt)):
                ctrl.set_target(new_target)
                target = new_target
            cmd = ctrl.tick()
            t.append((i + 1) * dt)
            index.append(sign * cmd.fingers[j])
            dist.append(np.linalg.norm(cmd.hand_pos - target))
        runs[coupled] = (np.array(t), np.array(index), np.array(dist), ctrl.params)
    return runs


def plot_target_jump(
    grasp_set,
    out_path,
    grasp="power_palm_down",
    jump=(0.0, 0.12, 0.0),
    onset_s=0.45,
    dt=0.01,
    random_state=7,
    profile=None,
):
    """Reproduce a reach whose target jumps sideways at ``onset_s``, coupled and uncoupled; plot and return metrics.

    The finger plotted is ``profile``'s re-opening motor (the iCub's index proximal), signed to grow
    as the hand closes; ``reopening`` is how far it re-opens after the jump ([deg] for a motor in
    radians, [mm] for one in metres).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..kinematics.profile import load_profile

    prof = load_profile(profile)
    arm = prof.arm()
    j, sign, scale, unit = _finger_axis(prof, grasp)
    runs = _jump_runs(grasp_set, grasp, jump, onset_s, dt, random_state, prof, j, sign)
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    for coupled, style in ((True, "-"), (False, "--")):
        t, index, dist, params = runs[coupled]
        label = f"coupled (alpha={params.alpha:.2f}, beta={params.beta:.2f})" if coupled else "uncoupled"
        ax[0].plot(t, scale * index, style, label=label)
        ax[1].plot(t, 100 * dist, style, label=label)
    for a in ax:
        a.axvline(onset_s, color="r", lw=1)
        a.set_xlabel("t [s]")
        a.legend(fontsize=8)
    ax[0].set(ylabel=f"{arm.hand.motors[j]} [{unit}]", title="finger: re-opening after the jump (coupled)")
    ax[1].set(
        ylabel="hand to target [cm]", title=f"target jumps {100 * np.linalg.norm(jump):.0f} cm sideways at {onset_s} s"
    )
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
    k = int(round(onset_s / dt))
    return {
        coupled_name: {
            f"reopening_{unit}": float(scale * (runs[c][1][k] - runs[c][1][k:].min())),
            "final_distance_m": float(runs[c][2][-1]),
        }
        for c, coupled_name in ((True, "coupled"), (False, "uncoupled"))
    }


def run_cds_showcase(out_dir, n_unperturbed=DEFAULT_UNPERTURBED, n_perturbed=DEFAULT_PERTURBED, profile=None) -> dict:
    """Generate synthetic demonstrations for ``profile``'s hand, learn the grasp set, plot a target jump and the figures."""
    import json
    import time

    from ..cds.grasp_set import learn_grasp_set
    from ..demos import load_demonstrations
    from ..demos.generator import generate_demonstrations
    from ..kinematics.profile import load_profile
    from .figures import write_figures

    prof = load_profile(profile)
    out = Path(out_dir)
    demos = out / "demos"
    t0 = time.perf_counter()
    print(
        f"\ncds demo: the Coupled Dynamical System on SYNTHETIC reach-and-grasp demonstrations ({prof.name}) -> {out}",
        flush=True,
    )
    grasps = tuple(prof.grasps)
    generate_demonstrations(
        demos, grasps, n_unperturbed=n_unperturbed, n_perturbed=n_perturbed, random_state=0, profile=prof
    )
    trials = load_demonstrations(demos, grasps, hand=prof.arm().hand)
    from ..parallel import mapper

    gs = learn_grasp_set(
        trials,
        finger_stability_margin=prof.finger_stability_margin,
        progress=lambda m: print(f"  [{time.perf_counter() - t0:5.1f} s] {m}", flush=True),
        map_fn=mapper(),
    )
    gs.save(out / "grasp_set.json")
    jump = plot_target_jump(gs, out / "target_jump.png", profile=prof)
    figs = write_figures(out / "figures")
    from .robot_figures import write_robot_figures

    figs += write_robot_figures(gs, trials, out / "figures", profile=prof)
    ab = gs.alpha_beta
    summary = {
        "grasps": gs.names,
        "target_jump": jump,
        "alpha_beta": {k: v for k, v in ab.to_dict().items() if k != "trials"},
    }
    (out / "cds_summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"\n  grasp set ({', '.join(gs.names)}) -> {out / 'grasp_set.json'}")
    for name, r in jump.items():
        key, value = next((k, v) for k, v in r.items() if k.startswith("reopening_"))
        unit = key.removeprefix("reopening_")
        print(
            f"  target jump, {name:<9}: fingers re-open {value:5.1f} {unit}, "
            f"final hand-target distance {1000 * r['final_distance_m']:.1f} mm"
        )
    print("\n".join("  " + line for line in ab.describe()))
    print(
        f"  wrote target_jump.png, {len(figs)} figure(s) (the 2D example and the robot's grasp), cds_summary.json "
        f"({time.perf_counter() - t0:.0f} s)"
    )
    return summary
