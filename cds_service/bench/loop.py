"""``cds bench loop``: the service's tick at 200 Hz and 1 kHz, and its reaction to a target, over Zenoh.

Set-up, on loopback: the service node in real-time mode on a thread of this
process, a kinematic robot (joint state = last command) in a second process
streaming joint states at the control rate and sending targets (about 20 a second, within 3 cm
of the centre of the robot profile's objects region, 2 cm above the stands), and a learned grasp
set (a small one is learned first for the robot's hand if none is given). ``--robot`` names the
robot profile the service drives (default: the iCub). For each rate:

- tick compute time (CDS step + IK + checks + publishing the command; on status
  ticks, building the record for the telemetry thread, which encodes and publishes it) p50 and p99, and the
  jitter of the tick start times against the nominal period, over the ticks while the robot
  process runs (not those before it starts or after it ends, when no joint state comes);
- how many ticks were recomputed for a target that arrived between ticks, or
  advanced (run before their slot when a recomputation would not end before the
  next tick), and how long they took (off the tick grid: not in the figures above);
- reaction latency: a target is sent at a random moment; latency is the time
  from the send to the arrival of the joint command computed on the tick that
  applied the target (the status of that tick carries the new target and the
  command's ``command_seq``; a recomputed tick publishes it again). The target
  is one tick (the wait for the next tick, uniform in [0, period], when nothing
  is recomputed) plus compute and transport, so it is reported beside "one tick
  + 0.5 ms", with the share of the targets answered within that.

The 1 kHz run is made twice: as configured by default, and pinned (on a machine
with two CPUs or more): the control thread on a CPU of its own
(``service.cpu_affinity``) and the robot's main thread on the others, as a
real-time deployment places them (zenoh's threads keep every CPU).

The baseline printed beside them is the Zenoh round trip measured in the same
run: a ping from one session, answered by another (outside the callback). A last
200 Hz run with ``service.recompute_on_message`` off (every target waits for the next
tick) is the baseline of the answers between ticks: they are kept only while they make
the reaction's p99 at least 20 % better than it (issue 31's bar). Another, with ``ik.avoid``
off, is the baseline of the IK's avoidance of the body and the table: the reaction's p99
with it must stay within 20 % of this one's (issue 43's bar).

A p99 of a hundred-odd targets in one run moves by as much as that bar between runs minutes
apart on a shared machine, so the three 200 Hz runs are made ``rounds`` times (default 3),
in turn (answering, next tick only, no avoidance, answering, ...), and each compares the
targets of all its rounds pooled.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np

from ..cds.grasp_set import GraspSet, learn_grasp_set
from ..config import load_config
from ..demos.generator import generate_trial
from ..errors import ParameterError
from ..kinematics.ik import nominal_posture
from ..kinematics.profile import load_profile
from ..service.control.loop import ControlLoop
from ..service.protocol import decode_joint_command, decode_reply
from ..service.session import free_loopback_port, open_session, peer_of, wait_for_subscriber
from ..service.transport.node import ServiceNode
from ..sim.kinematic_robot import KinematicRobot

__all__ = ["run", "one_rate", "zenoh_round_trip", "markdown", "bench_grasp_set"]


def zenoh_round_trip(n: int = 300) -> np.ndarray:
    """Ping-pong round trips [s] between two loopback sessions (the pong is sent off the callback)."""
    from ..config import ZenohSection

    z = ZenohSection(listen=[f"tcp/127.0.0.1:{free_loopback_port()}"])
    a, b = open_session(z), open_session(peer_of(z))
    inbox_b: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    inbox_a: queue.SimpleQueue[float] = queue.SimpleQueue()
    sub_b = b.declare_subscriber("bench/ping", lambda s: inbox_b.put(s.payload.to_bytes()))
    sub_a = a.declare_subscriber("bench/pong", lambda s: inbox_a.put(time.perf_counter()))
    ping, pong = a.declare_publisher("bench/ping"), b.declare_publisher("bench/pong")
    wait_for_subscriber(ping, 5.0)
    wait_for_subscriber(pong, 5.0)
    stop = threading.Event()

    def responder():
        while not stop.is_set():
            try:
                pong.put(inbox_b.get(timeout=0.1))
            except queue.Empty:
                pass

    th = threading.Thread(target=responder, daemon=True)
    th.start()
    out = []
    payload = bytes(24 + 8 * 120)  # the size of a joint state
    for _ in range(n):
        t0 = time.perf_counter()
        ping.put(payload)
        out.append(inbox_a.get(timeout=2.0) - t0)
    stop.set()
    th.join()
    for s in (sub_a, sub_b):
        s.undeclare()
    a.close()
    b.close()
    return np.array(out)


def bench_grasp_set(path: str | None, robot: str = "icub") -> GraspSet:
    """The grasp set at ``path``, or a small one (power_palm_down, 6 trials) learned now for ``robot``'s hand."""
    if path:
        return GraspSet.load(path)
    prof = load_profile(robot)
    trials = [generate_trial("power_palm_down", random_state=300 + i, profile=prof) for i in range(6)]
    return learn_grasp_set(
        trials, fit_alpha_beta=False, stability_margin=1.0, finger_stability_margin=prof.finger_stability_margin
    )


