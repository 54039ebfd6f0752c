"""``cds bench catch``: the tossed-ball catch at real gravity, success against the ball's flight time.

The ``falling_object`` scenario (a ball tossed at full gravity, its interception point
predicted from its observed flight) at several flight times, in every mode, on the
demo's engine (:func:`~cds_service.experiments.demo.run_cells`: the service and the
PyBullet client over Zenoh, seeds held out from tuning). Short flights leave the arm
less time than its palm's half turn needs (``cds bench turn``: 0.72-0.86 s at the joint
velocity limits), so the table shows where the arm can no longer make it. It writes
``catch.json`` and ``catch.md`` (the table, as printed) to its output folder.
"""

from __future__ import annotations

import json
from pathlib import Path

from .demo import DEFAULT_SEED_BASE, Cell, run_cells, summarise

__all__ = ["run", "format_table", "FLIGHTS_S"]

#: The flight times tried by default [s].
FLIGHTS_S = (0.5, 0.7, 0.9, 1.0, 1.2, 1.4)


def run(
    model, out_dir, flights=FLIGHTS_S, trials: int = 10, modes=None, seed_base: int = DEFAULT_SEED_BASE, progress=print
) -> dict:
    """Run the catch at every flight time; write ``catch.json`` and ``catch.md``; return the summary."""
    cells = [Cell(f"flight {f:.2f} s", "falling_object", {"flight_s": float(f)}, trials, record=False) for f in flights]
    trials_out, _ = run_cells(model, out_dir, cells, modes, seed_base, progress)
    summary = summarise(trials_out)
    out = Path(out_dir)
    (out / "catch.json").write_text(
        json.dumps({"seed_base": seed_base, "trials": trials, "cells": summary}, indent=1) + "\n"
    )
    (out / "catch.md").write_text(
        "# The catch at real gravity against the flight time\n\n"
        f"Written by `cds bench catch` (seeds {seed_base}-{seed_base + trials - 1}, held out from tuning; one machine: "
        "another CPU's counts agree within their intervals, not trial for trial).\n\n" + format_table(summary) + "\n"
    )
    return summary


def format_table(summary: dict) -> str:
    """Successes, premature closures and palm up before contact per flight time and mode, as markdown."""
    modes = [m for m in ("coupled", "uncoupled", "clocked") if any(m in c for c in summary.values())]
    head = "| flight | " + " | ".join(f"{m}: caught | {m}: premature | {m}: palm up first" for m in modes) + " |"
    rows = [head, "|" + "---|" * (1 + 3 * len(modes))]
    for label, by_mode in summary.items():
        cells = []
        for m in modes:
            c = by_mode.get(m)
            if c is None:
                cells += ["-", "-", "-"]
                continue
            n = c["trials"]
            cells += [f"{c['successes']}/{n}", f"{c['premature_closures']}/{n}", f"{c['palm_up_before_contact']}/{n}"]
        rows.append(f"| {label.removeprefix('flight ')} | " + " | ".join(cells) + " |")
    return "\n".join(rows)
