"""The end-to-end demo: the service and the PyBullet client in lockstep over Zenoh, in every mode.

One worker process per usable core (two on the 2-core machines here) shares the work:
blocks of a few trials of one scenario in one mode, pulled from a queue. A worker runs each block on its own service (a
:class:`~cds_service.service.node.ServiceNode` on a thread, an embedded Zenoh peer
on a loopback port, in the block's mode) and its own simulation client
connected to it: every joint state and command crosses a real Zenoh session.
Seeds are shared, so both modes see the same placements, onsets and jump sizes.

Seeds: every choice made so far by looking at trial outcomes (the catch offset, the
physics substeps, the finger armature, the onset distances) was made on the
*tuning seeds* :data:`TUNING_SEEDS` (1000-29999). The demo reports on trials from
:data:`DEFAULT_SEED_BASE` on (50000 + k), which no tuning has seen; ``cds demo
--seed-base N`` picks another set (a base inside the tuning seeds is reported as
in-sample).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import queue
import time
from pathlib import Path

import numpy as np

__all__ = ["run_demo", "summarise", "format_table", "TUNING_SEEDS", "DEFAULT_SEED_BASE", "REOPENED_MM"]

_BLOCK = 3  # trials per block of work (small: the last blocks leave one worker idle for less)
#: The seeds every tuning decision was made on; the demo's figures come from others.
TUNING_SEEDS = range(1000, 30000)
#: Where the reported trials' seeds start (held out from tuning).
DEFAULT_SEED_BASE = 50000
#: A trial re-opened when its aperture rose by at least this much after the onset [mm].
REOPENED_MM = 5.0


def _worker(model: str, tasks, out_dir: str, results, seed_base: int) -> None:
    """Run blocks of trials from ``tasks`` until it is empty (a new rig whenever the mode changes)."""
    from ..cds.grasp_set import GraspSet
    from ..sim.scenarios import ScenarioRunner
    from .rig import SimRig

    rig = runner = None
    try:
        while True:
            try:
                mode, scenario, seeds = tasks.get(timeout=1.0)
            except queue.Empty:
                break
            if rig is None or runner is None or rig.mode != mode:
                if rig is not None:
                    rig.close()
                rig = SimRig(GraspSet.load(model), mode)
                runner = ScenarioRunner(rig.client, mode)
            for k in seeds:
                t0 = time.perf_counter()
                snap = Path(out_dir) / f"snapshot_{scenario}_{mode}.png" if k == 0 else None
                frames: list | None = [] if k == 0 else None
                with _recording(rig, out_dir, scenario, mode, k):
                    res = runner.run(scenario, seed=seed_base + k, record=k == 0, snapshot=snap, frames=frames)
                if frames:
                    np.save(Path(out_dir) / f"frames_{scenario}_{mode}.npy", np.stack(frames))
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


@contextlib.contextmanager
def _recording(rig, out_dir: str, scenario: str, mode: str, k: int):
    """The first coupled trial of each scenario recorded as MCAP (``recordings/<scenario>.mcap``; needs the ros2 extra)."""
    if k != 0 or mode != "coupled":
        yield
        return
    try:
        from ..service.recording import Recorder
    except ImportError:  # without rosbags and mcap the demo runs, unrecorded
        yield
        return
    # On the sim client's own session: it publishes the joint states, targets and grasps, and
    # receives the service's commands and status (peers do not forward for one another).
    with Recorder(rig.client.session, rig.config.service.robot_id, Path(out_dir) / "recordings" / f"{scenario}.mcap"):
        yield


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def summarise(trials: list[dict]) -> dict:
    """Per scenario and mode: trials, successes, premature closures, time to grasp, re-opening, explicit steps.

    ``reopen_mm_mean`` and ``reopen_rad_mean`` average the trials' re-opening after the
    onset, ``reopened`` counts those of at least :data:`REOPENED_MM`; ``explicit_step_share``
    is the share of the ticks after the onset whose slave step was Algorithm 1's explicit
    one (None when the mode has no coupled step); for ``falling_object``,
    ``palm_up_before_contact`` counts the trials whose palm came within 30 deg of facing
    up before the ball first touched the hand; ``ik_orientation_error_peak_rad`` is the largest
    orientation error the IK left after the onset in any trial.
    """
    out: dict = {}
    for t in trials:
        mode = t.get("mode") or ("coupled" if t["coupled"] else "uncoupled")
        out.setdefault(t["scenario"], {}).setdefault(mode, []).append(t)
    for scenario, modes in out.items():
        for mode, ts in modes.items():
            times = [t["time_to_grasp_s"] for t in ts if t["time_to_grasp_s"] is not None]
            ticks = sum(t.get("ticks_after_onset", 0) for t in ts)
            cell = {
                "trials": len(ts),
                "successes": sum(int(t["success"]) for t in ts),
                "premature_closures": sum(int(t["premature_closure"]) for t in ts),
                "mean_time_to_grasp_s": _mean(times),
                "converged": len(times),
                "reopen_mm_mean": _mean([t.get("reopen_mm") for t in ts]),
                "reopen_rad_mean": _mean([t.get("reopen_rad") for t in ts]),
                "reopened": sum(int((t.get("reopen_mm") or 0.0) >= REOPENED_MM) for t in ts),
                "reopen_delay_s_mean": _mean([t.get("reopen_delay_s") for t in ts]),
                "explicit_step_share": sum(t.get("explicit_ticks", 0) for t in ts) / ticks if ticks else None,
            }
            if scenario == "falling_object":
                cell["palm_up_before_contact"] = sum(int(bool(t.get("palm_up_before_contact"))) for t in ts)
            peaks = [
                t["ik_orientation_error_peak_rad"] for t in ts if t.get("ik_orientation_error_peak_rad") is not None
            ]
            cell["ik_orientation_error_peak_rad"] = max(peaks) if peaks else None
            modes[mode] = cell
    return out


def format_table(summary: dict) -> str:
    """The results as a text table."""
    lines = [
        f"{'scenario':<16}{'mode':<11}{'success':>10}{'premature':>11}{'time to grasp':>15}"
        f"{'re-opened':>11}{'re-open mm':>12}{'explicit':>10}{'palm up':>9}"
    ]
    for scenario, modes in summary.items():
        for mode in ("coupled", "uncoupled", "clocked"):
            if mode not in modes:
                continue
            c = modes[mode]
            rate = f"{c['successes']}/{c['trials']}"
            t = "-" if c["mean_time_to_grasp_s"] is None else f"{c['mean_time_to_grasp_s']:.2f} s"
            mm = "-" if c["reopen_mm_mean"] is None else f"{c['reopen_mm_mean']:.1f}"
            share = "-" if c["explicit_step_share"] is None else f"{100 * c['explicit_step_share']:.0f} %"
            palm = f"{c['palm_up_before_contact']}/{c['trials']}" if "palm_up_before_contact" in c else "-"
            reopened = f"{c['reopened']}/{c['trials']}" if scenario != "reach" else "-"
            lines.append(
                f"{scenario:<16}{mode:<11}{rate:>10}{c['premature_closures']:>11}{t:>15}{reopened:>11}{mm:>12}"
                f"{share:>10}{palm:>9}"
            )
    return "\n".join(lines)


def _plot_reopening(out: Path, trials: list[dict], n: int = 8) -> Path | None:
    """Fig. 11's view: the aperture around the target jump's onset, several trials per mode, aligned on it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..sim.scenarios import APERTURE_WINDOW_S

    jumps = [t for t in trials if t["scenario"] == "target_jump" and t.get("aperture_around_onset")]
    if not jumps:
        return None
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    colours = {"coupled": "tab:blue", "uncoupled": "tab:red", "clocked": "tab:green"}
    for mode, colour in colours.items():
        runs = [t for t in jumps if t["mode"] == mode][:n]
        for k, t in enumerate(runs):
            y = np.array([np.nan if v is None else v for v in t["aperture_around_onset"]], dtype=float)
            x = np.arange(len(y)) * 0.01 - APERTURE_WINDOW_S[0]  # the demo's rigs tick at 100 Hz; a trial may end early
            ax.plot(x, y, color=colour, lw=1, alpha=0.7, label=f"{mode} ({len(runs)} trials)" if k == 0 else None)
    ax.axvline(0.0, color="gray", lw=1)
    ax.set_xlabel("time from the target jump [s]")
    ax.set_ylabel("hand aperture [mm]")
    ax.set_title("Target jump in the closing phase: the aperture around the onset (cf. paper Fig. 11)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "reopening_target_jump.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plots(out: Path, logs: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    scenarios = sorted({s for s, _ in logs})
    fig, axes = plt.subplots(len(scenarios), 1, figsize=(7, 2.4 * len(scenarios)), squeeze=False)
    for ax, scenario in zip(axes[:, 0], scenarios, strict=True):
        for mode, style in (("coupled", "-"), ("uncoupled", "--"), ("clocked", ":")):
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


def _collect(results, n_workers: int, total: int, progress) -> tuple[list, dict, list]:
    """The workers' trials, the recorded logs by (scenario, mode), and their errors, as they come in."""
    done, errors, all_trials, logs = 0, [], [], {}
    t0 = time.perf_counter()
    while done < n_workers:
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
    return all_trials, logs, errors


def run_demo(
    model: str | Path,
    out_dir: str | Path,
    trials: int = 20,
    scenarios=None,
    progress=print,
    seed_base: int = DEFAULT_SEED_BASE,
    modes=None,
) -> dict:
    """Run every scenario in every mode, write ``results.json``, plots and snapshots; return the summary.

    Trial k of every scenario and mode has seed ``seed_base + k``; ``modes`` defaults to
    coupled, uncoupled and clocked (:data:`~cds_service.sim.scenarios.MODES`).
    """
    from ..sim.scenarios import MODES, SCENARIOS

    scenarios = tuple(scenarios or SCENARIOS)
    modes = tuple(modes or MODES)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("spawn")
    results, tasks = ctx.Queue(), ctx.Queue()
    # Blocks of a few trials, coupled ones first: both workers pull the next block when
    # they finish one, so neither waits for the other (coupled trials run longer: they
    # lift and hold), and each builds a new service and sim only when the mode changes.
    for mode in modes:
        for scenario in scenarios:
            for first in range(0, trials, _BLOCK):
                tasks.put((mode, scenario, list(range(first, min(trials, first + _BLOCK)))))
    # One worker per usable core: each worker's physics keeps one busy.
    n_workers = max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    workers = [
        ctx.Process(target=_worker, args=(str(model), tasks, str(out), results, seed_base)) for _ in range(n_workers)
    ]
    if set(range(seed_base, seed_base + trials)) & set(TUNING_SEEDS):
        progress(f"  note: seeds {seed_base}..{seed_base + trials - 1} overlap the tuning seeds: figures are in-sample")
    for w in workers:
        w.start()
    t0 = time.perf_counter()
    all_trials, logs, errors = _collect(results, len(workers), len(modes) * trials * len(scenarios), progress)
    for w in workers:
        w.join(10)
    if errors:
        raise RuntimeError("the demo failed: " + "; ".join(errors))
    all_trials.sort(key=lambda t: (scenarios.index(t["scenario"]), modes.index(t["mode"]), t["seed"]))
    summary = summarise(all_trials)
    (out / "results.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "trials.json").write_text(json.dumps(all_trials, indent=1) + "\n")
    tuning = [TUNING_SEEDS.start, TUNING_SEEDS.stop - 1]
    run = {"seed_base": seed_base, "seeds": [seed_base, seed_base + trials - 1], "tuning_seeds": tuning}
    (out / "run.json").write_text(json.dumps(run | {"seconds": time.perf_counter() - t0}, indent=1) + "\n")
    _plots(out, logs)
    _plot_reopening(out, all_trials)
    for scenario in scenarios:
        _animation(out, scenario, modes)
    return summary


def _animation(out: Path, scenario: str, modes) -> Path | None:
    """An animated GIF of the first trial of ``scenario`` in every mode, side by side (from the saved frames)."""
    from PIL import Image, ImageDraw

    clips = {}
    for mode in modes:
        path = out / f"frames_{scenario}_{mode}.npy"
        if path.is_file():
            clips[mode] = np.load(path)
            path.unlink()
    if not clips:
        return None
    n = max(len(c) for c in clips.values())
    panels = []
    for i in range(n):
        row = np.concatenate([c[min(i, len(c) - 1)] for c in clips.values()], axis=1)
        image = Image.fromarray(row)
        draw = ImageDraw.Draw(image)
        width = row.shape[1] // len(clips)
        for k, mode in enumerate(clips):
            draw.text((k * width + 6, 4), f"{mode}  t = {0.1 * i:.1f} s", fill=(20, 20, 20))
        panels.append(image.convert("P", palette=Image.Palette.ADAPTIVE, colors=128))
    path = out / f"{scenario}.gif"
    panels[0].save(path, save_all=True, append_images=panels[1:], duration=100, loop=0, optimize=True)
    return path