def _targets_centre(scene) -> np.ndarray:
    """Where the robot process sends its targets about: the scene's objects region, 2 cm above the stands."""
    x, y = np.mean(scene.object_x), np.mean(scene.object_y)
    return np.array([x, y, scene.table_top_z + scene.stand_height + 0.02])


def _robot_process(
    zenoh_fields: dict, robot_id: str, q0, centre, rate: float, seconds: float, results, cpus=None
) -> None:
    """The kinematic robot, in its own process: streams states, follows commands, times target reactions."""
    import os

    from ..config import ZenohSection

    rng = np.random.default_rng(1)
    robot = KinematicRobot(ZenohSection(**zenoh_fields), robot_id, q0, 1.0 / rate)
    if cpus:  # this thread only: the session's threads, started already, keep every CPU (as the service's do)
        os.sched_setaffinity(0, cpus)
    robot.wait_for_service()
    period, latencies, kinds, missed = 1.0 / rate, [], [], 0
    t_begin = time.monotonic()
    t_end = t_begin + seconds
    next_send = time.monotonic()
    next_target = time.monotonic() + 0.2
    while time.monotonic() < t_end:
        now = time.monotonic()
        if now >= next_send:
            robot.send_state()
            next_send += period
        while True:  # the kinematic robot follows the latest command
            try:
                _, payload = robot.commands.get_nowait()
            except queue.Empty:
                break
            robot.q = decode_joint_command(payload).positions
        if now >= next_target:
            target = np.asarray(centre) + rng.uniform(-0.03, 0.03, 3)
            robot.drain(robot.statuses, decode=False)
            robot.drain(robot.commands, decode=False)
            t_send = time.perf_counter()
            robot.send_target(target.tolist(), wait=False)
            deadline = time.monotonic() + _ANSWER_WAIT_S
            while time.monotonic() < deadline:
                if time.monotonic() >= next_send:  # keep the joint states flowing while we wait
                    robot.send_state()
                    next_send += period
                try:
                    s = decode_reply(robot.statuses.get(timeout=0.0005))
                except queue.Empty:
                    continue
                if s.get("target") is not None and np.allclose(s["target"], target):
                    arrival = _arrival_of(robot.commands, s.get("command_seq"))
                    if arrival is not None:
                        latencies.append(arrival - t_send)
                        kinds.append(
                            "recomputed" if s.get("recomputed") else "advanced" if s.get("advanced") else "next"
                        )
                    else:
                        missed += 1
                    break
            else:
                missed += 1
            next_target = time.monotonic() + rng.uniform(0.03, 0.06)  # about 20 targets a second
        time.sleep(max(0.0, min(next_send, next_target) - time.monotonic()))
    robot.close()
    results.put((latencies, kinds, missed, (t_begin, time.monotonic())))


