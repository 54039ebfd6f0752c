"""``cds sweep report``: success rates with Wilson 95 % intervals, against every swept parameter, from the rows.

For each label (a block of the spec) the parameters that take more than one value are
its axes. The report writes ``report.md`` (a table per label: every cell and mode, its
successes, the rate and its interval, the trials that raised), one plot per label and
axis (success against the parameter, one line per mode, the others pooled) and, for a
label with two axes, a heat map per mode. Rows whose trial raised count as trials that
did not succeed, and are also counted apart. A cell of a perturbed scenario also counts
the trials whose fingers re-opened (the index proximal joint, as the demo counts them).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

__all__ = ["wilson", "cells", "report", "format_markdown"]

_MODES = ("coupled", "uncoupled", "clocked")
_COLOURS = {"coupled": "tab:blue", "uncoupled": "tab:red", "clocked": "tab:green"}


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % by default); (0, 1) for no trials."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _settings(row: dict) -> dict:
    """A row's cell: its scenario and settings."""
    return {"scenario": row["scenario"]} | json.loads(row["settings"])


def _axes(rows: list[dict]) -> list[str]:
    """The settings (and the scenario) that take more than one value among ``rows``."""
    values: dict[str, set] = {}
    for r in rows:
        for k, v in _settings(r).items():
            values.setdefault(k, set()).add(json.dumps(v))
    return [k for k, vs in values.items() if len(vs) > 1]


def cells(rows: list[dict], by: tuple[str, ...]) -> dict:
    """Rows grouped by label, mode and the settings ``by``: {(label, mode, values): counts}."""
    out: dict = {}
    from .demo import REOPENED_RAD

    for r in rows:
        s = _settings(r)
        key = (r["label"], r["mode"], tuple(json.dumps(s.get(k)) for k in by))
        c = out.setdefault(key, {"n": 0, "successes": 0, "errors": 0, "reopened": 0, "perturbed": False})
        c["n"] += 1
        c["successes"] += int(bool(r.get("success")) and not r.get("error"))
        c["errors"] += int(bool(r.get("error")))
        c["reopened"] += int((r.get("reopen_rad") or 0.0) >= REOPENED_RAD)
        c["perturbed"] |= r["scenario"] != "reach"
    return out


