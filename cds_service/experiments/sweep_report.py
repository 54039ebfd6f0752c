"""``cds sweep report``: success rates with Wilson 95 % intervals, against every swept parameter, from the rows.

For each label (a block of the spec) the parameters that take more than one value are
its axes. The report writes ``report.md`` (a table per label: every cell and mode, its
successes, the rate and its interval, the trials that raised), one plot per label and
axis (success against the parameter, one line per mode, the others pooled) and, for a
label with two axes, a heat map per mode. Rows whose trial raised count as trials that
did not succeed, and are also counted apart. A cell of a perturbed scenario also counts
the trials whose fingers re-opened (the profile's recorded finger joint, as the demo counts them).
"""

from __future__ import annotations

import json
from pathlib import Path

from .._numeric import wilson

__all__ = [
    "wilson",
    "cells",
    "report",
    "format_markdown",
    "figures",
    "failures",
    "read_report",
    "against",
    "caption",
    "write_caption",
    "CAPTION_MARKERS",
]

_MODES = ("coupled", "uncoupled", "clocked")
#: Axes first in tables and on a heat map's x: the scenario, then the perturbation's instant.
_AXIS_ORDER = ("scenario", "onset_m", "onset_s", "flight_s")
_COLOURS = {"coupled": "tab:blue", "uncoupled": "tab:red", "clocked": "tab:green"}


def _settings(row: dict) -> dict:
    """A row's cell: its scenario and settings."""
    return {"scenario": row["scenario"]} | json.loads(row["settings"])


def _axes(rows: list[dict]) -> list[str]:
    """The settings (and the scenario) that take more than one value among ``rows``."""
    values: dict[str, set] = {}
    for r in rows:
        for k, v in _settings(r).items():
            values.setdefault(k, set()).add(json.dumps(v))
    axes = [k for k, vs in values.items() if len(vs) > 1]
    return sorted(axes, key=lambda k: (_AXIS_ORDER.index(k) if k in _AXIS_ORDER else len(_AXIS_ORDER), k))


def cells(rows: list[dict], by: tuple[str, ...]) -> dict:
    """Rows grouped by label, mode and the settings ``by``: {(label, mode, values): counts}."""
    out: dict = {}
    from .demo import reopened

    for r in rows:
        s = _settings(r)
        key = (r["label"], r["mode"], tuple(json.dumps(s.get(k)) for k in by))
        c = out.setdefault(key, {"n": 0, "successes": 0, "errors": 0, "reopened": 0, "perturbed": False, "refused": 0})
        c["perturbed"] |= r["scenario"] != "reach"
        if r.get("refused") and not r.get("error"):  # no trial of the hand: counted apart
            c["refused"] += 1
            continue
        c["n"] += 1
        c["successes"] += int(bool(r.get("success")) and not r.get("error"))
        c["errors"] += int(bool(r.get("error")))
        c["reopened"] += int(reopened(r))
    return out


def format_markdown(rows: list[dict]) -> str:
    """The report's tables: per label, every cell of its axes in every mode.

    A cell: successes/trials [Wilson 95 % interval]; for a perturbed scenario, the trials
    whose recorded finger joint re-opened by at least the robot profile's threshold (the row's
    ``reopen_at_least``, :data:`~cds_service.experiments.demo.REOPENED_RAD` without one) after the
    onset; the trials that raised, if any; the trials whose perturbation was refused (the
    robot within the scenario's ``clearance_m`` of the object's new place), which are not
    among the cell's trials.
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
                if not c["n"]:  # every trial of the cell refused: no rate to give
                    cols.append(f"- ({c['refused']} refused)")
                    continue
                lo, hi = wilson(c["successes"], c["n"])
                err = f", {c['errors']} raised" if c["errors"] else ""
                err += f"; {c['refused']} refused" if c["refused"] else ""
                opened = f"; re-opened {c['reopened']}" if c["perturbed"] else ""
                cols.append(f"{c['successes']}/{c['n']} [{100 * lo:.0f}-{100 * hi:.0f} %]{opened}{err}")
            lines.append("| " + " | ".join(cols) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def _lost(note: str) -> bool:
    """Whether a trial's note says the object was lost (off its stand or the table)."""
    return "fell off" in note or "left the table" in note


