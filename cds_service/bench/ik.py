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
at which each controller's command breaks them. The QP runs twice: with the arm kept out of the
body and the table (the default, :mod:`~cds_service.kinematics.avoidance`) and without; the
table counts the ticks at which a command comes closer than the margins (1 mm given for the
rows' linearisation). The targets' configurations keep the margins themselves, so every
target is reachable with avoidance on.
"""

from __future__ import annotations

import time

import numpy as np

from ..kinematics.dls import DLSIK
from ..kinematics.ik import IKSettings, WholeBodyIK

__all__ = ["reachable_targets", "run", "markdown"]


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
        if _violations(ik, q, margin=0.05) or _too_close(ik, q):
            continue
        probe.reset(q)
        out.append(probe.frame_pose(probe.frame_name("palm")))
    return out


def _violations(ik: WholeBodyIK, q: np.ndarray, margin: float = -1e-9) -> int:
    """How many of the arm's extra constraints ``G q <= h`` the canonical posture ``q`` breaks (within ``margin`` [rad])."""
    d = ik.description
    return sum(bool(np.any(c.G @ q[d.index(c.joints)] - c.h >= -margin)) for c in ik.arm.constraints)


def _too_close(ik: WholeBodyIK, q: np.ndarray, slack: float = 0.0) -> bool:
    """True when posture ``q`` brings the arm closer than the IK's margins (less ``slack`` [m]) to the body or the table."""
    if ik.avoidance is None:
        return False
    gaps = ik.avoidance.gaps(q)
    s = ik.settings
    return gaps.body < s.body_margin - slack or gaps.table < s.table_margin - slack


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
    """Track ``n_targets`` reachable palm poses of ``profile``'s robot with each controller; print and return the figures."""
    ik = WholeBodyIK(IKSettings(dt=dt), profile=profile)
    targets = reachable_targets(ik, n_targets)
    controllers: dict[str, WholeBodyIK | DLSIK] = {
        "ours": ik,
        "no_avoid": WholeBodyIK(IKSettings(dt=dt, avoid=False), profile=ik.profile),
        "baseline": DLSIK(ik.settings, profile=ik.profile),
    }
    times: dict[str, list] = {k: [] for k in controllers}
    errors: dict[str, list] = {k: [] for k in controllers}
    broken = dict.fromkeys(controllers, 0)
    close = dict.fromkeys(controllers, 0)
    palm = ik.frame_name("palm")
    for p, R in targets:
        for c in controllers.values():
            c.reset(ik.nominal)
        for _ in range(ticks):
            for key, c in controllers.items():  # interleaved: the same machine load for each
                t0 = time.perf_counter()
                q, status = c.tick(p, R, frame=palm)
                times[key].append(time.perf_counter() - t0)
                broken[key] += _violations(ik, q) > 0
                close[key] += _too_close(ik, q, slack=0.001)
        for key, c in controllers.items():
            errors[key].append(c.tick(p, R, frame=palm)[1].position_error)
    res = {"targets": n_targets, "ticks_per_target": ticks, "dt_s": dt}
    for key in controllers:
        res |= _figures(key, np.array(times[key]) * 1e3, np.array(errors[key]) * 1e3)
        res |= {f"{key}_tendon_violations": broken[key], f"{key}_too_close": close[key]}
    _print(res, print_fn)
    return res


_ROWS = (
    ("placo QP, torso + arm, avoidance (ours)", "ours"),
    ("placo QP, torso + arm, no avoidance", "no_avoid"),
    ("damped least squares on Pinocchio", "baseline"),
)


def markdown(res: dict, robot: str = "icub") -> str:
    """The figures of :func:`run` as a markdown table."""
    n, ticks, dt = res["targets"], res["ticks_per_target"], res["dt_s"]
    lines = [
        f"`cds bench ik --robot {robot} --targets {n} --ticks {ticks}`: {n} reachable palm poses (their configurations"
        f" keep the avoidance's margins), {ticks} ticks of {dt * 1e3:.0f} ms each from the home posture, the three"
        " controllers interleaved tick by tick.",
        "",
        "| controller | tick median | tick p99 | final error median | max | within 1 mm | ticks breaking the"
        " profile's constraints | ticks closer than the margins (less 1 mm) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, key in _ROWS:
        lines.append(
            f"| {label} | {res[key + '_median_ms']:.3f} ms | {res[key + '_p99_ms']:.3f} ms"
            f" | {res[key + '_error_median_mm']:.3f} mm | {res[key + '_error_max_mm']:.2f} mm"
            f" | {res[key + '_within_1mm']}/{n} | {res[key + '_tendon_violations']}/{n * ticks}"
            f" | {res[key + '_too_close']}/{n * ticks} |"
        )
    return "\n".join(lines) + "\n"


def _print(res: dict, print_fn) -> None:
    n, ticks, dt = res["targets"], res["ticks_per_target"], res["dt_s"]
    print_fn(
        f"IK tick (solve + kinematics update): {n} reachable palm poses, {ticks} ticks of {dt * 1e3:.0f} ms each,"
        " from the nominal posture"
    )
    header = (
        f"  {'':42s} {'median':>9s} {'p99':>9s} {'final error median':>19s} {'max':>9s} {'<= 1 mm':>8s}"
        f" {'ticks breaking constraints':>27s} {'closer than the margins':>24s}"
    )
    print_fn(header)
    for label, key in _ROWS:
        print_fn(
            f"  {label:42s} {res[key + '_median_ms']:7.3f}ms {res[key + '_p99_ms']:7.3f}ms"
            f" {res[key + '_error_median_mm']:16.3f}mm {res[key + '_error_max_mm']:7.2f}mm"
            f" {res[key + '_within_1mm']:4d}/{n} {res[key + '_tendon_violations']:22d}/{n * ticks}"
            f" {res[key + '_too_close']:19d}/{n * ticks}"
        )
    print_fn("  targets: median <= 0.3 ms, p99 <= 1 ms, error <= 1 mm after convergence")