#: How much longer than the robot's run [s] the service may run, waiting for it to start and end: a bound only.
_BOUND_S = 60.0

#: How long the robot waits for a target's status, and then for its command [s]: only a bound on
#: waiting (an idle machine answers in milliseconds; a loaded one, a test run beside others, later).
_ANSWER_WAIT_S = 3.0


def _arrival_of(commands: queue.Queue, seq: int | None, timeout_s: float = _ANSWER_WAIT_S) -> float | None:
    """Arrival time of the command numbered ``seq`` (earlier ones are dropped; None: not seen)."""
    if seq is None:
        return None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            arrival, payload = commands.get(timeout=0.05)
        except queue.Empty:
            continue
        got = decode_joint_command(payload).seq
        if got == seq:
            return arrival
        if got > seq:
            return None
    return None


def pinning() -> tuple[list[int], list[int]] | None:
    """(service CPUs, robot CPUs) for the pinned run, or None (fewer than two CPUs, or no thread affinity).

    The last CPU goes to the control thread, the others to the robot's main thread.
    """
    import os

    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    return ([cpus[-1]], cpus[:-1]) if len(cpus) >= 2 else None


def one_rate(
    gs: GraspSet,
    rate: float,
    seconds: float,
    pinned: bool = False,
    answering: bool = True,
    avoid: bool = True,
    robot: str = "icub",
) -> dict:
    """One run at ``rate``: the service on a thread here, the kinematic robot in a process; its figures.

    ``answering=False`` turns off answering a target between ticks (``service.recompute_on_message``:
    no recomputed or advanced tick), the baseline the answers are measured against; ``avoid=False``
    the IK's avoidance of the body and the table (``ik.avoid``), the baseline of its cost; ``robot`` the
    robot profile the service drives (``gs`` learned for its hand).
    """
    return _figures([_one_run(gs, rate, seconds, pinned, answering, avoid, robot)])


def _one_run(gs: GraspSet, rate: float, seconds: float, pinned: bool, answering: bool, avoid: bool, robot: str) -> dict:
    """One run's raw records: the node's timing, each target's reaction and answering tick, the overruns."""
    import dataclasses
    import multiprocessing as mp

    pins = pinning() if pinned else None
    service_cpus, robot_cpus = pins if pins is not None else ([], None)
    config = load_config(
        overrides={
            "service.rate_hz": rate,
            "service.clock": "realtime",
            "service.cpu_affinity": service_cpus,
            "service.recompute_on_message": answering,
            "ik.avoid": avoid,
            "robot.profile": robot,
            "zenoh.listen": [f"tcp/127.0.0.1:{free_loopback_port()}"],
        },
        environ={},
    )
    loop = ControlLoop(gs, config)
    node = ServiceNode(loop, config)
    node.timing = []
    centre = _targets_centre(load_profile(robot).scene)
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    peer = (dataclasses.asdict(peer_of(config.zenoh)), config.service.robot_id, nominal_posture(loop.desc), centre)
    proc = ctx.Process(target=_robot_process, args=(*peer, rate, seconds, results, robot_cpus))
    proc.start()
    # The node runs until the robot has sent its last target and had its answer (a robot process slow to
    # start, on a loaded machine, must not find the service gone); its ticks are counted while the robot
    # ran (the monotonic clock is the machine's, in both processes).
    node.start(duration_s=seconds + _BOUND_S)
    latencies, kinds, missed, (t_begin, t_end) = results.get(timeout=seconds + _BOUND_S)
    proc.join(10)
    node.shutdown()
    timing = np.array([row for row in node.timing if t_begin <= row[0] <= t_end]).reshape(-1, 4)
    pinned_on = {"service": service_cpus, "robot": robot_cpus} if pinned else None
    run = {"rate_hz": rate, "pinned": pinned_on, "answering": answering, "avoid": avoid, "robot": robot}
    return run | {
        "timing": timing,
        "latencies": latencies,
        "kinds": kinds,
        "missed": missed,
        "overruns": _overruns(timing, rate),
    }


