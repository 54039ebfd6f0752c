"""``cds bench cluster``: a sweep's throughput on one Ray node and on two, on this machine.

A head node with one CPU is started (``ray start --head --num-cpus 1``, as
:class:`~cds_service.parallel.LocalCluster` does), the same trials as ``cds demo``'s
(every scenario in every mode, ``trials`` seeds from the held-out base, nothing
recorded) run on it through :func:`~cds_service.experiments.trial.run_trials`; then a
second node with one CPU joins and the same trials run again, now on both. Each time
counts from the first trial given to the last row back, the workers' start (a service
and a PyBullet client each) included. Issue 30's target: two nodes >= 1.7x one.
"""

from __future__ import annotations

import os
import time

from .demo import DEFAULT_SEED_BASE, cell_tasks, demo_cells

__all__ = ["run"]


def run(model, trials: int = 2, seed_base: int = DEFAULT_SEED_BASE, progress=print) -> dict:
    """Time ``trials`` trials per scenario and mode on one node, then on two; return the figures."""
    os.environ["RAY_AUTH_MODE"] = "token"  # the nodes' token auth, read by Ray when it is imported
    import ray

    from ..cds.grasp_set import GraspSet
    from ..parallel import LocalCluster, init
    from .trial import run_trials

    tasks = [
        t | {"record": False, "snapshot": False, "frames": False, "recording": False}
        for t in cell_tasks(demo_cells(trials, fig13_trials=0), ("coupled", "uncoupled", "clocked"), seed_base)
    ]
    grasp_set = GraspSet.load(model).to_dict()
    if ray.is_initialized():
        ray.shutdown()
    out: dict = {"trials": len(tasks), "runs": {}}
    with LocalCluster(cpus=1) as cluster:
        cluster.wait_for(1)
        init(cluster.address)
        try:
            for nodes in (1, 2):
                if nodes == 2:
                    cluster.add_node(cpus=1)
                    cluster.wait_for(2)
                t0 = time.perf_counter()
                done = sorted(run_trials(grasp_set, tasks), key=lambda x: x[0])
                rows = [row for _, row, _ in done]
                seconds = time.perf_counter() - t0
                errors = [r["error"] for r in rows if r.get("error")]
                if errors:
                    raise RuntimeError(f"{len(errors)} trial(s) failed on {nodes} node(s): {errors[0]}")
                out["runs"][nodes] = {
                    "seconds": seconds,
                    "trials_per_s": len(rows) / seconds,
                    "nodes_used": len({r["node_id"] for r in rows}),
                    "successes": sum(bool(r["success"]) for r in rows),
                    "outcomes": [bool(r["success"]) for r in rows],
                }
                progress(
                    f"  {nodes} node(s): {len(rows)} trials in {seconds:.1f} s on {out['runs'][nodes]['nodes_used']}"
                )
        finally:
            ray.shutdown()
    out["speedup"] = out["runs"][2]["trials_per_s"] / out["runs"][1]["trials_per_s"]
    one, two = out["runs"][1]["outcomes"], out["runs"][2]["outcomes"]
    out["outcomes_that_differ"] = [
        f"{t['label']} {t['mode']} seed {t['seed']}" for t, a, b in zip(tasks, one, two, strict=True) if a != b
    ]
    return out
