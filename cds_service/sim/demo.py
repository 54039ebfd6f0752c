"""The end-to-end demo: the service and the PyBullet client in lockstep over Zenoh, both modes.

Two worker processes share the work: blocks of a few trials of one scenario in
one mode, pulled from a queue. A worker runs each block on its own service (a
:class:`~cds_service.service.node.ServiceNode` on a thread, an embedded Zenoh peer
on a loopback port, in the block's mode) and its own simulation client
connected to it: every joint state and command crosses a real Zenoh session.
Seeds are shared, so both modes see the same placements, onsets and jump sizes.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import queue
import time
from pathlib import Path

import numpy as np

__all__ = ["run_demo", "summarise", "format_table"]

_WORKERS = 2  # this machine's cores: each worker's physics keeps one busy
_BLOCK = 5  # trials per block of work


def _worker(model: str, tasks, out_dir: str, results) -> None:
    """Run blocks of trials from ``tasks`` until it is empty (a new rig whenever the mode changes)."""
    from ..cds.grasp_set import GraspSet
    from .rig import SimRig
    from .scenarios import ScenarioRunner

    rig = runner = None
    try:
        while True:
            try:
                coupled, scenario, seeds = tasks.get(timeout=1.0)
            except queue.Empty:
                break
            if rig is None or rig.coupled != coupled:
                if rig is not None:
                    rig.close()
                rig = SimRig(GraspSet.load(model), coupled)
                runner = ScenarioRunner(rig.client, coupled)
            mode = "coupled" if coupled else "uncoupled"
            for k in seeds:
                t0 = time.perf_counter()
                snap = Path(out_dir) / f"snapshot_{scenario}_{mode}.png" if k == 0 else None
                res = runner.run(scenario, seed=1000 + k, record=k == 0, snapshot=snap)
                summary = res.summary()
                summary["wall_s"] = time.perf_counter() - t0
                log = {key: (v.tolist() if isinstance(v, np.ndarray) else v) for key, v in res.log.items()}
                results.put(("trial", mode, summary, log))
    except Exception as exc:  # reported to the parent, which fails the demo with the reason
        results.put(("error", "worker", f"{type(exc).__name__}: {exc}", None))
    finally:
        if rig is not None:
            rig.close()
        results.put(("done", None, None, None))


def summarise(trials: list[dict]) -> dict:
    """Per scenario and mode: trials, successes, premature_closures, mean_time_to_grasp_s."""
    out: dict = {}
    for t in trials:
        mode = "coupled" if t["coupled"] else "uncoupled"
        cell = out.setdefault(t["scenario"], {}).setdefault(
            mode, {"trials": 0, "successes": 0, "premature_closures": 0, "_times": []}
        )
        cell["trials"] += 1
        cell["successes"] += int(t["success"])
        cell["premature_closures"] += int(t["premature_closure"])
        if t["time_to_grasp_s"] is not None:
            cell["_times"].append(t["time_to_grasp_s"])
    for modes in out.values():
        for cell in modes.values():
            times = cell.pop("_times")
            cell["mean_time_to_grasp_s"] = float(np.mean(times)) if times else None
            cell["converged"] = len(times)
    return out


def format_table(summary: dict) -> str:
    """The results as a text table."""
    lines = [f"{'scenario':<16}{'mode':<11}{'success':>10}{'premature':>11}{'time to grasp':>15}"]
    for scenario, modes in summary.items():
        for mode in ("coupled", "uncoupled"):
            if mode not in modes:
                continue
            c = modes[mode]
            rate = f"{c['successes']}/{c['trials']}"
            t = "-" if c["mean_time_to_grasp_s"] is None else f"{c['mean_time_to_grasp_s']:.2f} s"
            lines.append(f"{scenario:<16}{mode:<11}{rate:>10}{c['premature_closures']:>11}{t:>15}")
    return "\n".join(lines)


def _plots(out: Path, logs: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    scenarios = sorted({s for s, _ in logs})
    fig, axes = plt.subplots(len(scenarios), 1, figsize=(7, 2.4 * len(scenarios)), squeeze=False)
    for ax, scenario in zip(axes[:, 0], scenarios, strict=True):
        for mode, style in (("coupled", "-"), ("uncoupled", "--")):
            entry = logs.get((scenario, mode))
            if not entry or not entry["log"].get("t"):
                continue
            log = entry["log"]
            ax.plot(log["t"], np.rad2deg(log["index_1"]), style, label=f"{mode}: index proximal joint")
            if entry["onset_s"] is not None:
                ax.axvline(entry["onset_s"], color="gray" if mode == "coupled" else "silver", lw=1)
        ax.set_title(f"{scenario} (grey line: perturbation onset)", fontsize=9)
        ax.set_ylabel("[deg]")
        ax.legend(fontsize=7, loc="upper left")
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    path = out / "fingers_vs_time.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)

    fig, ax = plt.subplots(figsize=(5, 4.5))
    for mode, style in (("coupled", "-"), ("uncoupled", "--")):
        entry = logs.get(("target_jump", mode))
        if not entry or not entry["log"].get("t"):
            continue
        hand, obj = np.array(entry["log"]["hand"]), np.array(entry["log"]["object"])
        ax.plot(hand[:, 1], hand[:, 0], style, label=f"hand, {mode}")
        ax.plot(obj[[0, -1], 1], obj[[0, -1], 0], "o", ms=6, label=f"object before / after the jump ({mode})")
    ax.set_xlabel("y [m] (robot's right)")
    ax.set_ylabel("x [m] (backward)")
    ax.set_title("Target jump: the hand's path, seen from above", fontsize=9)
    ax.legend(fontsize=7)
    ax.set_aspect("equal")
    fig.tight_layout()
    path = out / "hand_path_target_jump.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


def run_demo(model: str | Path, out_dir: str | Path, trials: int = 20, scenarios=None, progress=print) -> dict:
    """Run every scenario in both modes, write ``results.json``, plots and snapshots; return the summary."""
    from .scenarios import SCENARIOS

    scenarios = tuple(scenarios or SCENARIOS)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("spawn")
    results, tasks = ctx.Queue(), ctx.Queue()
    # Blocks of a few trials, coupled ones first: both workers pull the next block when
    # they finish one, so neither waits for the other (coupled trials run longer: they
    # lift and hold), and each builds a new service and sim only when the mode changes.
    for coupled in (True, False):
        for scenario in scenarios:
            for first in range(0, trials, _BLOCK):
                tasks.put((coupled, scenario, list(range(first, min(trials, first + _BLOCK)))))
    workers = [ctx.Process(target=_worker, args=(str(model), tasks, str(out), results)) for _ in range(_WORKERS)]
    for w in workers:
        w.start()
    done, errors, all_trials, logs = 0, [], [], {}
    total = 2 * trials * len(scenarios)
    t0 = time.perf_counter()
    while done < len(workers):
        kind, mode, payload, log = results.get(timeout=900)
        if kind == "done":
            done += 1
        elif kind == "error":
            errors.append(f"{mode}: {payload}")
        else:
            all_trials.append(payload)
            if log:
                logs[(payload["scenario"], mode)] = {"log": log, "onset_s": payload["onset_s"]}
            mark = "grasped" if payload["success"] else "failed "
            extra = " (premature closure)" if payload["premature_closure"] else ""
            progress(
                f"  [{time.perf_counter() - t0:5.0f} s] {len(all_trials):3d}/{total} {payload['scenario']:<15} {mode:<9}"
                f" seed {payload['seed']}: {mark}{extra}"
            )
    for w in workers:
        w.join(10)
    if errors:
        raise RuntimeError("the demo failed: " + "; ".join(errors))
    all_trials.sort(key=lambda t: (scenarios.index(t["scenario"]), not t["coupled"], t["seed"]))
    summary = summarise(all_trials)
    (out / "results.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "trials.json").write_text(json.dumps(all_trials, indent=1) + "\n")
    _plots(out, logs)
    return summary