def _overruns(timing: np.ndarray, rate: float) -> int:
    """The ticks on time that ended more than a period after their own (the runner's overrun), from its records."""
    period = 1.0 / rate
    on_time = timing[timing[:, 2] == 0]
    return int(np.sum(on_time[:, 0] + on_time[:, 1] > on_time[:, 3] + 2.0 * period))


def _figures(runs: list[dict]) -> dict:
    """The figures of one or more runs of one configuration, their records pooled (``rounds``: how many)."""
    rate = runs[0]["rate_hz"]
    latencies = [x for r in runs for x in r["latencies"]]
    kinds = [x for r in runs for x in r["kinds"]]
    head = {k: runs[0][k] for k in ("rate_hz", "pinned", "answering", "avoid", "robot")}
    head |= {"rounds": len(runs), "overruns": sum(r["overruns"] for r in runs)}
    return (
        head
        | _tick_figures([r["timing"] for r in runs], rate)
        | _reaction_figures(latencies, kinds, sum(r["missed"] for r in runs), rate)
    )


def _p(values, q: float) -> float:
    """The ``q``-th percentile [ms] of ``values`` [s] (NaN when there are none)."""
    return float(np.percentile(values, q) * 1e3) if len(values) else float("nan")


def _tick_figures(timings: list[np.ndarray], rate: float) -> dict:
    """Tick compute and jitter, and the recomputed and advanced ticks, from the runner's timing records.

    One array of records per run, pooled; the jitter and the sustained rate are within each run.
    """
    timing = np.vstack([np.reshape(t, (-1, 4)) for t in timings])
    again = timing[timing[:, 2] == 1]  # recomputations: not on the tick grid
    early = timing[timing[:, 2] == 2]  # advanced ticks: before their slot
    busy = timing[(timing[:, 1] > 0) & (timing[:, 2] == 0)]
    compute = busy[:, 1]
    jitter, ticks, span = [], 0, 0.0
    for one in timings:
        own = np.reshape(one, (-1, 4))
        own = own[(own[:, 1] > 0) & (own[:, 2] == 0)]
        starts, slots = own[:, 0], own[:, 3]
        jitter += np.abs(np.diff(starts) - np.diff(slots)).tolist()  # against the grid (an advanced tick skips a slot)
        if len(starts) > 1:
            ticks, span = ticks + len(starts) - 1, span + float(starts[-1] - starts[0])
    return {
        "ticks": int(len(busy)),
        # Ticks run per second between the first and the last of each run (the rate the robot gets, sustained).
        "sustained_hz": ticks / span if span > 0 else float("nan"),
        "compute_p50_ms": _p(compute, 50),
        "compute_p99_ms": _p(compute, 99),
        "jitter_p50_ms": _p(jitter, 50),
        "jitter_p99_ms": _p(jitter, 99),
        "recomputes": int(len(again)),
        "recompute_p50_ms": _p(again[:, 1], 50),
        "recompute_p99_ms": _p(again[:, 1], 99),
        "advances": int(len(early)),
        "advance_p50_ms": _p(early[:, 1], 50),
        "advance_p99_ms": _p(early[:, 1], 99),
        "advance_lead_p50_ms": _p(early[:, 3] - early[:, 0], 50),
    }


def _reaction_figures(latencies: list, kinds: list, missed: int, rate: float) -> dict:
    """The reaction to a target (send to command arrival) against one tick + 0.5 ms, and by answering tick."""
    bound = 1.0 / rate + 0.0005
    return {
        "targets": len(latencies),
        "targets_unanswered": missed,
        "latency_p50_ms": _p(latencies, 50),
        "latency_p99_ms": _p(latencies, 99),
        "latency_bound_ms": bound * 1e3,
        "within_bound": float(np.mean(np.array(latencies) <= bound)) if latencies else float("nan"),
        "by_answer": {  # which tick answered: a recomputed one, an advanced one, or the next tick on time
            kind: {
                "targets": len(sel),
                "latency_p50_ms": float(np.median(sel) * 1e3),
                "latency_max_ms": float(np.max(sel) * 1e3),
            }
            for kind in ("recomputed", "advanced", "next")
            if (sel := [lat for lat, k in zip(latencies, kinds, strict=True) if k == kind])
        },
    }


