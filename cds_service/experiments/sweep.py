"""``cds sweep``: perturbation experiments over a grid of settings, on Ray, one row per trial in Parquet.

A spec (TOML) names the seeds, the modes and blocks of cells::

    [sweep]
    name = "paper"
    seeds = 20              # seeds seed_base .. seed_base + 19 (or a list of seeds)
    seed_base = 50000       # held out from tuning (1000-29999)
    modes = ["coupled", "uncoupled", "clocked"]
    robot = "panda"         # optional: a robot profile (a shipped name or a file; default: the iCub)

    [[grid]]                # every combination of the listed values
    scenario = "target_jump"
    onset_m = [0.02, 0.04, 0.06]
    jump_m = [0.04, 0.07, 0.10]

    [[random]]              # `draws` points drawn uniformly between low and high
    scenario = "target_jump"
    draws = 30
    onset_m = {low = 0.02, high = 0.12}

Keys a block may set (:data:`SWEEP_KEYS`): ``scenario``, ``label``, ``modes``, every
scenario parameter (:data:`~cds_service.sim.scenarios.PARAMETERS`: ``onset_m``, ``jump_m``,
``flight_s``, ``hold_s``, ``grasp``, ``clearance_m``, ``jump_angle_deg``), the hand speed's
scale ``speed_scale`` (the service's ``speed_scale``), the master's lift ``rise_gain`` (the
service's) and a gain override ``alpha`` with ``beta`` (the service's ``gains``). A
value is a number (every trial), a list (a grid axis), or, for a scenario parameter,
``{between = [lo, hi]}``: the scenario's own draw per trial. A spec with an unknown key, a
value outside its range or an empty grid is refused before anything runs, naming the key.

Each trial's identity (:func:`trial_key`) is its scenario, mode, settings and seed: the
results file keeps one row per identity, so ``--resume`` runs only what is missing (and
the trials that raised). The file is rewritten whole after every trial, into a temporary
file moved over the old one: a kill at any moment leaves the last complete file.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ..config import ServiceSection
from ..errors import CDSError
from ..sim.scenarios import MODES, PARAMETERS, SCENARIOS
from .rows import read_rows, write_rows
from .trial import DEFAULT_SEED_BASE

__all__ = [
    "SweepSpec",
    "SweepError",
    "load_spec",
    "parse_spec",
    "expand",
    "trial_key",
    "run_sweep",
    "read_rows",
    "write_rows",
    "SWEEP_KEYS",
    "SERVICE_KEYS",
]

#: Sweepable keys that set the service rather than the scenario.
SERVICE_KEYS = ("speed_scale", "alpha", "beta", "rise_gain")
#: The ranges the service's options allow the sweepable numbers (read from the options themselves).
_SERVICE_RANGES = {
    f.name: f.metadata["range"] for f in fields(ServiceSection) if f.name in ("speed_scale", "rise_gain")
}
_BLOCK_KEYS = ("scenario", "label", "modes", "draws")
#: Every key a block may sweep: the scenarios' parameters and the service's.
SWEEP_KEYS = (*PARAMETERS, *SERVICE_KEYS)


class SweepError(CDSError):
    """A spec that cannot run (the message names the key)."""


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, checked spec: its name, seeds, modes and trials (one dict per cell)."""

    name: str
    seeds: tuple[int, ...]
    modes: tuple[str, ...]
    cells: tuple[dict, ...]
    model: str = ""
    cpus_per_trial: float = 1.0
    source: dict = field(default_factory=dict)
    robot: str = ""

    def tasks(self) -> list[dict]:
        """Every trial: each cell in each of its modes, at each seed."""
        out = []
        for cell in self.cells:
            for mode in cell["modes"]:
                for seed in self.seeds:
                    out.append(_task(cell, mode, seed, self.robot))
        return out


def _task(cell: dict, mode: str, seed: int, robot: str = "") -> dict:
    settings = cell["settings"]
    params = {k: v for k, v in settings.items() if k not in SERVICE_KEYS}
    overrides: dict[str, object] = {"robot.profile": robot} if robot else {}
    if "speed_scale" in settings:
        overrides["service.speed_scale"] = float(settings["speed_scale"])
    if "alpha" in settings:
        overrides["service.gains"] = [float(settings["alpha"]), float(settings["beta"])]
    if "rise_gain" in settings:
        overrides["service.rise_gain"] = float(settings["rise_gain"])
    task = {
        "label": cell["label"],
        "scenario": cell["scenario"],
        "mode": mode,
        "seed": int(seed),
        "params": params,
        "settings": settings,
        "overrides": overrides,
    }
    if robot:
        task["robot"] = robot
    task["key"] = trial_key(task)
    return task


