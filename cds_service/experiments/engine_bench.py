"""``cds bench engine``: the demo's trials through Ray beside the hand-written process pool, in one run.

The same trials (every scenario, every mode, seeds from the demo's base) run through
:func:`~cds_service.experiments.demo.run_cells` with ``engine="pool"`` (the spawned
workers and their queue) and with ``engine="ray"`` (:mod:`cds_service.parallel`), in
alternating order, each into its own temporary folder. Ray's local start is counted in
its time. Issue 30's target: Ray costs at most 10 % more.
"""

from __future__ import annotations

import tempfile
import time

from .demo import DEFAULT_SEED_BASE, demo_cells, run_cells

__all__ = ["run"]


def run(model, trials: int = 2, repeats: int = 1, seed_base: int = DEFAULT_SEED_BASE, progress=print) -> dict:
    """Time ``trials`` trials per scenario and mode both ways, ``repeats`` times each (pool first, then Ray)."""
    cells = demo_cells(trials, fig13_trials=0)
    times: dict[str, list[float]] = {"pool": [], "ray": []}
    outcomes: dict[str, list] = {"pool": [], "ray": []}
    for _ in range(repeats):
        for engine in ("pool", "ray"):
            with tempfile.TemporaryDirectory(prefix=f"cds-engine-{engine}-") as tmp:
                t0 = time.perf_counter()
                rows, _ = run_cells(model, tmp, cells, None, seed_base, lambda _m: None, engine=engine)
                times[engine].append(time.perf_counter() - t0)
            outcomes[engine].append({(r["cell"], r["mode"], r["seed"]): bool(r["success"]) for r in rows})
            progress(f"  {engine}: {len(rows)} trials in {times[engine][-1]:.1f} s")
    runs = outcomes["pool"] + outcomes["ray"]
    differ = sorted({k for r in runs for k in r if len({o.get(k) for o in runs}) > 1})
    return {
        "trials": len(runs[0]),
        "seconds": times,
        "ray_over_pool": sum(times["ray"]) / sum(times["pool"]),
        "successes": {e: [sum(o.values()) for o in outcomes[e]] for e in outcomes},
        "outcomes_that_differ_between_runs": [list(k) for k in differ],
    }