def format_markdown(rows: list[dict]) -> str:
    """The report's tables: per label, every cell of its axes in every mode.

    A cell: successes/trials [Wilson 95 % interval]; for a perturbed scenario, the trials
    whose index proximal joint re-opened by at least :data:`~cds_service.experiments.demo.REOPENED_RAD`
    after the onset; the trials that raised, if any.
    """
    labels = list(dict.fromkeys(r["label"] for r in rows))
    parts = []
    for label in labels:
        lrows = [r for r in rows if r["label"] == label]
        axes = _axes(lrows)
        modes = [m for m in _MODES if any(r["mode"] == m for r in lrows)]
        counts = cells(lrows, tuple(axes))
        points = sorted({k[2] for k in counts}, key=lambda t: [json.loads(x) for x in t])
        head = "| " + " | ".join([*axes, *(f"{m}" for m in modes)]) + " |"
        lines = [f"### {label}", "", head, "|" + "---|" * (len(axes) + len(modes))]
        for p in points:
            cols = [str(json.loads(x)) for x in p]
            for m in modes:
                c = counts.get((label, m, p))
                if c is None:
                    cols.append("-")
                    continue
                lo, hi = wilson(c["successes"], c["n"])
                err = f", {c['errors']} raised" if c["errors"] else ""
                opened = f"; re-opened {c['reopened']}" if c["perturbed"] else ""
                cols.append(f"{c['successes']}/{c['n']} [{100 * lo:.0f}-{100 * hi:.0f} %]{opened}{err}")
            lines.append("| " + " | ".join(cols) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def _plot_axis(out: Path, label: str, rows: list[dict], axis: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = cells(rows, (axis,))
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    for mode in _MODES:
        pts = sorted((json.loads(k[2][0]), c) for k, c in counts.items() if k[1] == mode)
        if not pts:
            continue
        x = [p for p, _ in pts]
        rate = [c["successes"] / c["n"] for _, c in pts]
        ci = [wilson(c["successes"], c["n"]) for _, c in pts]
        ax.fill_between(x, [lo for lo, _ in ci], [hi for _, hi in ci], color=_COLOURS[mode], alpha=0.15, lw=0)
        ax.plot(x, rate, "o-", color=_COLOURS[mode], label=mode, ms=4)
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel(axis)
    ax.set_ylabel("success rate (95 % Wilson band)")
    ax.set_title(f"{label}: success against {axis}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / f"{_safe(label)}_{axis}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_heat(out: Path, label: str, rows: list[dict], axes: tuple[str, str]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    counts = cells(rows, axes)
    modes = [m for m in _MODES if any(k[1] == m for k in counts)]
    xs = sorted({json.loads(k[2][0]) for k in counts})
    ys = sorted({json.loads(k[2][1]) for k in counts})
    fig, axs = plt.subplots(1, len(modes), figsize=(3.6 * len(modes), 3.3), squeeze=False)
    for ax, mode in zip(axs[0], modes, strict=True):
        grid = np.full((len(ys), len(xs)), np.nan)
        for k, c in counts.items():
            if k[1] == mode:
                grid[ys.index(json.loads(k[2][1])), xs.index(json.loads(k[2][0]))] = c["successes"] / c["n"]
        im = ax.imshow(grid, origin="lower", vmin=0, vmax=1, cmap="viridis", aspect="auto")
        for (i, j), v in np.ndenumerate(grid):
            if not np.isnan(v):
                ax.text(j, i, f"{100 * v:.0f}", ha="center", va="center", fontsize=7, color="w" if v < 0.6 else "k")
        ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs], fontsize=7)
        ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys], fontsize=7)
        ax.set_xlabel(axes[0])
        ax.set_ylabel(axes[1])
        ax.set_title(mode, fontsize=9)
    fig.colorbar(im, ax=axs[0].tolist(), shrink=0.8, label="success rate [%/100]")
    fig.suptitle(f"{label}: success over {axes[0]} and {axes[1]}", fontsize=9)
    path = out / f"{_safe(label)}_{axes[0]}_{axes[1]}.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _safe(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in label)


def report(results, out_dir) -> list[Path]:
    """Write ``report.md`` and the plots for the rows in ``results`` (Parquet) to ``out_dir``; return the files."""
    from .sweep import SweepError, read_rows

    rows = read_rows(results)
    if not rows:
        raise SweepError(f"no trials in {results}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    commits = sorted({str(r.get("commit")) for r in rows})
    nodes = sorted({str(r.get("node_id"))[:8] for r in rows if r.get("node_id")})
    text = (
        f"# Sweep report: {', '.join(sorted({r['sweep'] for r in rows}))}\n\n"
        f"Written by `cds sweep report` from {len(rows)} trial(s) in `{Path(results).name}` "
        f"(code {', '.join(commits)}; {len(nodes)} Ray node(s)). Each cell: successes/trials "
        "[Wilson 95 % interval]. Counts hinge on the learned models, which depend on the BLAS kernel's "
        "rounding: another CPU gives other counts.\n\n" + format_markdown(rows)
    )
    path = out / "report.md"
    path.write_text(text)
    written.append(path)
    for label in dict.fromkeys(r["label"] for r in rows):
        lrows = [r for r in rows if r["label"] == label]
        axes = [
            a for a in _axes(lrows) if all(isinstance(json.loads(r["settings"]).get(a), int | float) for r in lrows)
        ]
        for a in axes:
            written.append(_plot_axis(out, label, lrows, a))
        if len(axes) == 2:
            written.append(_plot_heat(out, label, lrows, (axes[0], axes[1])))
    return written