def trial_key(task: dict) -> str:
    """A trial's identity: a hash of its scenario, mode, settings and seed (what ``--resume`` skips by)."""
    ident = {
        "scenario": task["scenario"],
        "mode": task["mode"],
        "seed": int(task["seed"]),
        "settings": task["settings"],
    }
    if task.get("robot"):  # the default robot's keys are those of specs written before robots were named
        ident["robot"] = task["robot"]
    return hashlib.sha1(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


def load_spec(path) -> SweepSpec:
    """Read and check a spec file (:class:`SweepError` naming the key when it is wrong)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SweepError(f"no sweep spec at {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML: {exc}") from None
    return parse_spec(data, where=str(path))


def _seeds(value, base) -> tuple[int, ...]:
    if isinstance(value, bool):
        raise SweepError(f"[sweep] seeds = {value!r}: a count or a list of seeds")
    if isinstance(value, int):
        if value < 1:
            raise SweepError(f"[sweep] seeds = {value}: at least 1 (an empty grid runs nothing)")
        if isinstance(base, bool) or not isinstance(base, int) or base < 0:
            raise SweepError(f"[sweep] seed_base = {base!r}: an integer >= 0")
        return tuple(range(base, base + value))
    if isinstance(value, list):
        if not value:
            raise SweepError("[sweep] seeds = []: an empty grid runs nothing")
        if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in value):
            raise SweepError(f"[sweep] seeds = {value!r}: integers >= 0")
        if len(set(value)) != len(value):
            raise SweepError(f"[sweep] seeds = {value!r}: a seed is listed twice")
        return tuple(value)
    raise SweepError(f"[sweep] seeds = {value!r}: a count or a list of seeds")


def _modes(value, where: str) -> tuple[str, ...]:
    modes = [value] if isinstance(value, str) else value
    if not isinstance(modes, list) or not modes:
        raise SweepError(f"{where} modes = {value!r}: a non-empty list of {list(MODES)}")
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise SweepError(f"{where} modes: unknown mode(s) {bad}; choose from {list(MODES)}")
    return tuple(dict.fromkeys(modes))


def _axis(key: str, value, where: str, rng, draws: int | None) -> list:
    """The values one key takes in a block: a list (grid axis), a draw, a range, or one value."""
    if isinstance(value, dict):
        if set(value) == {"between"}:
            pair = value["between"]
            if not (isinstance(pair, list) and len(pair) == 2):
                raise SweepError(f"{where} {key} = {value!r}: between takes [low, high]")
            if key in SERVICE_KEYS or key == "grasp":
                raise SweepError(f"{where} {key}: 'between' is for the scenario's own per-trial draws")
            return [[float(pair[0]), float(pair[1])]]
        if set(value) == {"low", "high"}:
            if draws is None:
                raise SweepError(f"{where} {key} = {value!r}: low/high draws belong in a [[random]] block")
            lo, hi = value["low"], value["high"]
            if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in (lo, hi)) or lo > hi:
                raise SweepError(f"{where} {key} = {value!r}: numbers with low <= high")
            return list(rng.uniform(float(lo), float(hi), draws))
        raise SweepError(f"{where} {key} = {value!r}: a table takes 'between' or 'low' and 'high'")
    if isinstance(value, list):
        if not value:
            raise SweepError(f"{where} {key} = []: an empty grid runs nothing")
        return list(value)
    return [value]


def _check_settings(scenario: str, settings: dict, where: str) -> None:
    from ..sim.scenarios import scenario_params

    params = {k: v for k, v in settings.items() if k not in SERVICE_KEYS}
    for k, v in params.items():
        if k != "grasp" and not (
            (isinstance(v, int | float) and not isinstance(v, bool)) or (isinstance(v, list) and len(v) == 2)
        ):
            raise SweepError(f"{where} {k} = {v!r}: a number")
    try:
        scenario_params(scenario, **{k: tuple(v) if isinstance(v, list) else v for k, v in params.items()})
    except CDSError as exc:
        raise SweepError(f"{where}: {exc}") from None
    for key, (lo, hi) in _SERVICE_RANGES.items():  # in the range the service's option allows
        v = settings.get(key, lo)
        if isinstance(v, bool) or not isinstance(v, int | float) or not (lo <= v <= hi):
            raise SweepError(f"{where} {key} = {v!r}: must lie in [{lo:g}, {hi:g}]")
    if ("alpha" in settings) != ("beta" in settings):
        raise SweepError(f"{where}: the gain override sets alpha and beta together")
    for k in ("alpha", "beta"):
        if k in settings:
            v = settings[k]
            if isinstance(v, bool) or not isinstance(v, int | float) or not (0 < v < math.inf):
                raise SweepError(f"{where} {k} = {v!r}: a finite number > 0")


def _block_cells(kind: str, block, at: str, rng, modes: tuple[str, ...]) -> list[dict]:
    """The cells of one ``[[grid]]`` or ``[[random]]`` block (``at`` names it in errors)."""
    if not isinstance(block, dict):
        raise SweepError(f"{at}: a table")
    out: list[dict] = []
    bad = sorted(set(block) - set(SWEEP_KEYS) - set(_BLOCK_KEYS))
    if bad:
        raise SweepError(f"{at}: unknown key(s) {bad}; sweepable: {list(SWEEP_KEYS)} (and {list(_BLOCK_KEYS)})")
    scenarios = _axis("scenario", block.get("scenario"), at, rng, None)
    for s in scenarios:
        if s not in SCENARIOS:
            raise SweepError(f"{at} scenario = {s!r}: choose from {list(SCENARIOS)}")
    draws = None
    if kind == "random":
        draws = block.get("draws")
        if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
            raise SweepError(f"{at} draws = {draws!r}: a count >= 1")
    elif "draws" in block:
        raise SweepError(f"{at} draws: only a [[random]] block draws")
    cell_modes = _modes(block["modes"], at) if "modes" in block else modes
    axes = {k: _axis(k, block[k], at, rng, draws) for k in SWEEP_KEYS if k in block}
    drawn = [k for k in axes if isinstance(block[k], dict) and "low" in block[k]]
    fixed = {k: v for k, v in axes.items() if k not in drawn}
    grid = list(itertools.product(*fixed.values()))
    points = (
        [dict(zip(fixed, combo, strict=True)) for combo in grid]
        if kind == "grid"
        else [
            dict(zip(fixed, combo, strict=True)) | {k: float(axes[k][i]) for k in drawn}
            for combo in grid
            for i in range(draws or 0)
        ]
    )
    for scenario in scenarios:
        for point in points:
            settings = {k: (float(v) if isinstance(v, int | float) and not isinstance(v, bool) else v)
                        for k, v in point.items()}  # fmt: skip
            _check_settings(scenario, settings, f"{at} ({scenario})")
            label = block.get("label") or scenario
            out.append({"label": label, "scenario": scenario, "settings": settings, "modes": cell_modes})
    return out


def parse_spec(data: dict, where: str = "spec") -> SweepSpec:
    """Check a spec's tables and expand its blocks into cells (see the module docstring)."""
    unknown_tables = sorted(set(data) - {"sweep", "grid", "random"})
    if unknown_tables:
        raise SweepError(f"{where}: unknown table(s) {unknown_tables}; a spec has [sweep], [[grid]] and [[random]]")
    head = data.get("sweep", {})
    known_head = {"name", "seeds", "seed_base", "modes", "model", "cpus_per_trial", "random_seed", "robot"}
    bad = sorted(set(head) - known_head)
    if bad:
        raise SweepError(f"{where} [sweep]: unknown key(s) {bad}; keys: {sorted(known_head)}")

    seeds = _seeds(head.get("seeds", 20), head.get("seed_base", DEFAULT_SEED_BASE))
    modes = _modes(head.get("modes", list(MODES)), "[sweep]")
    cpus = head.get("cpus_per_trial", 1.0)
    if isinstance(cpus, bool) or not isinstance(cpus, int | float) or not (0 < cpus <= 64):
        raise SweepError(f"[sweep] cpus_per_trial = {cpus!r}: a number in (0, 64]")
    rng = np.random.default_rng(int(head.get("random_seed", 0)))
    blocks = [("grid", b) for b in data.get("grid", [])] + [("random", b) for b in data.get("random", [])]
    if not blocks:
        raise SweepError(f"{where}: no [[grid]] or [[random]] block: an empty grid runs nothing")
    cells: list[dict] = []
    for n, (kind, block) in enumerate(blocks):
        cells += _block_cells(kind, block, f"[[{kind}]] #{n + 1}", rng, modes)
    name = head.get("name", Path(where).stem if where != "spec" else "sweep")
    model = head.get("model", "")
    if not isinstance(model, str):
        raise SweepError(f"[sweep] model = {model!r}: a path")
    robot = _robot(head.get("robot", ""))
    return SweepSpec(str(name), seeds, modes, tuple(cells), model, float(cpus), data, robot)


def _robot(robot) -> str:
    """The spec's robot profile ("" for the default); SweepError naming a profile that does not read."""
    if robot == "":
        return ""
    from ..kinematics.profile import ProfileError, load_profile

    try:
        load_profile(robot)
    except ProfileError as exc:
        raise SweepError(f"[sweep] robot = {robot!r}: {exc}") from None
    return str(robot)


def expand(spec: SweepSpec) -> list[dict]:
    """The spec's trials (alias of :meth:`SweepSpec.tasks`)."""
    return spec.tasks()


# ---------------------------------------------------------------------------------
# Results: one row per trial, Parquet


def _commit() -> str:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "describe", "--always", "--dirty", "--abbrev=12"],
            capture_output=True, text=True, timeout=10, check=True,
        )  # fmt: skip
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _versions() -> str:
    from importlib import metadata

    names = ("cds_service", "numpy", "scipy", "pin", "placo", "pybullet", "eclipse-zenoh", "ray", "pyarrow")
    found: dict[str, str | None] = {}
    for n in names:
        try:
            found[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            found[n] = None
    found["python"] = sys.version.split()[0]
    return json.dumps(found, sort_keys=True)


def run_sweep(
    spec: SweepSpec,
    results,
    grasp_set: dict,
    *,
    resume: bool = False,
    address: str | None = None,
    progress: bool = True,
    on_row=None,
) -> list[dict]:
    """Run the spec's trials on Ray; keep every row in ``results`` (Parquet); return all rows.

    Without ``resume`` an existing results file is refused (its trials would be mixed
    with this run's); with it, trials already there are skipped and the rest appended
    (trials whose row holds an error run again).
    """
    from .trial import run_trials

    results = Path(results)
    rows = read_rows(results)
    if rows and not resume:
        raise SweepError(
            f"{results} exists with {len(rows)} trial(s): --resume to add the missing ones, or another --out"
        )
    rows = [r for r in rows if not r.get("error")]
    done = {r["key"] for r in rows}
    tasks = [t for t in spec.tasks() if t["key"] not in done]
    commit, versions = _commit(), _versions()
    bar = _progress(len(tasks), len(done), enabled=progress)
    failed = errors = 0
    try:
        for i, row, _ in run_trials(grasp_set, tasks, address=address, cpus_per_trial=spec.cpus_per_trial):
            t = tasks[i]
            full = {
                "key": t["key"],
                "sweep": spec.name,
                "label": t["label"],
                "scenario": t["scenario"],
                "mode": t["mode"],
                "seed": t["seed"],
                "settings": json.dumps(t["settings"], sort_keys=True),
            }
            full |= {f"set_{k}": _scalar(v) for k, v in t["settings"].items()}
            full |= {k: v for k, v in row.items() if k not in full}
            full |= {"commit": commit, "versions": versions, "finished_unix_s": time.time()}
            rows.append(full)
            write_rows(results, rows)
            errors += int(bool(full.get("error")))
            failed += int(not full.get("error") and not full.get("success"))
            bar.update(failed, errors)
            if on_row is not None:
                on_row(full)
    finally:
        bar.close()
    return rows


def _scalar(v):
    return json.dumps(v) if isinstance(v, list) else v


class _progress:
    """A progress bar (tqdm): trials done, failures so far and an ETA."""

    def __init__(self, total: int, already: int, enabled: bool = True):
        self._bar = None
        if enabled and total:
            from tqdm import tqdm

            self._bar = tqdm(total=total, unit="trial", desc="sweep", file=sys.stderr, dynamic_ncols=True)
            if already:
                self._bar.write(f"resuming: {already} trial(s) already in the results")

    def update(self, failed: int, errors: int) -> None:
        if self._bar is not None:
            self._bar.set_postfix(not_grasped=failed, errors=errors, refresh=False)
            self._bar.update(1)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