def _print_runs(results: list[dict], rtt: np.ndarray, seconds: float, print_fn) -> None:
    """Each run's figures, as :func:`run` prints them."""
    print_fn(
        f"Service loop over Zenoh loopback (real-time clock, kinematic robot, {seconds:g} s per run; the 200 Hz"
        f" runs {results[0]['rounds']} times each, in turn, pooled)"
    )
    print_fn(
        f"  baseline: Zenoh round trip  p50 {np.median(rtt) * 1e3:.3f} ms   p99 {np.percentile(rtt, 99) * 1e3:.3f} ms"
    )
    for r in results:
        if not r["answering"]:
            print_fn(
                "  no answer between ticks (service.recompute_on_message = false): every target waits for the next tick"
            )
        if not r["avoid"]:
            print_fn("  the IK without its avoidance of the body and the table (ik.avoid = false)")
        if r["pinned"]:
            print_fn(
                f"  pinned: control thread on CPU {r['pinned']['service']} (service.cpu_affinity),"
                f" the robot's main thread on CPU {r['pinned']['robot']}"
            )
        print_fn(
            f"  {r['rate_hz']:6.0f} Hz: tick compute p50 {r['compute_p50_ms']:.3f} ms  p99 {r['compute_p99_ms']:.3f} ms"
            f" (target p99 <= 1 ms) | jitter p50 {r['jitter_p50_ms']:.3f} ms  p99 {r['jitter_p99_ms']:.3f} ms"
            f" | overruns {r['overruns']}/{r['ticks']} | sustained {r['sustained_hz']:.0f} ticks/s"
        )
        print_fn(
            f"          a target between ticks: {r['recomputes']} recomputed ticks, compute p50"
            f" {r['recompute_p50_ms']:.3f} ms  p99 {r['recompute_p99_ms']:.3f} ms; {r['advances']} advanced ticks,"
            f" compute p50 {r['advance_p50_ms']:.3f} ms  p99 {r['advance_p99_ms']:.3f} ms,"
            f" {r['advance_lead_p50_ms']:.3f} ms early (p50)"
        )
        print_fn(
            f"          reaction to a target ({r['targets']} answered, {r['targets_unanswered']} not): p50 {r['latency_p50_ms']:.2f} ms"
            f"  p99 {r['latency_p99_ms']:.2f} ms  (target: one tick + 0.5 ms = {r['latency_bound_ms']:.2f} ms;"
            f" {r['within_bound']:.0%} of the targets within it)"
        )
        print_fn(
            "          answered by: "
            + "; ".join(
                f"{kind} tick {b['targets']}, p50 {b['latency_p50_ms']:.2f} ms, max {b['latency_max_ms']:.2f} ms"
                for kind, b in r["by_answer"].items()
            )
        )


