"""``cds bench ik``: one whole-body IK tick, beside a damped-least-squares loop on Pinocchio.

Targets are reachable by construction: the palm pose of random configurations of the
IK's joints (inside the limits and the profile's extra constraints, the iCub's shoulder
tendons). Each
target is tracked from the nominal posture for ``ticks`` steps of ``dt``; we time
every tick (solve + kinematics update) and measure the position error at the end.

The baseline is what a user would otherwise write,
:class:`~cds_service.kinematics.dls.DLSIK` (also ``[ik] solver = "dls"``): per tick,
Pinocchio forward kinematics and the frame Jacobian (torso and arm columns), a damped
least-squares step on the 6D error (same orientation weighting), and clipping to
the velocity and position limits. Same robot, same targets, same period. It
knows nothing of the profile's extra constraints; the table counts the ticks
at which each controller's command breaks them.
"""

from __future__ import annotations

import time

import numpy as np

from ..kinematics.dls import DLSIK
from ..kinematics.ik import IKSettings, WholeBodyIK

__all__ = ["reachable_targets", "run"]


def reachable_targets(ik: WholeBodyIK, n: int, random_state=0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Palm poses (position [m], rotation) of ``n`` random feasible torso+arm configurations."""
    rng = np.random.default_rng(random_state)
    d = ik.description
    idx = d.groups(ik.arm)["qp"]
    lo, hi = d.lower[idx], d.upper[idx]
    out: list = []
    probe = WholeBodyIK(ik.settings, profile=ik.profile)
    while len(out) < n:
        q = ik.nominal.copy()
        # Sample within the inner 80 % of each range, so targets are not at the limits.
        q[idx] = lo + (hi - lo) * rng.uniform(0.1, 0.9, idx.size)
        if _violations(ik, q, margin=0.05):
            continue
        probe.reset(q)
        out.append(probe.frame_pose(probe.frame_name("palm")))
    return out


def _violations(ik: WholeBodyIK, q: np.ndarray, margin: float = -1e-9) -> int:
    """How many of the arm's extra constraints ``G q <= h`` the canonical posture ``q`` breaks (within ``margin`` [rad])."""
    d = ik.description
    return sum(bool(np.any(c.G @ q[d.index(c.joints)] - c.h >= -margin)) for c in ik.arm.constraints)


def _figures(key: str, ms: np.ndarray, mm: np.ndarray) -> dict:
    """One controller's tick times [ms] and final errors [mm], keyed ``{key}_...``."""
    return {
        f"{key}_median_ms": float(np.median(ms)),
        f"{key}_p99_ms": float(np.percentile(ms, 99)),
        f"{key}_error_median_mm": float(np.median(mm)),
        f"{key}_error_max_mm": float(np.max(mm)),
        f"{key}_within_1mm": int(np.sum(mm <= 1.0)),
    }


def run(n_targets: int = 30, ticks: int = 600, dt: float = 0.005, print_fn=print, profile=None) -> dict:
    """Track ``n_targets`` reachable palm poses of ``profile``'s robot with both controllers; print and return the figures."""
    ik = WholeBodyIK(IKSettings(dt=dt), profile=profile)
    targets = reachable_targets(ik, n_targets)
    dls = DLSIK(ik.settings, profile=ik.profile)
    ours_t, base_t, ours_e, base_e = [], [], [], []
    violations = {"ours": 0, "baseline": 0}

    palm = ik.frame_name("palm")
    for p, R in targets:
        ik.reset(ik.nominal)
        dls.reset(ik.nominal)
        for _ in range(ticks):
            t0 = time.perf_counter()
            q, status = ik.tick(p, R, frame=palm)
            ours_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            qb, base_status = dls.tick(p, R, frame=palm)
            base_t.append(time.perf_counter() - t0)
            violations["ours"] += _violations(ik, q) > 0
            violations["baseline"] += _violations(ik, qb) > 0
        ours_e.append(status.position_error)
        base_e.append(base_status.position_error)
    res = {"targets": n_targets, "ticks_per_target": ticks, "dt_s": dt}
    for key, times, errors in (("ours", ours_t, ours_e), ("baseline", base_t, base_e)):
        res |= _figures(key, np.array(times) * 1e3, np.array(errors) * 1e3)
    res |= {"ours_tendon_violations": violations["ours"], "baseline_tendon_violations": violations["baseline"]}
    print_fn(
        f"IK tick (solve + kinematics update): {n_targets} reachable palm poses, {ticks} ticks of {dt * 1e3:.0f} ms each,"
        " from the nominal posture"
    )
    header = (
        f"  {'':34s} {'median':>9s} {'p99':>9s} {'final error median':>19s} {'max':>9s} {'<= 1 mm':>8s}"
        f" {'ticks breaking constraints':>29s}"
    )
    print_fn(header)
    for label, key in (("placo QP, torso + arm (ours)", "ours"), ("damped least squares on Pinocchio", "baseline")):
        print_fn(
            f"  {label:34s} {res[key + '_median_ms']:7.3f}ms {res[key + '_p99_ms']:7.3f}ms"
            f" {res[key + '_error_median_mm']:16.3f}mm {res[key + '_error_max_mm']:7.2f}mm"
            f" {res[key + '_within_1mm']:4d}/{n_targets} {res[key + '_tendon_violations']:24d}/{n_targets * ticks}"
        )
    print_fn("  targets: median <= 0.3 ms, p99 <= 1 ms, error <= 1 mm after convergence")
    return res
