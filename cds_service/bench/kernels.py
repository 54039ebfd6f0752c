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
- the finger slave's inference E[xi_s | Psi] over the demonstrated range of Psi: the largest
  difference [rad or m];
- the gains' relation: which slope is used, its value and p-value.

A kernel the CPU cannot run (SkylakeX needs AVX-512) is reported as such, not as a
failure. The figures say how much a learned model hinges on rounding; they are what a
learning that does not hinge on it has to bring down.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

__all__ = ["KERNELS", "PERTURBATION_BOX", "SPEED_FLOOR", "run", "format_report", "compare"]

#: The kernels compared by default (OPENBLAS_CORETYPE names), the first the reference.
KERNELS = ("Haswell", "Prescott", "SkylakeX")
#: The region around the target a perturbation can send the hand to [m] (the hand's offset from the target).
PERTURBATION_BOX = ((-0.3, 0.05), (-0.2, 0.2), (-0.1, 0.2))
#: Speeds below this count as this in the relative difference [m/s] (a field near its attractor).
SPEED_FLOOR = 0.02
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


def _relative(f: np.ndarray, ref: np.ndarray) -> dict:
    d = np.linalg.norm(f - ref, axis=1) / np.maximum(np.linalg.norm(ref, axis=1), SPEED_FLOOR)
    return {"median": float(np.median(d)), "max": float(d.max())}


def compare(reference, other, support: dict[str, np.ndarray]) -> dict:
    """Per grasp: the master fields' relative differences and the inference's largest one, ``other`` against ``reference``.

    ``support``: grasp -> the demonstrations' hand offsets from the target, shape (n, 3).
    """
    box = _box_points()
    out = {}
    for name in reference.names:
        a, b = reference[name].cds, other[name].cds
        psi = np.linspace(0.0, a.psi_max, 60)[:, None]
        fingers = [s.inference.predict(psi) for s in (a.slave("fingers"), b.slave("fingers"))]
        out[name] = {
            "support": _relative(b.master.velocity(support[name]), a.master.velocity(support[name])),
            "box": _relative(b.master.velocity(box), a.master.velocity(box)),
            "inference_max": float(np.abs(fingers[1] - fingers[0]).max()),
        }
    return out


def _relation(gs) -> dict:
    """The gains' relation a grasp set decided on: the slope used or not, its value and p-value."""
    from ..cds.alpha_beta import SLOPE_SIGNIFICANCE

    ab = gs.alpha_beta
    fits = {} if ab is None else {k: v for k, v in ab.to_dict().items() if k.endswith("_speed") or k == "alpha_vs_beta"}
    out: dict[str, dict | None] = {}
    for key, fit in fits.items():
        if fit is None:
            out[key] = None
            continue
        p = float(fit.get("p_value", 0.0))
        out[key] = {"slope": float(fit["slope"]), "p_value": p, "used": p < SLOPE_SIGNIFICANCE}
    return out


def run(
    out_dir, kernels=KERNELS, robot: str = "icub", seed: int = 0, unperturbed: int = 12, perturbed: int = 12
) -> dict:
    """Generate the demonstrations once, learn them under each kernel, compare with the first that ran."""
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
    support = {g: np.vstack([t.hand_pos - t.target_pos for t in trials if t.grasp == g]) for g in grasps}
    runs = [_learn(k, demos, out / k / "grasp_set.json", robot, seed) for k in kernels]
    ran = [r for r in runs if r["ran"]]
    if ran:
        ref = GraspSet.load(ran[0]["model"])
        for r in ran:
            gs = GraspSet.load(r["model"])
            r["relation"] = _relation(gs)
            r["against_reference"] = compare(ref, gs, support) if r is not ran[0] else None
    result = {"robot": prof.name, "seed": seed, "reference": ran[0]["kernel"] if ran else None, "kernels": runs}
    (out / "kernels.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "kernels.md").write_text(format_report(result) + "\n")
    return result


def format_report(result: dict) -> str:
    """The comparison as a markdown table: a row per kernel and grasp, then the gains' relation per kernel."""
    ref = result["reference"]
    lines = [
        f"Learned under each OpenBLAS kernel from the same demonstrations (robot {result['robot']}, "
        f"demonstration seed {result['seed']}); every figure against {ref}. Master field: the relative "
        f"difference of the velocity (speeds below {SPEED_FLOOR} m/s count as {SPEED_FLOOR}), median and largest, "
        "on the demonstrations' support and on the perturbation box; inference: the finger slave's largest difference.",
        "",
        "| kernel | core | grasp | support: median | support: max | box: median | box: max | inference: max |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["kernels"]:
        if not r["ran"]:
            lines.append(f"| {r['kernel']} | - | not run: {r['reason']} | | | | | |")
            continue
        for grasp, c in (r["against_reference"] or {}).items():
            s, b = c["support"], c["box"]
            lines.append(
                f"| {r['kernel']} | {r['core']} | {grasp} | {100 * s['median']:.1f} % | {100 * s['max']:.0f} % | "
                f"{100 * b['median']:.1f} % | {100 * b['max']:.0f} % | {c['inference_max']:.1e} |"
            )
        if r["against_reference"] is None:
            lines.append(f"| {r['kernel']} | {r['core']} | (the reference) | | | | | |")
    lines += ["", "| kernel | relation | slope | p | used |", "|---|---|---|---|---|"]
    for r in result["kernels"]:
        for key, fit in (r.get("relation") or {}).items():
            if fit is None:
                lines.append(f"| {r['kernel']} | {key} | - | - | not fitted |")
            else:
                used = "yes" if fit["used"] else "no: the mean"
                lines.append(f"| {r['kernel']} | {key} | {fit['slope']:.3f} | {fit['p_value']:.2g} | {used} |")
    return "\n".join(lines)
