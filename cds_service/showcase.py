"""The learning showcase behind ``cds demo`` (until the closed-loop demo lands).

Learns a few LASA shapes with SEDS, prints the benchmark table (SEDS beside the
published SEDS figures and an unconstrained GMR), writes the model files and
streamline plots (PNG) of every learned system to the output folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .bench.lasa import format_table, run_lasa, write_json
from .datasets.lasa import load_lasa_shape
from .learning.serialization import load_model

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


def run_learning_showcase(out_dir, shapes=("Angle", "CShape", "Sine", "GShape"), jobs: int = 2) -> list[Path]:
    """Learn ``shapes``, print the table, write models, JSON and PNGs; returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    models_dir = out / "models"
    out.mkdir(parents=True, exist_ok=True)
    print(f"cds demo: learning {len(shapes)} LASA shape(s) with SEDS -> {out}", flush=True)
    results = run_lasa(
        shapes,
        jobs=jobs,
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
