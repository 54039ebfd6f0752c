"""The end-to-end demo: the service and the PyBullet client in lockstep over Zenoh, in every mode.

Each trial runs on a Ray worker (:mod:`cds_service.parallel`, one CPU a trial; a local
Ray by default, a cluster with ``--address``) that keeps its rig across trials: a
:class:`~cds_service.service.transport.node.ServiceNode` on a thread, an embedded Zenoh peer on a
loopback port, in the trial's mode, and its own simulation client connected to it:
every joint state and command crosses a real Zenoh session
(:mod:`~cds_service.experiments.trial`, the same workers ``cds sweep`` uses).
Seeds are shared, so both modes see the same placements, onsets and jump sizes.

Seeds: every choice made so far by looking at trial outcomes (the catch offset, the
physics substeps, the finger armature, the onset distances) was made on the
*tuning seeds* :data:`TUNING_SEEDS` (1000-29999). The demo reports on trials from
:data:`DEFAULT_SEED_BASE` on (50000 + k), which no tuning has seen; ``cds demo
--seed-base N`` picks another set (a base inside the tuning seeds is reported as
in-sample).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .trial import DEFAULT_SEED_BASE, TUNING_SEEDS

__all__ = [
    "Cell",
    "run_cells",
    "run_demo",
    "summarise",
    "reopened",
    "format_table",
    "figures_markdown",
    "TUNING_SEEDS",
    "DEFAULT_SEED_BASE",
    "DEMO_TRIALS",
    "DEMO_FIG13_TRIALS",
    "REOPENED_RAD",
    "REOPENED_MM",
    "FIG13_INSTANTS_M",
]

#: ``cds demo``'s trials per scenario and mode, and per mode at each of Fig. 13's instants:
#: a view of the mechanism in a few minutes. The full tables (20 seeds a cell) and the
#: success maps come from ``make experiments`` (``sweeps/paper.toml`` through ``cds sweep``).
DEMO_TRIALS = 6
DEMO_FIG13_TRIALS = 2
#: A trial re-opened when its index proximal joint opened by at least this much after the onset [rad]
#: (about 3 deg; the paper's Figs. 8, 11 and 13 show this joint): the iCub profile's ``reopen.at_least``,
#: and the threshold of rows written before the profile gave one.
REOPENED_RAD = 0.05
#: A trial's aperture re-opened "untouched" when it rose by at least this much [mm] within 0.5 s of
#: the onset, before the hand first touched the object (a gripper pushed open by the object does not count).
REOPENED_MM = 5.0


def reopened(row: dict, times: float = 1.0) -> bool:
    """True when a trial's recorded finger joint re-opened by ``times`` its profile's threshold.

    The threshold is the row's ``reopen_at_least`` (the profile's), :data:`REOPENED_RAD` in rows
    written before the profile gave one; a trial without an onset did not re-open.
    """
    return (row.get("reopen_rad") or 0.0) >= times * (row.get("reopen_at_least") or REOPENED_RAD)


#: Fig. 13's three instants of the grasp switch: the hand's distance from the object [m] early,
#: in the middle and late in the reach (which starts about 0.24 m out).
FIG13_INSTANTS_M = {"early": 0.17, "middle": 0.11, "late": 0.06}


@dataclass(frozen=True)
class Cell:
    """Trials of one scenario with one setting of its parameters, in every mode.

    Attributes:
        label: The cell's name in the results (the scenario's, for its default parameters).
        scenario: One of :data:`~cds_service.sim.scenarios.SCENARIOS`.
        params: Overrides of the scenario's parameters (:func:`~cds_service.sim.scenarios.scenario_params`).
        trials: Trials per mode; trial k has seed ``seed_base + k`` in every mode.
        record: Whether the first trial of each mode keeps its time series (plots, GIFs).
    """

    label: str
    scenario: str
    params: dict = field(default_factory=dict)
    trials: int = 20
    record: bool = True


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _median(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def _params(value) -> dict:
    """A trial's scenario parameters (a dict, or its JSON text as a Parquet row holds it)."""
    return json.loads(value) if isinstance(value, str) else dict(value or {})


