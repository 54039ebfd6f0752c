"""``cds bench kernels``: one set of demonstrations learned under each OpenBLAS kernel, the results compared.

OpenBLAS picks a kernel for the CPU it runs on (``OPENBLAS_CORETYPE`` overrides it), and
the kernels round differently. This learns the same demonstrations (written once, by
``cds generate-demos`` in this process) once per kernel, each in a process of its own
(``OPENBLAS_CORETYPE=K python -m cds_service learn ... --jobs 1``), and compares what they
learned with the first kernel's:

- the master DS's velocity field, on the demonstrations' support (every sample of the
  unperturbed trials, as the hand's offset from the target) and on the box a perturbation
  can send the hand to (:data:`PERTURBATION_BOX`, a grid around the target): the median and
  the largest relative difference, |f_k - f_ref| / max(|f_ref|, :data:`SPEED_FLOOR`);
- each slave DS's velocity field (the fingers', the orientation's) on its demonstrations' support,
  the same relative difference (speeds below :data:`SLAVE_SPEED_FLOOR` in its own units);
- the finger slave's inference E[xi_s | Psi] over the demonstrated range of Psi: the largest
  difference [rad or m];
- the gains' relation: which slope is used, its value and p-value, and the held-out trials' RMS
  finger error with the predicted gains beside the same with the fitted trials' mean gain.

Every field is held to :data:`TOLERANCE` (the command fails beyond it). With
``--demo-trials N``, ``cds demo`` then runs under each kernel with the grasp set that kernel
learned, and its counts are set side by side with their Wilson intervals.

A kernel the CPU cannot run (SkylakeX needs AVX-512) is reported as such, not as a
failure.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from ..demos.format import DEFAULT_PERTURBED, DEFAULT_UNPERTURBED

__all__ = [
    "KERNELS",
    "PERTURBATION_BOX",
    "SPEED_FLOOR",
    "TOLERANCE",
    "run",
    "format_report",
    "compare",
    "within_tolerance",
]

#: The kernels compared by default (OPENBLAS_CORETYPE names), the first the reference.
KERNELS = ("Haswell", "Prescott", "SkylakeX")
#: The region around the target a perturbation can send the hand to [m] (the hand's offset from the target).
PERTURBATION_BOX = ((-0.3, 0.05), (-0.2, 0.2), (-0.1, 0.2))
#: Speeds below this count as this in the relative difference [m/s] (a field near its attractor).
SPEED_FLOOR = 0.02
#: The largest relative difference of any learned field between two kernels that counts as the same
#: field (the convex gains are solved to a relative 1e-10; measured here: below 1e-12).
TOLERANCE = 1e-6
#: The same for the slaves' fields [rad/s, or the hand's motor units per second].
SLAVE_SPEED_FLOOR = 0.05
_GRID = (8, 9, 7)


#: Prints the kernel OpenBLAS runs (numpy's wheel-bundled OpenBLAS), "unknown" where it cannot tell.
_PROBE = """
import ctypes, glob, os, numpy
try:
    lib = ctypes.CDLL(glob.glob(os.path.join(os.path.dirname(numpy.__file__), "..", "numpy.libs", "*openblas*"))[0])
    name = lib.scipy_openblas_get_corename64_
    name.restype = ctypes.c_char_p
    print(name().decode())
except (IndexError, OSError, AttributeError):
    print("unknown")