def failures(rows: list[dict]) -> str:
    """Why the trials that did not succeed failed: per label, cell and mode, the trial's note counted.

    A trial's note is what its runner saw (the object fell off its stand, the hand
    stalled short of it, ...); a failure without one is "not held" (the lift did not
    raise the object 5 cm and hold it 1 s); a premature closure is counted besides. Where
    the object was lost, the link of the robot that first touched it after the onset is
    named with the note.
    """
    parts = []
    for label in dict.fromkeys(r["label"] for r in rows):
        lrows = [r for r in rows if r["label"] == label]
        axes = _axes(lrows)
        groups: dict = {}
        for r in lrows:
            if (r.get("success") or r.get("refused")) and not r.get("error"):
                continue
            reason = "raised" if r.get("error") else (r.get("note") or "not held")
            if r.get("first_contact_link") and not r.get("error") and _lost(reason):
                reason += f" (first touched by {r['first_contact_link']})"
            g = groups.setdefault((_cell_name(r, axes), r["mode"]), {"reasons": {}, "premature": 0, "n": 0})
            g["reasons"][reason] = g["reasons"].get(reason, 0) + 1
            g["premature"] += int(bool(r.get("premature_closure")))
            g["n"] += 1
        if not groups:
            continue
        lines = [
            f"### {label}",
            "",
            "| cell | mode | failed | why (trials) | premature closure |",
            "|---|---|---|---|---|",
        ]
        order = {m: i for i, m in enumerate(_MODES)}
        for (cell, mode), g in sorted(groups.items(), key=lambda kv: (kv[0][0], order.get(kv[0][1], 9))):
            why = "; ".join(f"{k} {v}" for k, v in sorted(g["reasons"].items(), key=lambda kv: -kv[1]))
            lines.append(f"| {cell} | {mode} | {g['n']} | {why} | {g['premature']} |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def _success_table(rows: list[dict]) -> dict:
    """{(label, mode, cell): (successes, trials)}, the cell as the report's table prints its axes' values."""
    out = {}
    for label in dict.fromkeys(r["label"] for r in rows):
        lrows = [r for r in rows if r["label"] == label]
        axes = _axes(lrows)
        for (_, mode, point), c in cells(lrows, tuple(axes)).items():
            key = (label, mode, " ".join(f"{a}={json.loads(x)}" for a, x in zip(axes, point, strict=True)))
            out[key] = (c["successes"], c["n"])
    return out


def read_report(path) -> dict:
    """The success tables of a report this module wrote: {(label, mode, cell): (successes, trials)}.

    Any earlier ``report.md`` will do (``git show REV:docs/sweeps-paper/report.md``), for
    :func:`against`. ``SweepError`` when the file has no success table.
    """
    from .sweep import SweepError

    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SweepError(f"no earlier report at {path}") from None
    except (UnicodeDecodeError, IsADirectoryError):
        raise SweepError(f"{path}: not a sweep report (not a text file)") from None
    if "## Success" not in text:
        raise SweepError(f"{path}: not a sweep report (no '## Success' section)")
    body = text.split("## Success", 1)[1].split("\n## ", 1)[0]
    out: dict = {}
    for block in body.split("### ")[1:]:
        lines = [ln for ln in block.splitlines() if ln.startswith("|")]
        if len(lines) < 3:
            continue
        label = block.splitlines()[0].strip()
        head = [h.strip() for h in lines[0].strip("|").split("|")]
        modes = [h for h in head if h in _MODES]
        axes = head[: len(head) - len(modes)]
        for ln in lines[2:]:
            cols = [c.strip() for c in ln.strip("|").split("|")]
            cell = " ".join(f"{a}={v}" for a, v in zip(axes, cols[: len(axes)], strict=True))
            for mode, col in zip(modes, cols[len(axes) :], strict=True):
                if "/" in col:
                    k, n = col.split(" ", 1)[0].split("/")
                    out[(label, mode, cell)] = (int(k), int(n))
    if not out:
        raise SweepError(f"{path}: no success counts in its tables")
    return out


def against(rows: list[dict], earlier: dict, source: str) -> str:
    """The success counts now beside an earlier run's (:func:`read_report`), cell by cell.

    For each cell both runs have: the earlier and the present counts with their Wilson
    intervals, whether the present rate lies inside the earlier interval, and whether the
    two intervals overlap. Two runs of the same code with 20 trials a cell miss the first test
    by chance alone in 16-27 % of the cells whose rate lies in 0.5-0.95, the second in under
    1 % (the binomial's spread, computed exactly): a cell that fails the second has changed.
    """
    now = _success_table(rows)
    labels = list(dict.fromkeys(k[0] for k in now))
    common = sorted((k for k in now if k in earlier), key=lambda k: (labels.index(k[0]), k[2], _MODES.index(k[1])))
    if not common:
        return f"No cell of this run is in {source}.\n"

    def fmt(c: tuple[int, int]) -> str:
        lo, hi = wilson(*c)
        return f"{c[0]}/{c[1]} [{100 * lo:.0f}-{100 * hi:.0f} %]"

    inside = overlap = 0
    lines = [
        "| label | cell | mode | earlier | now | now inside earlier | intervals overlap |",
        "|---|---|---|---|---|---|---|",
    ]
    for key in common:
        (k0, n0), (k1, n1) = earlier[key], now[key]
        lo0, hi0 = wilson(k0, n0)
        lo1, hi1 = wilson(k1, n1)
        rate_in = lo0 <= k1 / max(n1, 1) <= hi0
        overlaps = lo1 <= hi0 and lo0 <= hi1
        inside, overlap = inside + rate_in, overlap + overlaps
        label, mode, cell = key
        lines.append(
            f"| {label} | {cell} | {mode} | {fmt((k0, n0))} | {fmt((k1, n1))} | "
            f"{'yes' if rate_in else '**no**'} | {'yes' if overlaps else '**no**'} |"
        )
    head = (
        f"Against {source}: of {len(common)} cells both runs have, the present rate lies inside the earlier "
        f"Wilson interval in {inside}, and the two intervals overlap in {overlap}.\n\n"
    )
    return head + "\n".join(lines) + "\n"


def _cell_name(row: dict, axes: list[str]) -> str:
    """A row's cell in the figures table: the scenario, or the values of the label's axes."""
    s = _settings(row)
    if set(axes) <= {"scenario"}:
        return row["scenario"]
    return " ".join(f"{k}={s.get(k):g}" if isinstance(s.get(k), int | float) else f"{k}={s.get(k)}" for k in axes)


def figures(rows: list[dict]) -> str:
    """Per label, every figure the demo reports (:func:`~cds_service.experiments.demo.summarise`), from the rows."""
    from .demo import figures_markdown, summarise

    parts = []
    for label in dict.fromkeys(r["label"] for r in rows):
        lrows = [r for r in rows if r["label"] == label and not r.get("error")]
        if not lrows:
            continue
        axes = _axes(lrows)
        trials = [r | {"cell": _cell_name(r, axes), "params": r["settings"]} for r in lrows]
        parts.append(f"### {label}\n\n" + figures_markdown(summarise(trials)))
    return "\n".join(parts)


def _draw_rates(ax, rows: list[dict], axis: str, ms: float) -> None:
    """Success against ``axis`` (the other axes pooled), a line and a Wilson 95 % band per mode."""
    counts = cells(rows, (axis,))
    for mode in _MODES:
        pts = sorted((json.loads(k[2][0]), c) for k, c in counts.items() if k[1] == mode and c["n"])
        if not pts:
            continue
        x = [p for p, _ in pts]
        ci = [wilson(c["successes"], c["n"]) for _, c in pts]
        ax.fill_between(x, [lo for lo, _ in ci], [hi for _, hi in ci], color=_COLOURS[mode], alpha=0.15, lw=0)
        ax.plot(x, [c["successes"] / c["n"] for _, c in pts], "o-", color=_COLOURS[mode], label=mode, ms=ms)
    ax.set_ylim(-0.03, 1.03)


def _plot_axis(out: Path, label: str, rows: list[dict], axis: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    _draw_rates(ax, rows, axis, ms=4)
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
                grid[ys.index(json.loads(k[2][1])), xs.index(json.loads(k[2][0]))] = (
                    c["successes"] / c["n"] if c["n"] else np.nan
                )
        im = ax.imshow(grid, origin="lower", vmin=0, vmax=1, cmap="viridis", aspect="auto")
        for (i, j), v in np.ndenumerate(grid):
            if not np.isnan(v):
                ax.text(j, i, f"{100 * v:.0f}", ha="center", va="center", fontsize=7, color="w" if v < 0.6 else "k")
        ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs], fontsize=7)
        ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys], fontsize=7)
        ax.set_xlabel(axes[0])
        ax.set_title(mode, fontsize=9)
    axs[0][0].set_ylabel(axes[1])
    fig.subplots_adjust(wspace=0.25, top=0.82)
    fig.colorbar(im, ax=axs[0].tolist(), shrink=0.8, label="success rate (cells in %)")
    fig.suptitle(f"{label}: success over {axes[0]} and {axes[1]}", fontsize=9)
    path = out / f"{_safe(label)}_{axes[0]}_{axes[1]}.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _panels(rows: list[dict]) -> list[tuple[str, list[dict], str, list[str]]]:
    """The overview's panels: per label with a numeric axis, (label, its rows, its first axis, the axes pooled)."""
    panels = []
    for label in dict.fromkeys(r["label"] for r in rows):
        lrows = [r for r in rows if r["label"] == label]
        axes = _numeric_axes(lrows)
        if axes:
            panels.append((label, lrows, axes[0], axes[1:]))
    return panels