def summarise(trials: list[dict]) -> dict:
    """Per cell (a scenario and its parameters) and mode: successes, closures, times, re-openings, gains.

    ``reopen_rad_mean``/``_median`` are the re-opening of the profile's recorded finger
    joint after the onset, in its units (the iCub's index proximal joint [rad]), and
    ``reopened`` counts the trials whose joint opened by at least the profile's threshold
    (the row's ``reopen_at_least``; :data:`REOPENED_RAD` in rows without one),
    ``reopened_twice`` by twice it; ``reopened_untouched`` counts the trials whose aperture
    rose by at least :data:`REOPENED_MM` before the hand first touched the object after the
    onset (fingers the object pushed open do not count); ``reopen_mm_mean`` is the
    aperture's rise (the measure of the grasp the trial started with, the same all trial).
    ``explicit_step_share`` is the share of the ticks after the onset whose slave step was
    Algorithm 1's explicit one (None when the mode has no coupled step); ``c_predicted``
    is the range of the gain c = alpha beta the service predicted at the perturbations from
    the hand's speed (None without one), from the hand's measured mean speeds before the onset
    ``speed_before_m_s`` (their range); for ``falling_object``, ``palm_up_before_contact``
    counts the trials whose palm came within 30 deg of facing up before the ball first
    touched the hand, and ``flight_s`` is the flight times drawn; ``ik_orientation_error_peak_rad``
    is the largest orientation error the IK left after the onset in any trial. A trial whose
    perturbation was refused (``refused``: the robot within the scenario's clearance of the
    object's new place) is no trial of the hand: it is left out of every figure and counted
    in the cell's ``refused``.
    """
    out: dict = {}
    refused: dict = {}
    for t in trials:
        mode = t.get("mode") or ("coupled" if t["coupled"] else "uncoupled")
        label = t.get("cell") or t["scenario"]
        if t.get("refused"):  # the perturbation could not be made: counted apart, not a trial of the hand
            refused.setdefault(label, {}).setdefault(mode, []).append(t)
            continue
        out.setdefault(label, {}).setdefault(mode, []).append(t)
    for label, modes in refused.items():
        for mode in modes:
            out.setdefault(label, {}).setdefault(mode, [])
    for label, modes in out.items():
        for mode, ts in modes.items():
            apart = refused.get(label, {}).get(mode, [])
            modes[mode] = _cell(ts, (ts or apart)[0]) | {"refused": len(apart)}
    return out


def _cell(ts: list[dict], like: dict) -> dict:
    """One cell of :func:`summarise` from its trials (none when every trial of it was refused; ``like``: one of them)."""
    times = [t["time_to_grasp_s"] for t in ts if t.get("time_to_grasp_s") is not None]
    ticks = sum(t.get("ticks_after_onset", 0) for t in ts)
    rads = [t.get("reopen_rad") for t in ts]
    gains = [t["c_predicted"] for t in ts if t.get("c_predicted") is not None]
    speeds = [t["speed_before_m_s"] for t in ts if t.get("speed_before_m_s") is not None]
    cell = {
        "scenario": like["scenario"],
        "params": _params(like.get("params")),
        "trials": len(ts),
        "successes": sum(int(bool(t.get("success"))) for t in ts),
        "premature_closures": sum(int(bool(t.get("premature_closure"))) for t in ts),
        "mean_time_to_grasp_s": _mean(times),
        "converged": len(times),
        "reopen_mm_mean": _mean([t.get("reopen_mm") for t in ts]),
        "reopened_untouched": sum(int((t.get("reopen_free_mm") or 0.0) >= REOPENED_MM) for t in ts),
        "reopen_rad_mean": _mean(rads),
        "reopen_rad_median": _median(rads),
        "reopened": sum(int(reopened(t)) for t in ts),
        "reopened_twice": sum(int(reopened(t, 2.0)) for t in ts),
        "reopen_delay_s_mean": _mean([t.get("reopen_delay_s") for t in ts]),
        "explicit_step_share": sum(t.get("explicit_ticks", 0) for t in ts) / ticks if ticks else None,
        "c_predicted": [min(gains), max(gains)] if gains else None,
        "speed_before_m_s": [min(speeds), max(speeds)] if speeds else None,
    }
    if cell["scenario"] == "falling_object":
        cell["palm_up_before_contact"] = sum(int(bool(t.get("palm_up_before_contact"))) for t in ts)
        flights = [t["flight_s"] for t in ts if t.get("flight_s") is not None]
        cell["flight_s"] = [min(flights), max(flights)] if flights else None
    peaks = [t["ik_orientation_error_peak_rad"] for t in ts if t.get("ik_orientation_error_peak_rad") is not None]
    cell["ik_orientation_error_peak_rad"] = max(peaks) if peaks else None
    return cell