def run(seconds: float = 6.0, model: str | None = None, print_fn=print, rounds: int = 3, robot: str = "icub") -> dict:
    """Measure both rates and the Zenoh round trip; print and return the figures.

    The three 200 Hz runs compared with each other (answering, next tick only, no avoidance) are
    made ``rounds`` times, in turn, and each one's records pooled: a slow spell of the machine
    falls on all three alike, and each p99 is taken over ``rounds`` times the targets.
    """
    if rounds < 1:
        raise ParameterError(f"rounds: at least 1, not {rounds}")
    gs = bench_grasp_set(model, robot)
    rtt = zenoh_round_trip()
    # The answering run, its baseline (every target answered by the next tick) and the avoidance's (the IK without it).
    compared: tuple[dict[str, bool], ...] = ({}, {"answering": False}, {"avoid": False})
    pooled: list[list[dict]] = [[] for _ in compared]
    for _ in range(rounds):
        for runs, how in zip(pooled, compared, strict=True):
            runs.append(
                _one_run(gs, 200.0, seconds, **({"pinned": False, "answering": True, "avoid": True} | how), robot=robot)
            )
    results = [_figures(pooled[0]), one_rate(gs, 1000.0, seconds, robot=robot)]
    if pinning() is not None:
        results.append(one_rate(gs, 1000.0, seconds, pinned=True, robot=robot))
    results += [_figures(runs) for runs in pooled[1:]]
    _print_runs(results, rtt, seconds, print_fn)
    with_, without = results[0], next(r for r in results if not r["answering"])
    gain = 1.0 - with_["latency_p99_ms"] / without["latency_p99_ms"]
    print_fn(
        f"  at 200 Hz, reaction p99 {with_['latency_p99_ms']:.2f} ms answering between ticks,"
        f" {without['latency_p99_ms']:.2f} ms without: {gain:.0%} better (the answers stay if >= 20 %)"
    )
    bare = next(r for r in results if not r["avoid"])
    cost = with_["latency_p99_ms"] / bare["latency_p99_ms"] - 1.0
    print_fn(
        f"  at 200 Hz, tick p99 {with_['compute_p99_ms']:.3f} ms with the avoidance, {bare['compute_p99_ms']:.3f} ms"
        f" without; reaction p99 {with_['latency_p99_ms']:.2f} ms against {bare['latency_p99_ms']:.2f} ms:"
        f" {cost:+.0%} (the bar: not worse by more than 20 %)"
    )
    return {
        "robot": robot,
        "avoidance_reaction_cost_p99": cost,
        "answering_gain_p99": gain,
        "zenoh_rtt_p50_ms": float(np.median(rtt) * 1e3),
        "zenoh_rtt_p99_ms": float(np.percentile(rtt, 99) * 1e3),
        "rates": results,
    }


def markdown(figures: dict, seconds: float) -> str:
    """The runs of :func:`run` as a markdown table, and the verdict on answering between ticks."""

    def name(r: dict) -> str:
        how = "pinned" if r["pinned"] else "answering" if r["answering"] else "next tick only"
        return f"{r['rate_hz']:.0f} Hz, {how}" + ("" if r.get("avoid", True) else ", no avoidance")

    robot = figures["robot"]
    lines = [
        f"`cds bench loop --seconds {seconds:g} --rounds {figures['rates'][0].get('rounds', 1)}"
        + ("" if robot == "icub" else f" --robot {robot}")
        + "`"
        f" (the 200 Hz runs made that many times each, in turn, their targets pooled); Zenoh round trip p50 {figures['zenoh_rtt_p50_ms']:.3f} ms,"
        f" p99 {figures['zenoh_rtt_p99_ms']:.3f} ms in the same run.",
        "",
        "| run | tick p50 | tick p99 | overruns | recomputed / advanced | reaction p50 | reaction p99 | within one tick + 0.5 ms |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in figures["rates"]:
        lines.append(
            f"| {name(r)} | {r['compute_p50_ms']:.3f} ms | {r['compute_p99_ms']:.3f} ms | {r['overruns']}/{r['ticks']}"
            f" | {r['recomputes']} / {r['advances']} | {r['latency_p50_ms']:.2f} ms | {r['latency_p99_ms']:.2f} ms"
            f" | {r['within_bound']:.0%} |"
        )
    gain = figures["answering_gain_p99"]
    verdict = "they stay" if gain >= 0.2 else "they do not earn their code"
    lines += [
        "",
        f"Answering a target between ticks (a recomputed or an advanced tick) against the next tick only, at"
        f" 200 Hz: reaction p99 {gain:.0%} better; the bar is 20 %: {verdict}.",
    ]
    if "avoidance_reaction_cost_p99" in figures:
        cost = figures["avoidance_reaction_cost_p99"]
        lines.append(
            f"The IK's avoidance of the body and the table against the IK without it, at 200 Hz answering: reaction"
            f" p99 {cost:+.0%}; the bar is +20 %: {'within it' if cost <= 0.2 else 'beyond it'}."
        )
    return "\n".join(lines) + "\n"