"""


def _learn(kernel: str, demos: Path, out: Path, robot: str, seed: int) -> dict:
    """Learn ``demos`` under ``kernel`` in a process of its own; what happened (the file or the reason)."""
    env = dict(os.environ, OPENBLAS_CORETYPE=kernel)
    probe = _PROBE
    core = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=120)
    if core.returncode != 0:
        return {"kernel": kernel, "ran": False, "reason": _why(core)}
    cmd = [sys.executable, "-m", "cds_service", "learn", str(demos), "-o", str(out), "--robot", robot]
    done = subprocess.run([*cmd, "--jobs", "1", "--seed", str(seed)], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        return {"kernel": kernel, "ran": False, "reason": _why(done)}
    return {"kernel": kernel, "ran": True, "core": core.stdout.strip(), "model": str(out)}


def _why(proc: subprocess.CompletedProcess) -> str:
    if proc.returncode < 0 and -proc.returncode == signal.SIGILL:
        return "illegal instruction: this CPU cannot run the kernel"
    tail = (proc.stderr or proc.stdout or "").strip().splitlines()
    return f"exit {proc.returncode}: {tail[-1] if tail else 'no output'}"


def _box_points() -> np.ndarray:
    axes = [np.linspace(lo, hi, n) for (lo, hi), n in zip(PERTURBATION_BOX, _GRID, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _relative(f: np.ndarray, ref: np.ndarray, floor: float = SPEED_FLOOR) -> dict:
    d = np.linalg.norm(f - ref, axis=1) / np.maximum(np.linalg.norm(ref, axis=1), floor)
    return {"median": float(np.median(d)), "max": float(d.max())}


def supports(reference, trials) -> dict[str, dict[str, np.ndarray]]:
    """Per grasp, each DS's support: the goal-frame states of the unperturbed ``trials`` ("master" and each slave's)."""
    from ..cds.goal_frame import goal_frame_trial

    out = {}
    for name in reference.names:
        gm = reference[name]
        frames = [goal_frame_trial(t, gm.final_fingers, gm.palm_rotation) for t in trials if t.grasp == name]
        out[name] = {
            key: np.vstack([f[i] for f in frames]) for i, key in ((1, "master"), (2, "fingers"), (3, "orientation"))
        }
    return out


def compare(reference, other, support: dict[str, dict[str, np.ndarray]]) -> dict:
    """Per grasp: the fields' relative differences and the inference's largest one, ``other`` against ``reference``.

    ``support``: grasp -> DS name ("master", or a slave's) -> states, shape (n, d) (:func:`supports`).
    """
    box = _box_points()
    out = {}
    for name in reference.names:
        a, b = reference[name].cds, other[name].cds
        where = support[name]
        psi = np.linspace(0.0, a.psi_max, 60)[:, None]
        fingers = [s.inference.predict(psi) for s in (a.slave("fingers"), b.slave("fingers"))]
        out[name] = {
            "support": _relative(b.master.velocity(where["master"]), a.master.velocity(where["master"])),
            "box": _relative(b.master.velocity(box), a.master.velocity(box)),
            "slaves": {
                s: _relative(b.slave(s).dynamics.velocity(x), a.slave(s).dynamics.velocity(x), SLAVE_SPEED_FLOOR)
                for s, x in where.items()
                if s in a.slave_names
            },
            "inference_max": float(np.abs(fingers[1] - fingers[0]).max()),
        }
    return out


def _relation(gs) -> dict:
    """The gains' relation a grasp set decided on: the slope used or not, its value and p-value."""
    from ..cds.alpha_beta import SLOPE_SIGNIFICANCE

    ab = gs.alpha_beta
    fits = {} if ab is None else {k: v for k, v in ab.to_dict().items() if k.endswith("_speed") or k == "alpha_vs_beta"}
    out: dict[str, dict | None] = {"held_out": dict(ab.held_out) if ab is not None and ab.held_out else None}
    for key, fit in fits.items():
        if fit is None:
            out[key] = None
            continue
        p = float(fit.get("p_value", 0.0))
        out[key] = {"slope": float(fit["slope"]), "p_value": p, "used": p < SLOPE_SIGNIFICANCE}
    return out


def run(
    out_dir,
    kernels=KERNELS,
    robot: str = "icub",
    seed: int = 0,
    unperturbed: int = DEFAULT_UNPERTURBED,
    perturbed: int = DEFAULT_PERTURBED,
    demo_trials: int = 0,
    seed_base: int = 50000,
) -> dict:
    """Generate the demonstrations once, learn them under each kernel, compare with the first that ran.

    With ``demo_trials`` > 0, ``cds demo`` then runs under each kernel with the grasp set it
    learned (``demo_trials`` seeds from ``seed_base`` in every scenario and mode, a local Ray
    of its own so that its workers run the kernel too), and the counts are set side by side.
    """
    from ..cds.grasp_set import GraspSet
    from ..demos import load_demonstrations
    from ..demos.generator import generate_demonstrations
    from ..kinematics.profile import load_profile

    out = Path(out_dir)
    demos = out / "demos"
    prof = load_profile(robot)
    grasps = tuple(prof.grasps)
    generate_demonstrations(
        demos, grasps, n_unperturbed=unperturbed, n_perturbed=perturbed, random_state=seed, profile=prof
    )
    trials = [t for t in load_demonstrations(demos, grasps, hand=prof.arm().hand) if not t.perturbed]
    runs = [_learn(k, demos, out / k / "grasp_set.json", robot, seed) for k in kernels]
    ran = [r for r in runs if r["ran"]]
    if ran:
        ref = GraspSet.load(ran[0]["model"])
        support = supports(ref, trials)
        for r in ran:
            gs = GraspSet.load(r["model"])
            r["relation"] = _relation(gs)
            r["against_reference"] = compare(ref, gs, support) if r is not ran[0] else None
    for r in ran if demo_trials > 0 else []:
        r["demo"] = _demo(r["kernel"], Path(r["model"]), out / r["kernel"] / "demo", robot, demo_trials, seed_base)
    result = {
        "robot": prof.name, "seed": seed, "perturbed": perturbed, "tolerance": TOLERANCE,
        "reference": ran[0]["kernel"] if ran else None, "kernels": runs,
        "within_tolerance": all(within_tolerance(r["against_reference"]) for r in ran[1:]),
    }  # fmt: skip
    (out / "kernels.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "kernels.md").write_text(format_report(result) + "\n")
    return result


def within_tolerance(comparison: dict) -> bool:
    """Every field of every grasp within :data:`TOLERANCE` of the reference's, anywhere it was compared."""
    worst = [
        max(c["support"]["max"], c["box"]["max"], *(v["max"] for v in c["slaves"].values()))
        for c in comparison.values()
    ]
    return all(w <= TOLERANCE for w in worst)


def _demo(kernel: str, model: Path, out: Path, robot: str, trials: int, seed_base: int) -> dict:
    """``cds demo`` under ``kernel`` with ``model``: the counts per scenario and mode, or why it did not run."""
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(model, out / "grasp_set.json")
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"} | {"OPENBLAS_CORETYPE": kernel}
    cmd = [sys.executable, "-m", "cds_service", "demo", "--out", str(out), "--robot", robot, "--trials", str(trials)]
    done = subprocess.run(
        [*cmd, "--fig13-trials", "0", "--seed-base", str(seed_base)], env=env, capture_output=True, text=True
    )
    if done.returncode != 0:
        return {"ran": False, "reason": _why(done)}
    summary = json.loads((out / "results.json").read_text())
    rows = json.loads((out / "trials.json").read_text())
    cells = {
        f"{scenario} / {mode}": [c["successes"], c["trials"]]
        for scenario, modes in summary.items()
        for mode, c in modes.items()
    }
    left = [r["seed"] for r in rows if r["mode"] == "coupled" and "left the table" in (r.get("note") or "")]
    return {"ran": True, "seeds": [seed_base, seed_base + trials - 1], "cells": cells, "coupled_left_the_table": left}


def _fmt(x: float) -> str:
    return f"{x:.1e}"


def format_report(result: dict) -> str:
    """The comparison as markdown: the fields per kernel and grasp, the gains' relation, the demo's counts."""
    ref = result["reference"]
    lines = [
        f"Learned under each OpenBLAS kernel from the same demonstrations (robot {result['robot']}, demonstration "
        f"seed {result['seed']}, {result['perturbed']} perturbed a grasp); every figure against {ref}. Fields: the "
        f"relative difference of the velocity (the master's speeds below {SPEED_FLOOR} m/s count as {SPEED_FLOOR}, "
        f"the slaves' below {SLAVE_SPEED_FLOOR} as {SLAVE_SPEED_FLOOR}), median and largest, the master's on the "
        "demonstrations' support and on the perturbation box, each slave's on its support (the largest); "
        f"inference: the finger slave's largest difference. Tolerance: {result['tolerance']:g} (the largest "
        f"relative difference of any field); within it: {'yes' if result['within_tolerance'] else 'NO'}.",
        "",
        "| kernel | core | grasp | master support: median | max | master box: median | max | fingers: max "
        "| orientation: max | inference: max |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["kernels"]:
        if not r["ran"]:
            lines.append(f"| {r['kernel']} | - | not run: {r['reason']} | | | | | | | |")
            continue
        if r["against_reference"] is None:
            lines.append(f"| {r['kernel']} | {r['core']} | (the reference) | | | | | | | |")
        for grasp, c in (r["against_reference"] or {}).items():
            s, b, sl = c["support"], c["box"], c["slaves"]
            slaves = [_fmt(sl[n]["max"]) if n in sl else "-" for n in ("fingers", "orientation")]
            lines.append(
                f"| {r['kernel']} | {r['core']} | {grasp} | {_fmt(s['median'])} | {_fmt(s['max'])} | "
                f"{_fmt(b['median'])} | {_fmt(b['max'])} | {' | '.join(slaves)} | {c['inference_max']:.1e} |"
            )
    lines += _relation_lines(result) + _demo_lines(result)
    return "\n".join(lines)


def _relation_lines(result: dict) -> list[str]:
    lines = [
        "",
        "The gains' relation (a slope is used when p < 0.05), and the held-out trials' RMS finger error [rad, m for a "
        "prismatic finger] with "
        "the predicted gains beside the same with the fitted trials' mean gain:",
        "",
        "| kernel | relation | slope | p | used | held out: predicted | mean gain |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["kernels"]:
        rel = dict(r.get("relation") or {})
        held = rel.pop("held_out", None) or {}
        scored = f"{held['rms_predicted']:.4f} | {held['rms_mean_gain']:.4f}" if held else "- | -"
        for key, fit in rel.items():
            if fit is None:
                lines.append(f"| {r['kernel']} | {key} | - | - | not fitted | {scored} |")
            else:
                used = "yes" if fit["used"] else "no: the mean"
                lines.append(
                    f"| {r['kernel']} | {key} | {fit['slope']:.4f} | {fit['p_value']:.3g} | {used} | {scored} |"
                )
    return lines


def _demo_lines(result: dict) -> list[str]:
    from .._numeric import wilson

    demos = {r["kernel"]: r["demo"] for r in result["kernels"] if r.get("demo", {}).get("ran")}
    failed = [
        f"{r['kernel']}: {r['demo']['reason']}" for r in result["kernels"] if r.get("demo", {}).get("ran") is False
    ]
    if not demos:
        return ["", f"The demo did not run: {'; '.join(failed)}."] if failed else []
    names = list(demos)
    first = demos[names[0]]
    lines = [
        "",
        f"`cds demo` under each kernel with the grasp set it learned (held-out seeds {first['seeds'][0]}-"
        f"{first['seeds'][1]}): successes, and the 95 % Wilson interval; overlap: whether every kernel's "
        "interval meets every other's.",
        "",
        "| cell | " + " | ".join(names) + " | overlap |",
        "|---|" + "---|" * len(names) + "---|",
    ]
    overlapping = 0
    for cell in first["cells"]:
        counts = [demos[k]["cells"].get(cell) for k in names]
        if any(c is None for c in counts):
            continue
        iv = [wilson(k, n) for k, n in counts]
        ok = max(lo for lo, _ in iv) <= min(hi for _, hi in iv)
        overlapping += ok
        shown = [f"{k}/{n} [{lo:.2f}, {hi:.2f}]" for (k, n), (lo, hi) in zip(counts, iv, strict=True)]
        lines.append(f"| {cell} | " + " | ".join(shown) + f" | {'yes' if ok else 'NO'} |")
    lines += [
        "",
        f"Cells whose intervals overlap: {overlapping} of {len(first['cells'])}. Coupled trials whose object left "
        "the table: " + "; ".join(f"{k}: {len(d['coupled_left_the_table'])}" for k, d in demos.items()) + ".",
    ]
    return lines + ([f"Not run: {'; '.join(failed)}."] if failed else [])