def format_table(summary: dict) -> str:
    """The results as a text table (one machine's run; another's agrees within the counts' intervals)."""
    w = max([24, *(len(label) + 2 for label in summary)])
    lines = [
        f"{'cell':<{w}}{'mode':<11}{'success':>9}{'premature':>11}{'time to grasp':>15}"
        f"{'re-opened':>11}{'twice':>10}{'joint':>9}{'re-open mm':>12}{'untouched':>11}{'explicit':>10}"
        f"{'palm up':>9}"
    ]
    for label, modes in summary.items():
        for mode in ("coupled", "uncoupled", "clocked"):
            if mode not in modes:
                continue
            c = modes[mode]
            rate = f"{c['successes']}/{c['trials']}"
            t = "-" if c["mean_time_to_grasp_s"] is None else f"{c['mean_time_to_grasp_s']:.2f} s"
            mm = "-" if c["reopen_mm_mean"] is None else f"{c['reopen_mm_mean']:.1f}"
            rad = "-" if c["reopen_rad_median"] is None else f"{c['reopen_rad_median']:.3f}"
            share = "-" if c["explicit_step_share"] is None else f"{100 * c['explicit_step_share']:.0f} %"
            palm = f"{c['palm_up_before_contact']}/{c['trials']}" if "palm_up_before_contact" in c else "-"
            perturbed = c["scenario"] != "reach"
            reopened = f"{c['reopened']}/{c['trials']}" if perturbed else "-"
            tenth = f"{c['reopened_twice']}/{c['trials']}" if perturbed else "-"
            free = f"{c['reopened_untouched']}/{c['trials']}" if perturbed else "-"
            lines.append(
                f"{label:<{w}}{mode:<11}{rate:>9}{c['premature_closures']:>11}{t:>15}{reopened:>11}{tenth:>10}"
                f"{rad:>9}{mm:>12}{free:>11}{share:>10}{palm:>9}"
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

    written: list[Path] = []
    scenarios = sorted({s for s, _ in logs if "@" not in s})
    if not scenarios:
        return written
    fig, axes = plt.subplots(len(scenarios), 1, figsize=(7, 2.4 * len(scenarios)), squeeze=False)
    for ax, scenario in zip(axes[:, 0], scenarios, strict=True):
        for mode, style in (("coupled", "-"), ("uncoupled", "--"), ("clocked", ":")):
            entry = logs.get((scenario, mode))
            if not entry or not entry["log"].get("t"):
                continue
            log = entry["log"]
            ax.plot(log["t"], np.rad2deg(log["closure"]), style, label=f"{mode}: index proximal joint")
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

    jumps = {m: e for m in ("coupled", "uncoupled") if (e := logs.get(("target_jump", m))) and e["log"].get("t")}
    if jumps:  # a run without the target jump (e.g. `--scenarios reach`) has no path to draw
        written.append(_plot_hand_path(out, jumps))
    return written


def _plot_hand_path(out: Path, jumps: dict) -> Path:
    """The target jump seen from above: per mode the hand's path, the object before and after the jump, where it ended."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for mode, style, colour in (("coupled", "-", "tab:blue"), ("uncoupled", "--", "tab:red")):
        if (entry := jumps.get(mode)) is None:
            continue
        log = entry["log"]
        hand, obj = np.array(log["hand"]), np.array(log["object"])
        ax.plot(hand[:, 1], hand[:, 0], style, color=colour, label=f"hand, {mode}")
        ax.plot(obj[0, 1], obj[0, 0], "o", mfc="none", color=colour, ms=7, label=f"object before the jump ({mode})")
        if entry["onset_s"] is not None:
            moved = obj[min(int(np.searchsorted(log["t"], entry["onset_s"])) + 1, len(obj) - 1)]
            ax.plot(moved[1], moved[0], "o", color=colour, ms=6, label=f"object after the jump ({mode})")
        ax.plot(obj[-1, 1], obj[-1, 0], "x", color=colour, ms=7, label=f"object at the trial's end ({mode})")
    ax.set_xlabel("y [m] (robot's right)")
    ax.set_ylabel("x [m] (backward)")
    ax.set_title("Target jump: the hand's path, seen from above", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    ax.set_aspect("equal")
    fig.tight_layout()
    path = out / "hand_path_target_jump.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _model_index_joint(grasp_set, grasp: str, distance: np.ndarray, profile=None) -> np.ndarray:
    """What ``grasp``'s inference model asks of the recorded finger joint at each hand distance [m].

    The joint the trials record (the profile's re-opening joint, signed to grow as the hand
    closes: the iCub's index proximal [rad]), through the profile's hand map.
    """
    from ..kinematics.profile import load_profile

    arm = load_profile(profile).arm()
    g = grasp_set[grasp]
    j = arm.hand.joints.index(arm.reopen_joint)
    # The fingers are the first slave (GraspModel checks); Psi is the hand's distance.
    motors = [g.final_fingers + g.cds.infer(np.array([d, 0.0, 0.0]))[0] for d in distance]
    return np.array([arm.reopen_sign * arm.hand.to_joints(m)[j] for m in motors])


def _plot_fig13(out: Path, logs: dict, model: Path, profile=None) -> Path | None:
    """Fig. 13 on the robot: the index proximal joint around a pinch-to-power switch at three instants.

    Each panel: the joint in every mode, the switch (grey line), and what each grasp's
    learned model asks at the hand's distance (dashed: the pinch's, dotted: the power
    grasp's), so that the coupled hand can be seen leaving one model for the other.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..cds.grasp_set import GraspSet

    cells = [f"pinch_to_power@{name}" for name in FIG13_INSTANTS_M]
    if not any((c, "coupled") in logs for c in cells):
        return None
    grasps = GraspSet.load(model)
    fig, axes = plt.subplots(1, len(cells), figsize=(4.2 * len(cells), 3.4), sharey=True, squeeze=False)
    colours = {"coupled": "tab:blue", "uncoupled": "tab:red", "clocked": "tab:green"}
    for ax, cell, (name, dist) in zip(axes[0], cells, FIG13_INSTANTS_M.items(), strict=True):
        for mode, colour in colours.items():
            entry = logs.get((cell, mode))
            if not entry or not entry["log"].get("t"):
                continue
            log = entry["log"]
            ax.plot(log["t"], np.rad2deg(log["closure"]), color=colour, lw=1.5, label=mode)
            if mode == "coupled":
                d = np.linalg.norm(np.array(log["hand"]) - np.array(log["object"]), axis=1)
                for grasp, style in (("pinch", "--"), ("power_palm_down", ":")):
                    ax.plot(
                        log["t"], np.rad2deg(_model_index_joint(grasps, grasp, d, profile)), style, color="k", lw=1,
                        label=f"{grasp}: the model at the hand's distance",
                    )  # fmt: skip
                if entry["onset_s"] is not None:
                    ax.axvline(entry["onset_s"], color="gray", lw=1)
        ax.set_xlim(0.0, 1.6)  # the reach and the grasp; the hand then rests on the object
        ax.set_title(f"switch {name}: hand {100 * dist:.0f} cm from the object", fontsize=9)
        ax.set_xlabel("time [s]")
    axes[0, 0].set_ylabel("index proximal joint [deg]")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, loc="lower center", ncol=5, frameon=False)
    fig.suptitle("Pinch to power (cf. paper Fig. 13): the larger aperture is the smaller joint value", fontsize=9)
    fig.tight_layout(rect=(0.0, 0.07, 1.0, 1.0))
    path = out / "fig13_pinch_to_power.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def cell_tasks(cells, modes, seed_base: int = DEFAULT_SEED_BASE, overrides: dict | None = None) -> list[dict]:
    """The trials of ``cells`` in every mode, as tasks for :func:`~cds_service.experiments.trial.run_trials`.

    Coupled trials first (they run longest: they lift and hold); the first trial of each
    scenario's own cell in each mode keeps its time series, a snapshot and animation
    frames, and its coupled run is recorded as MCAP. ``overrides`` is every trial's service
    configuration (``{"robot.profile": "panda"}``, say).
    """
    tasks = []
    for mode in modes:
        for cell in cells:
            for k in range(cell.trials):
                first = k == 0 and cell.record
                main = first and cell.label == cell.scenario  # the scenario's own cell: snapshots and GIFs
                tasks.append(
                    {
                        "label": cell.label,
                        "scenario": cell.scenario,
                        "mode": mode,
                        "seed": seed_base + k,
                        "params": dict(cell.params),
                        "record": first,
                        "snapshot": main,
                        "frames": main,
                        "recording": main and mode == "coupled",
                        **({"overrides": dict(overrides)} if overrides else {}),
                    }
                )
    return tasks


def _run_cells_ray(model, out: Path, cells, modes, seed_base: int, progress, address=None, overrides=None):
    from ..cds.grasp_set import GraspSet
    from .trial import run_trials

    tasks = cell_tasks(cells, modes, seed_base, overrides)
    grasp_set = GraspSet.load(model).to_dict()
    all_trials, logs, errors = [], {}, []
    t0 = time.perf_counter()
    for i, row, artifacts in run_trials(grasp_set, tasks, address=address):
        task = tasks[i]
        label, mode = task["label"], task["mode"]
        if row.get("error"):
            errors.append(f"{label} {mode} seed {task['seed']}: {row['error']}")
            continue
        if "snapshot.png" in artifacts:
            (out / f"snapshot_{label}_{mode}.png").write_bytes(artifacts["snapshot.png"])
        if "frames" in artifacts:
            np.save(out / f"frames_{label}_{mode}.npy", artifacts["frames"])
        if "recording.mcap" in artifacts:
            (out / "recordings").mkdir(exist_ok=True)
            (out / "recordings" / f"{label}.mcap").write_bytes(artifacts["recording.mcap"])
        log = row.pop("log", None)
        summary = row | {"cell": label, "params": task["params"]}
        all_trials.append(summary)
        if log:
            logs[(label, mode)] = {"log": log, "onset_s": summary["onset_s"]}
        mark = "refused" if summary.get("refused") else "grasped" if summary["success"] else "failed "
        extra = " (premature closure)" if summary["premature_closure"] else ""
        progress(
            f"  [{time.perf_counter() - t0:5.0f} s] {len(all_trials):3d}/{len(tasks)} {label:<24} {mode:<9}"
            f" seed {summary['seed']}: {mark}{extra}"
        )
    return all_trials, logs, errors


def run_cells(
    model: str | Path,
    out_dir: str | Path,
    cells,
    modes=None,
    seed_base: int = DEFAULT_SEED_BASE,
    progress=print,
    address: str | None = None,
    overrides: dict | None = None,
) -> tuple[list[dict], dict]:
    """Run every cell in every mode on Ray workers; returns the trials and the recorded logs.

    Trial k of every cell and mode has seed ``seed_base + k``; ``modes`` defaults to
    coupled, uncoupled and clocked (:data:`~cds_service.sim.scenarios.MODES`).
    """
    from ..sim.scenarios import MODES, scenario_params

    cells = tuple(cells)
    modes = tuple(modes or MODES)
    for cell in cells:
        scenario_params(cell.scenario, **cell.params)  # a bad cell is refused before anything runs
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    most = max(c.trials for c in cells)
    if set(range(seed_base, seed_base + most)) & set(TUNING_SEEDS):
        progress(f"  note: seeds {seed_base}..{seed_base + most - 1} overlap the tuning seeds: figures are in-sample")
    order = [c.label for c in cells]
    all_trials, logs, errors = _run_cells_ray(model, out, cells, modes, seed_base, progress, address, overrides)
    if errors:
        raise RuntimeError("the demo failed: " + "; ".join(errors))
    all_trials.sort(key=lambda t: (order.index(t["cell"]), modes.index(t["mode"]), t["seed"]))
    return all_trials, logs


def demo_cells(trials: int = 20, scenarios=None, fig13_trials: int = 3) -> list[Cell]:
    """The demo's cells: every scenario at its defaults, and Fig. 13's three instants of the grasp switch."""
    from ..sim.scenarios import SCENARIOS

    scenarios = tuple(scenarios or SCENARIOS)
    cells = [Cell(s, s, {}, trials) for s in scenarios]
    if "pinch_to_power" in scenarios and fig13_trials > 0:
        cells += [
            Cell(f"pinch_to_power@{name}", "pinch_to_power", {"onset_m": dist}, fig13_trials)
            for name, dist in FIG13_INSTANTS_M.items()
        ]
    return cells


def run_demo(
    model: str | Path,
    out_dir: str | Path,
    trials: int = DEMO_TRIALS,
    scenarios=None,
    progress=print,
    seed_base: int = DEFAULT_SEED_BASE,
    modes=None,
    fig13_trials: int = DEMO_FIG13_TRIALS,
    address: str | None = None,
    overrides: dict | None = None,
) -> dict:
    """Run every scenario in every mode, write ``results.json``, ``results.md``, plots and snapshots; return the summary.

    Trial k of every scenario and mode has seed ``seed_base + k``; ``modes`` defaults to
    coupled, uncoupled and clocked (:data:`~cds_service.sim.scenarios.MODES`). With
    ``pinch_to_power`` among the scenarios, ``fig13_trials`` trials per mode run the switch
    at each of :data:`FIG13_INSTANTS_M` (Fig. 13). ``overrides`` configures every trial's
    service and simulation (``{"robot.profile": "panda"}`` runs the Panda).
    """
    from ..sim.scenarios import MODES

    modes = tuple(modes or MODES)
    cells = demo_cells(trials, scenarios, fig13_trials)
    out = Path(out_dir)
    t0 = time.perf_counter()
    all_trials, logs = run_cells(model, out, cells, modes, seed_base, progress, address=address, overrides=overrides)
    from .rows import read_rows, write_rows

    # One row per trial (the sweeps' format); results.json is summarised from the same rows.
    write_rows(out / "trials.parquet", all_trials)
    summary = summarise(read_rows(out / "trials.parquet"))
    seconds = time.perf_counter() - t0
    (out / "results.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "trials.json").write_text(json.dumps(all_trials, indent=1) + "\n")
    tuning = [TUNING_SEEDS.start, TUNING_SEEDS.stop - 1]
    run = {"seed_base": seed_base, "seeds": [seed_base, seed_base + trials - 1], "tuning_seeds": tuning}
    (out / "run.json").write_text(json.dumps(run | {"seconds": seconds}, indent=1) + "\n")
    run["demonstrations_reach_s"] = demonstrations_reach_s(out / "demos", (overrides or {}).get("robot.profile"))
    (out / "results.md").write_text(results_markdown(summary, run, gains_report(model)))
    _plots(out, logs)
    _plot_reopening(out, all_trials)
    _plot_fig13(out, logs, Path(model), (overrides or {}).get("robot.profile"))
    for cell in cells:
        if cell.label == cell.scenario:
            _animation(out, cell.label, modes, logs)
    return summary


#: How near the target [m] a demonstration's hand must come for its reach to be over (its time to grasp).
DEMO_REACH_M = 0.01


def demonstrations_reach_s(directory: Path, profile=None) -> dict | None:
    """The unperturbed demonstrations' own reach time: when the hand first came within DEMO_REACH_M of the target.

    ``{"mean", "min", "max", "trials"}`` [s], over the trials in ``directory`` that come that
    near; None when there is no such directory or trial.
    """
    if not Path(directory).is_dir() or not any(Path(directory).glob("*.npz")):
        return None
    from ..demos import scan_demonstrations
    from ..kinematics.profile import load_profile

    prof = load_profile(profile)
    trials, _ = scan_demonstrations(directory, grasps=tuple(prof.grasps), hand=prof.arm().hand)
    times = []
    for tr in trials:
        if tr.perturbed:
            continue
        near = np.flatnonzero(np.linalg.norm(tr.hand_pos - tr.target_pos, axis=1) < DEMO_REACH_M)
        if near.size:
            times.append(float(tr.t[near[0]] - tr.t[0]))
    if not times:
        return None
    return {"mean": float(np.mean(times)), "min": min(times), "max": max(times), "trials": len(times)}


def gains_report(model) -> str:
    """The grasp set's alpha/beta relations as ``cds learn`` reports them (whether each slope is used)."""
    from ..cds.grasp_set import GraspSet

    ab = GraspSet.load(Path(model)).alpha_beta
    fit = ab.gain_vs_speed
    edge = (
        f"\n  (fitted over mean hand speeds {fit.x_min:.3f}-{fit.x_max:.3f} m/s: a speed outside is predicted"
        " at the nearer edge)"
        if fit is not None and fit.x_min is not None and fit.x_max is not None
        else ""
    )
    return "\n".join(ab.describe()) + edge


def results_markdown(summary: dict, run: dict, gains: str = "") -> str:
    """The run's table as markdown, with where its seeds came from and the gains' relations (written by ``cds demo``)."""
    lo, hi = run["seeds"]
    head = (
        "# `cds demo` results\n\n"
        f"Written by `cds demo` from its own run: seeds {lo}-{hi} (tuning seeds "
        f"{run['tuning_seeds'][0]}-{run['tuning_seeds'][1]}), one machine. The learned models are the same\n"
        "on every OpenBLAS kernel (`cds bench kernels`); a trial's contacts can still tip on the rounding of the run,\n"
        "so another CPU's counts agree within their Wilson intervals, not trial for trial.\n\n"
    )
    reach = run.get("demonstrations_reach_s")
    if reach:
        head += (
            f"The demonstrations' own reach, to within {100 * DEMO_REACH_M:g} cm of the target:"
            f" {reach['mean']:.2f} s on average ({reach['min']:.2f}-{reach['max']:.2f} s, {reach['trials']}"
            " unperturbed trials), beside the time to grasp below.\n\n"
        )
    return head + figures_markdown(summary, gains)


#: What each column of :func:`format_table` counts.
COLUMNS = (
    "Columns: success; premature closures; mean time to grasp (from the trial's start to the first tick from\n"
    "which the hand held the object to the end of the hold: touched by both sides of the hand, the thumb's and\n"
    "the rest's, or carried by it alone, a caught ball; over the trials that lifted and held it: one physical\n"
    "event in every mode); trials whose recorded finger joint\n"
    "(the robot profile's: the iCub's index proximal) re-opened after the onset by at least the\n"
    f"profile's threshold (the iCub's: {REOPENED_RAD} rad) and by twice it; the median re-opening of that\n"
    "joint [rad, or m for a prismatic one]; the aperture's mean rise [mm]; trials whose aperture rose\n"
    f"by >= {REOPENED_MM:g} mm before the hand touched the object; the share of Algorithm 1's\n"
    "explicit slave steps after the onset; palm up before the ball's first contact.\n"
)


def figures_markdown(summary: dict, gains: str = "") -> str:
    """:func:`summarise`'s figures as markdown: the table, the predicted gains and flights, the gains' relation."""
    gain_lines = [
        f"- `{label}` {mode}: c = alpha beta predicted {c['c_predicted'][0]:.3f}-{c['c_predicted'][1]:.3f}"
        + (
            f" from hand speeds {c['speed_before_m_s'][0]:.3f}-{c['speed_before_m_s'][1]:.3f} m/s before the onset"
            if c.get("speed_before_m_s")
            else ""
        )
        for label, modes in summary.items()
        for mode, c in modes.items()
        if mode == "coupled" and c.get("c_predicted")
    ]
    apart = [
        f"- `{label}` {mode}: {c['refused']} trial(s) refused, not counted above (the jump asked for would have"
        " put the object within the clearance of the robot)"
        for label, modes in summary.items()
        for mode, c in modes.items()
        if c.get("refused")
    ]
    flights = [
        f"- `{label}`: flight {c['flight_s'][0]:.2f}-{c['flight_s'][1]:.2f} s"
        for label, modes in summary.items()
        for mode, c in modes.items()
        if mode == "coupled" and c.get("flight_s")
    ]
    relations = (
        "\nThe gain c = alpha beta is predicted at every perturbation from the hand's speed before it, by the\n"
        "relation `cds learn` fitted to the perturbed demonstrations (a slope that is not significant is not used:\n"
        "the mean stands in):\n\n```\n" + gains.strip("\n") + "\n```\n"
        if gains
        else ""
    )
    return (
        COLUMNS
        + "\n```\n"
        + format_table(summary)
        + "\n```\n\n"
        + "\n".join(gain_lines + apart + flights)
        + "\n"
        + relations
    )


#: The strip under each panel of an animation: the aperture over time [pixels high].
STRIP_PX = 110


def _animation(out: Path, scenario: str, modes, logs: dict | None = None) -> Path | None:
    """An animated GIF of the first trial of ``scenario`` in every mode, side by side (from the saved frames).

    Each panel is the camera on the hand and its object (:data:`~cds_service.sim.scenarios.FRAME_SIZE`),
    and under it the hand's aperture over the reach (``logs``: the recorded trials), a cursor at
    the frame's time and the perturbation's onset marked: the fingers opening and closing.
    """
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
    height, width = next(iter(clips.values())).shape[1:3]
    traces = {mode: (logs or {}).get((scenario, mode)) for mode in clips}
    span = n * 0.1
    top = max([1e-3, *(1e3 * float(np.max(r["log"]["aperture"])) for r in traces.values() if r)])
    panels = []
    for i in range(n):
        image = Image.new("RGB", (width * len(clips), height + STRIP_PX), (255, 255, 255))
        draw = ImageDraw.Draw(image)
        for k, (mode, clip) in enumerate(clips.items()):
            image.paste(Image.fromarray(clip[min(i, len(clip) - 1)]), (k * width, 0))
            draw.text((k * width + 8, 6), f"{mode}  t = {0.1 * i:.1f} s", fill=(20, 20, 20))
            _strip(draw, (k * width, height, width, STRIP_PX), traces[mode], 0.1 * i, span, top)
        panels.append(image.convert("P", palette=Image.Palette.ADAPTIVE, colors=96))
    path = out / f"{scenario}.gif"
    panels[0].save(path, save_all=True, append_images=panels[1:], duration=100, loop=0, optimize=True)
    return path


def _strip(draw, box, trace: dict | None, now: float, span: float, top_mm: float) -> None:
    """The aperture [mm] against time under one panel: its trace to ``now``, the onset, the axis."""
    x0, y0, w, h = box
    pad, bottom = 8, y0 + h - 18
    draw.text((x0 + pad, y0 + 2), f"aperture (0-{top_mm:.0f} mm)", fill=(60, 60, 60))
    draw.line([(x0 + pad, bottom), (x0 + w - pad, bottom)], fill=(150, 150, 150))
    if not trace:
        return

    def xy(t: float, mm: float) -> tuple[float, float]:
        return x0 + pad + (w - 2 * pad) * min(t / span, 1.0), bottom - (h - 36) * mm / top_mm

    t, ap = np.asarray(trace["log"]["t"]), 1e3 * np.asarray(trace["log"]["aperture"])
    shown = t <= now
    if shown.sum() > 1:
        draw.line([xy(a, b) for a, b in zip(t[shown][::2], ap[shown][::2], strict=True)], fill=(30, 90, 200), width=2)
    if trace.get("onset_s") is not None:
        x = xy(trace["onset_s"], 0.0)[0]
        draw.line([(x, y0 + 16), (x, bottom)], fill=(200, 40, 40))
        draw.text((x + 3, bottom + 2), "onset", fill=(200, 40, 40))
    draw.line([(xy(now, 0.0)[0], bottom - 4), (xy(now, 0.0)[0], bottom + 4)], fill=(20, 20, 20), width=2)