def _plot_overview(out: Path, rows: list[dict]) -> Path | None:
    """One panel per label with a numeric axis: success against its first axis (the others pooled), per mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = _panels(rows)
    if not panels:
        return None
    fig, axs = plt.subplots(1, len(panels), figsize=(3.7 * len(panels), 3.2), squeeze=False)
    for ax, (label, lrows, axis, pooled) in zip(axs[0], panels, strict=True):
        _draw_rates(ax, lrows, axis, ms=3)
        ax.set_xlabel(axis + (f" (pooled over {', '.join(pooled)})" if pooled else ""), fontsize=8)
        ax.set_title(label, fontsize=9)
    axs[0][0].set_ylabel("success rate (95 % Wilson band)", fontsize=8)
    axs[0][0].legend(fontsize=7)
    fig.tight_layout()
    path = out / "overview.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def caption(rows: list[dict]) -> str:
    """The overview's figures in words: per panel and mode, successes/trials at each value of its axis.

    The lines ``cds sweep report --caption FILE`` puts between the file's :data:`CAPTION_MARKERS`
    (the README's caption under the overview), so that no figure there is typed in. Refused
    trials (not trials of the hand) are named apart.
    """
    lines = []
    for label, lrows, axis, pooled in _panels(rows):
        counts = cells(lrows, (axis,))
        values = sorted({json.loads(k[2][0]) for k in counts})
        head = f"- **{label}**, at {axis} = {', '.join(str(v) for v in values)}"
        head += f" (pooled over {', '.join(pooled)}):" if pooled else ":"
        parts = []
        for mode in _MODES:
            at = {json.loads(k[2][0]): c for k, c in counts.items() if k[1] == mode}
            if not at:
                continue
            text = f"{mode} " + ", ".join(f"{at[v]['successes']}/{at[v]['n']}" if v in at else "-" for v in values)
            refused = sum(c["refused"] for c in at.values())
            parts.append(text + (f" ({refused} refused)" if refused else ""))
        lines.append(head + " " + "; ".join(parts) + ".")
    return "\n".join(lines) + "\n"


#: The lines of a file between these two are the caption ``cds sweep report --caption FILE`` writes.
CAPTION_MARKERS = ("<!-- cds sweep report: caption -->", "<!-- /cds sweep report: caption -->")


def _split_caption(path) -> tuple[str, str]:
    """The file's text before its first marker (included) and from its second; SweepError if it has not both."""
    from .sweep import SweepError

    path = Path(path)
    if not path.is_file():
        raise SweepError(f"--caption {path}: no such file")
    old = path.read_text()
    begin, end = CAPTION_MARKERS
    if old.count(begin) != 1 or old.count(end) != 1 or old.index(begin) > old.index(end):
        raise SweepError(f"--caption {path}: the file must hold {begin!r} and then {end!r}, once each")
    head, rest = old.split(begin)
    return head + begin, end + rest.split(end)[1]


def write_caption(path, text: str) -> Path:
    """Put ``text`` between the :data:`CAPTION_MARKERS` in the file at ``path``; nothing else in it changes.

    Raises:
        SweepError: the file is missing, or does not hold each marker once, in order (it is left as it was).
    """
    head, tail = _split_caption(path)
    Path(path).write_text(f"{head}\n{text}{tail}")
    return Path(path)


def _numeric_axes(lrows: list[dict]) -> list[str]:
    return [a for a in _axes(lrows) if all(isinstance(json.loads(r["settings"]).get(a), int | float) for r in lrows)]


def _safe(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in label)


def _report_text(rows: list[dict], name: str, model, before: dict | None, earlier) -> str:
    """``report.md``: the tables, the figures, the failures; the gains' relation with ``model``; ``before`` beside."""
    from .demo import gains_report

    commits = sorted({str(r.get("commit")) for r in rows})
    nodes = sorted({str(r.get("node_id"))[:8] for r in rows if r.get("node_id")})
    text = (
        f"# Sweep report: {', '.join(sorted({r['sweep'] for r in rows}))}\n\n"
        f"Written by `cds sweep report` from {len(rows)} trial(s) in `{name}` "
        f"(code {', '.join(commits)}; {len(nodes)} Ray node(s)). Each cell: successes/trials "
        "[Wilson 95 % interval]. The learned models are the same on every OpenBLAS kernel (`cds bench "
        "kernels`); a trial's contacts can still tip on the rounding of the run, so another CPU's counts "
        "agree within these intervals, not trial for trial.\n\n## Success\n\n"
        + format_markdown(rows)
        + "\n## Every figure\n\nThe trials that ran to their end (not those that raised), as `cds demo` "
        "reports them.\n\n" + figures(rows) + "\n## Why trials failed\n\n" + failures(rows)
    )
    if model is not None:
        text += (
            "\n## The gains' relation\n\nThe gain c = alpha beta is predicted at every perturbation from the "
            "hand's speed before it, by the relation `cds learn` fitted to the perturbed demonstrations of "
            f"`{Path(model).name}` (a slope that is not significant is not used: the mean stands in):\n\n```\n"
            + gains_report(model).strip("\n")
            + "\n```\n"
        )
    if before is not None:
        text += "\n## Against an earlier run\n\n" + against(rows, before, f"`{earlier}`")
    return text


def report(results, out_dir, model=None, earlier=None, caption_file=None) -> list[Path]:
    """Write ``report.md`` and the plots for the rows in ``results`` (Parquet) to ``out_dir``; return the files.

    With ``model`` (the grasp set the sweep ran), the report also gives the relation the
    gains were predicted by; with ``earlier`` (an earlier ``report.md``), the success counts
    beside that run's (:func:`against`); with ``caption_file`` (a file holding the
    :data:`CAPTION_MARKERS`), the overview's figures (:func:`caption`) go between its markers.
    """
    from .rows import read_rows
    from .sweep import SweepError

    if not Path(results).is_file():
        raise SweepError(f"no results file at {results}")
    rows = read_rows(results)
    if not rows:
        raise SweepError(f"no trials in {results}")
    before = read_report(earlier) if earlier is not None else None  # read first: it may be the file written below
    if caption_file is not None:
        _split_caption(caption_file)  # refused before anything is written
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    text = _report_text(rows, Path(results).name, model, before, earlier)
    path = out / "report.md"
    path.write_text(text)
    written.append(path)
    for label in dict.fromkeys(r["label"] for r in rows):
        lrows = [r for r in rows if r["label"] == label]
        axes = _numeric_axes(lrows)
        for a in axes:
            written.append(_plot_axis(out, label, lrows, a))
        if len(axes) == 2:
            written.append(_plot_heat(out, label, lrows, (axes[0], axes[1])))
    overview = _plot_overview(out, rows)
    if overview is not None:
        written.append(overview)
    if caption_file is not None:  # the overview's figures; none if no label has a numeric axis
        written.append(write_caption(caption_file, caption(rows) if overview is not None else "(no overview)\n"))
    return written
