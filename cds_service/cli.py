"""The ``cds`` command line (also ``python -m cds_service``).

Sub-commands:
    cds demo [--out DIR] [--trials N]          the main job (see README)
    cds sim [--gui] [--realtime] [--scenario S --trials N]   the PyBullet client
    cds generate-demos -o DIR [--seed N]       synthetic reach-and-grasp demonstrations
    cds learn DEMOS_DIR -o MODEL.json          learn the grasp set (one CDS per grasp) and alpha/beta
    cds robot [--robot P] [--urdf-out FILE]    the robot's URDF; exported with absolute mesh paths
    cds robot --list | --check PROFILE         the shipped robot profiles; check a profile
    cds figures --out DIR [--model M --demos D]   the paper's 2D example (Figs. 3-7); with a grasp set,
                                               Figs. 5, 8 and 9 on the robot's grasp and the fit's profile
    cds bench lasa [--shapes A,B] [--json F] [--models-out DIR] [--jobs N]
    cds bench gmr                              GMR query cost beside a naive GMR
    cds bench cds                              one CDS step beside a naive step
    cds bench ik                               one IK tick beside damped least squares
    cds bench loop                             the service's tick and reaction latency over Zenoh
    cds bench ros2 [--starts N]                ticks to a fresh service's first target, over ROS 2 and native
    cds bench soak [--minutes N]               the service and its clients left running: memory, rate, reaction
    cds bench sessions [--sessions N]          the service's memory against short-lived client sessions
    cds bench fuzz [--messages N] [--json F]   hostile messages on every input key of a `cds serve` process
    cds bench alphabeta [--trials N] [--seeds K] [--json F]   recovery study of the alpha/beta fit (Fig. 9)
    cds bench turn [--placements N] [--json F]  the palm's fastest half turn at the joint velocity limits
    cds bench catch [--flights F,..] [--trials N]   the catch at real gravity against the ball's flight time
    cds bench keepout [--robot R] [--no-avoid] [--markdown F]  targets into the body and the table, against the service
    cds sweep SPEC.toml [--out DIR] [--resume] [--address A]   perturbation sweeps on Ray (Parquet rows, report)
    cds sweep report RESULTS.parquet [--out DIR] [--against REPORT_MD]   success rates with Wilson intervals, plots, heat maps
    cds serve --model M.json [--config F] [--lockstep]   the control service (Zenoh)
    cds send target X Y Z [--quat X Y Z W] [--hold] [--object X Y Z]   move the target (world frame)
    cds send grasp [NAME]                                switch the grasp (no name: list them)
    cds send reset                                       start a new episode
    cds send teleop X Y Z [--closure C] [--seconds S] | --stop   teleoperate the hand (no CDS)
    cds monitor [--count N]                              live status of the service
    cds record -o FILE.mcap [--duration S]               record the robot's traffic (MCAP, ROS 2 schemas)
    cds replay FILE.mcap [--speed X]                     send a recording's targets and grasps again
    cds view [--port P]                                  a live view of the robot in the browser
    cds health                                           ask the service's health queryable
    cds config [--defaults | --check F [--model M]]      every option, or check a file (against a grasp set)
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from pathlib import Path

from .errors import CDSError, ParameterError

__all__ = ["main", "build_parser"]


def _map_fn(args):
    """Where ``--jobs`` and ``--address`` send parallel fits: None (this process) or a Ray mapper."""
    if args.jobs < 1:
        raise ParameterError(f"--jobs must be >= 1, got {args.jobs}")
    if args.jobs == 1 and not args.address:
        return None
    from .parallel import mapper

    return mapper(address=args.address, num_cpus=args.jobs if not args.address else None)


def _cmd_bench_lasa(args) -> int:
    from .bench.lasa import format_table, run_lasa, write_json
    from .datasets.lasa import LASA_SHAPES

    shapes = LASA_SHAPES if not args.shapes else [s.strip() for s in args.shapes.split(",") if s.strip()]
    print(f"LASA benchmark: {len(shapes)} shape(s), SEDS (mse) vs reference SEDS vs unconstrained GMR", flush=True)

    def progress(r):
        print(
            f"  {r.shape:<17} K={r.K:<2} rmse {r.rmse_train:.3f}/{r.rmse_test:.3f}  fit {r.fit_seconds:.1f} s"
            f"  stable={r.stable}",
            flush=True,
        )

    results = run_lasa(
        shapes, map_fn=_map_fn(args), random_state=args.seed, models_out=args.models_out, progress=progress
    )
    print()
    print(format_table(results))
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        write_json(results, args.json)
        print(f"wrote {args.json}")
    if args.models_out:
        print(f"wrote {len(results)} model file(s) to {args.models_out}")
    return 0 if all(r.stable for r in results) else 1


def _cmd_bench_gmr(args) -> int:
    from .bench.gmr_speed import run

    run()
    return 0


def _cmd_bench_cds(args) -> int:
    from .bench.cds_step import run

    run()
    return 0


def _cmd_bench_ik(args) -> int:
    from .bench.ik import markdown, run

    res = run(n_targets=args.targets, ticks=args.ticks, profile=args.robot)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(markdown(res, args.robot))
        print(f"wrote {args.markdown}")
    return 0


def _config_from(args):
    from .config import load_config

    overrides = {
        "service.robot_id": getattr(args, "robot_id", None),
        "zenoh.mode": getattr(args, "mode", None),
        "zenoh.listen": getattr(args, "listen", None),
        "zenoh.connect": getattr(args, "connect", None),
        "service.model": getattr(args, "model", None),
        "service.rate_hz": getattr(args, "rate", None),
        "service.clock": "lockstep" if getattr(args, "lockstep", False) else None,
    }
    if getattr(args, "uncoupled", False):
        overrides["service.coupled"] = False
    if getattr(args, "clocked", False):
        overrides["service.clocked"] = True
    return load_config(args.config, overrides)


def _cmd_serve(args) -> int:
    from .service.tools import serve

    return serve(_config_from(args), max_ticks=args.max_ticks, duration_s=args.duration)


def _cmd_send(args) -> int:
    from .service.tools import send_grasp, send_reset, send_target, send_teleop

    config = _config_from(args)
    if args.what == "target":
        position = (args.x, args.y, args.z)
        return send_target(config, position, args.quat, args.hold, timeout_s=args.timeout, object_position=args.object)
    if args.what == "reset":
        return send_reset(config, timeout_s=args.timeout)
    if args.what == "teleop":
        if args.stop == bool(args.position) or (args.position and len(args.position) != 3):
            raise ParameterError(f"cds send teleop: give X Y Z (and --closure), or --stop; got {args.position or []}")
        pose = args.position or None
        return send_teleop(config, pose, args.quat, args.closure, args.grasp, args.seconds, timeout_s=args.timeout)
    return send_grasp(config, args.name, timeout_s=args.timeout)


def _cmd_monitor(args) -> int:
    from .service.tools import monitor

    return monitor(_config_from(args), count=args.count, timeout_s=args.timeout)


def _cmd_record(args) -> int:
    from .service.tools import record

    return record(_config_from(args), args.out, duration_s=args.duration)


def _cmd_replay(args) -> int:
    from .service.tools import replay

    return replay(_config_from(args), args.file, speed=args.speed)


def _cmd_view(args) -> int:
    from .service.tools import view

    return view(_config_from(args), host=args.host, port=args.port, duration_s=args.duration)


def _cmd_health(args) -> int:
    from .service.tools import health

    return health(_config_from(args), timeout_s=args.timeout)


def _cmd_config(args) -> int:
    from .config import defaults_toml, load_config

    if args.check:
        config = load_config(args.check)
        said = f"{args.check}: valid ({sum(len(v) for v in config.to_dict().values())} options)"
        if args.model:
            from .cds import GraspSet
            from .service.control.loop import check_model

            grasp_set = GraspSet.load(args.model)
            check_model(config, grasp_set)  # every problem in one ConfigError
            said += f"; with {args.model} ({', '.join(grasp_set.names)}) on robot {config.robot.profile!r}: runnable"
        print(said)
        return 0
    print(defaults_toml())
    return 0


def _cmd_bench_fuzz(args) -> int:
    from .bench.fuzz import run

    result = run(
        messages=args.messages,
        realtime_share=args.realtime_share,
        seed=args.seed,
        model=args.model,
        json_path=args.json,
    )
    return 0 if result["ok"] else 1


def _cmd_robot(args) -> int:
    from .kinematics.profile import load_profile, shipped_profiles
    from .kinematics.robot_model import load_description, resolved_urdf_text, robot_urdf_path

    if args.list:
        for name, path in shipped_profiles().items():
            print(f"{name:10s} {load_profile(path).summary}")
        return 0
    if args.check:
        from .sim.robot_check import check_profile

        checks = check_profile(args.check)
        for c in checks:
            print(f"{'ok  ' if c.ok else 'FAIL'} {c.name:10s} {c.detail}", flush=True)
        ok = all(c.ok for c in checks)
        print(f"{args.check}: {'every check passed' if ok else 'a check failed'}")
        return 0 if ok else 1
    desc = load_description(args.robot)
    if args.urdf_out:
        out = Path(args.urdf_out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(resolved_urdf_text(args.robot))
        print(f"wrote {out}: {robot_urdf_path(args.robot).name} with absolute mesh paths ({desc.n_joints} joints)")
    else:
        print(
            f"{robot_urdf_path(args.robot)}: {desc.n_joints} joints"
            " (meshes as package:// references; --urdf-out FILE resolves them)"
        )
    return 0


def _cmd_bench_alphabeta(args) -> int:
    from .bench.alphabeta import format_report, format_seeds, run, run_seeds, write_json

    if args.seeds < 1:
        raise ParameterError(f"--seeds must be >= 1, got {args.seeds}")
    seeds = list(range(args.seed, args.seed + args.seeds))
    print(
        f"cds bench alphabeta: {args.trials} + {args.trials} CDS-made trials, seeds {seeds[0]}-{seeds[-1]}", flush=True
    )
    if len(seeds) == 1:
        rep = run(trials=args.trials, seed=args.seed, map_fn=_map_fn(args), grasp=args.grasp)
    else:
        rep = run_seeds(seeds, trials=args.trials, map_fn=_map_fn(args), grasp=args.grasp)
    print(format_report(rep))
    if len(seeds) > 1:
        print(format_seeds(rep))
    if args.json:
        print(f"wrote {write_json(rep, args.json)}")
    return 0


def _cmd_bench_turn(args) -> int:
    import json
    from pathlib import Path

    from .bench.turn import format_report, run

    print(
        f"cds bench turn ({args.robot}): palm down -> palm up at {args.placements} catch point(s), whole-body IK",
        flush=True,
    )
    result = run(placements=args.placements, random_state=args.seed, profile=args.robot)
    print(format_report(result))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


def _cmd_bench_kernels(args) -> int:
    from .bench.kernels import format_report, run
    from .demos.format import DEFAULT_PERTURBED

    kernels = [k for k in args.kernels.split(",") if k]
    perturbed = DEFAULT_PERTURBED if args.perturbed is None else args.perturbed
    print(f"cds bench kernels ({args.robot}): the same demonstrations learned under {', '.join(kernels)}", flush=True)
    result = run(
        args.out, kernels, robot=args.robot, seed=args.seed, perturbed=perturbed,
        demo_trials=args.demo_trials, seed_base=args.seed_base,
    )  # fmt: skip
    print(format_report(result))
    print(f"wrote {args.out}/kernels.json and kernels.md")
    if not result["within_tolerance"]:
        print(
            f"cds bench kernels: a learned field differs beyond the tolerance {result['tolerance']:g}", file=sys.stderr
        )
        return 1
    return 0


def _cmd_bench_catch(args) -> int:
    from .experiments.catch import format_table, run

    flights = [float(f) for f in args.flights.split(",") if f]
    print(f"cds bench catch: {args.trials} trial(s) x {len(flights)} flight time(s) x {args.modes}", flush=True)
    summary = run(args.model, args.out, flights, args.trials, [m for m in args.modes.split(",") if m], args.seed_base)
    print(format_table(summary))
    print(f"wrote {args.out}/catch.json and catch.md")
    return 0


def _cmd_bench_keepout(args) -> int:
    from .experiments.keepout import markdown, run

    print(f"cds bench keepout ({args.robot}): targets into the body and the table, {args.seconds:g} s each", flush=True)
    result = run(args.model, robot=args.robot, seconds=args.seconds, avoid=not args.no_avoid)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(markdown(result))
        print(f"wrote {args.markdown}")
    return 0


def _cmd_bench_cluster(args) -> int:
    import json

    from .experiments.cluster_bench import run

    print(f"cds bench cluster: the demo's trials ({args.trials} per scenario and mode) on one Ray node, then two")
    rep = run(args.model, trials=args.trials)
    one, two = rep["runs"][1], rep["runs"][2]
    print(
        f"{rep['trials']} trials: 1 node {one['seconds']:.1f} s ({one['trials_per_s']:.3f} trials/s), "
        f"2 nodes {two['seconds']:.1f} s ({two['trials_per_s']:.3f} trials/s, rows from {two['nodes_used']} nodes): "
        f"2 nodes / 1 node = {rep['speedup']:.2f}x; successes {one['successes']} and {two['successes']}; "
        f"trials whose outcome differs: {', '.join(rep['outcomes_that_differ']) or 'none'}"
    )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rep, indent=1) + "\n")
    return 0


def _cmd_bench_loop(args) -> int:
    from .bench.loop import markdown, run

    figures = run(seconds=args.seconds, rounds=args.rounds, robot=args.robot)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(markdown(figures, args.seconds))
    return 0


def _cmd_bench_ros2(args) -> int:
    from .bench.ros2 import markdown, run

    print(f"cds bench ros2: {args.starts} fresh services per way in, 200 Hz, the first target each", flush=True)
    rows = run(starts=args.starts, model=args.model)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(markdown(rows))
    return 0 if all(r["missed"] == 0 for r in rows.values()) else 1


def _cmd_bench_sessions(args) -> int:
    from .bench.sessions import markdown, run

    if args.sessions < 200:
        raise ParameterError(f"--sessions must be >= 200 (100 to warm up, then the measure), got {args.sessions}")
    results = run(args.model, sessions=args.sessions)
    command = f"cds bench sessions --sessions {args.sessions}" + (
        f" --markdown {args.markdown}" if args.markdown else ""
    )
    text = markdown(results, command)
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text)
    return 0


def _cmd_bench_soak(args) -> int:
    import json

    from .bench.soak import markdown, run

    extra = [name for name in ("ros2", "record", "view") if getattr(args, name)]
    print(
        f"cds bench soak: {args.minutes:g} min, {args.rate:g} Hz, service + sim" + "".join(f" + {e}" for e in extra),
        flush=True,
    )
    rep = run(
        minutes=args.minutes,
        model=args.model,
        ros2=args.ros2,
        record=args.record,
        view=args.view,
        rate=args.rate,
        sample_s=args.sample_s,
    )
    flags = [f"--minutes {args.minutes:g}", *(f"--{e}" for e in extra)]
    flags += [f"--rate {args.rate:g}"] if args.rate != 200.0 else []
    flags += [f"--sample-s {args.sample_s:g}"] if args.sample_s != 10.0 else []
    command = "cds bench soak " + " ".join(flags)
    text = markdown(rep, command + (f" --markdown {args.markdown}" if args.markdown else ""))
    print(text)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rep, indent=1, default=float) + "\n")
    return 0


def _zenoh_flags(parser) -> None:
    parser.add_argument("--config", default=None, help="TOML configuration file (see `cds config --defaults`)")
    parser.add_argument("--robot-id", default=None, help="robot id (keys cds/<id>/...)")
    parser.add_argument("--mode", default=None, choices=("peer", "client", "router"), help="zenoh mode")
    parser.add_argument(
        "--listen", action="append", default=None, metavar="ENDPOINT", help="zenoh listen endpoint (repeatable)"
    )
    parser.add_argument(
        "--connect", action="append", default=None, metavar="ENDPOINT", help="zenoh connect endpoint (repeatable)"
    )


def _cmd_generate(args) -> int:
    from .demos.generator import generate_demonstrations
    from .kinematics.profile import load_profile

    profile = load_profile(args.robot)
    grasps = list(profile.grasps) if args.grasps is None else [g.strip() for g in args.grasps.split(",") if g.strip()]
    paths = generate_demonstrations(
        args.out, grasps, args.unperturbed, args.perturbed, args.rate, args.seed, profile=profile
    )
    print(f"wrote {len(paths)} SYNTHETIC trial file(s) ({', '.join(grasps)}) and session.json to {args.out}")
    return 0


def _positive(text: str) -> float:
    """An argparse type: a finite number > 0."""
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be finite and > 0, got {text}")
    return value


def _cmd_learn(args) -> int:
    import time

    from .cds.grasp_set import learn_grasp_set
    from .demos import DemonstrationError, load_demonstrations, scan_demonstrations
    from .kinematics.profile import load_profile

    t0 = time.perf_counter()
    profile = load_profile(args.robot)  # the finger motors and grasp labels the trials are checked against
    grasps, hand = tuple(profile.grasps), profile.arm().hand
    if args.skip_bad:
        trials, bad = scan_demonstrations(args.demos, grasps, hand)
        for name, problems in bad.items():
            print(f"skipped {name}: " + "; ".join(p.split(": ", 1)[-1] for p in problems), flush=True)
        if not trials:
            raise DemonstrationError([f"{args.demos}: no good trial left after skipping {len(bad)} bad file(s)"])
    else:
        trials = load_demonstrations(args.demos, grasps, hand)
    n_p = sum(t.perturbed for t in trials)
    print(
        f"loaded {len(trials)} trial(s) from {args.demos}: {len(trials) - n_p} unperturbed, {n_p} perturbed", flush=True
    )

    def progress(msg):
        print(f"  [{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    gs = learn_grasp_set(
        trials,
        k_inference=args.k_inference,
        random_state=args.seed,
        fit_alpha_beta=not args.no_alpha_beta,
        finger_stability_margin=profile.finger_stability_margin,
        progress=progress,
        map_fn=_map_fn(args),
        fit_dt=1.0 / args.rate_hz,
    )
    gs.save(args.out)
    print(f"\nwrote {args.out} ({len(gs.names)} grasp(s), {time.perf_counter() - t0:.1f} s)\n")
    print(f"{'grasp':<17}{'mixture':<24}{'K':>3}{'fit RMSE':>10}{'stable':>8}{'max eig':>10}")
    for name, rep in gs.report["grasps"].items():
        m = rep["master"]
        print(
            f"{name:<17}{'master DS':<24}{m['K']:>3}{m['velocity_rmse']:10.4f}{str(m['stability']['stable']):>8}"
            f"{max(m['stability']['max_eigenvalues']):10.3f}"
        )
        for slave in ("fingers", "orientation"):
            r = rep[slave]
            print(
                f"{'':<17}{slave + ' inference':<24}{r['K_inference']:>3}{r['inference_rmse']:10.4f}"
                f"{'':>8}{'E[xi|0]=' + format(r['inference_at_zero'], '.1e'):>10}"
            )
            print(
                f"{'':<17}{slave + ' DS':<24}{r['K']:>3}{r['velocity_rmse']:10.4f}{str(r['stability']['stable']):>8}"
                f"{max(r['stability']['max_eigenvalues']):10.3f}"
            )
    ab = gs.alpha_beta
    print("\nfit RMSE: velocity [m/s or rad/s] for DS, state [rad] for inference; max eig: of (A_k + A_k^T)/2")
    print("\n".join(ab.describe()))
    return 0


def _cmd_figures(args) -> int:
    from .experiments.figures import write_figures

    if (args.model is None) != (args.demos is None):
        raise CDSError("--model and --demos go together (the grasp set and the demonstrations it was learned from)")
    paths = write_figures(args.out)
    if args.model is not None:
        from .cds.grasp_set import GraspSet
        from .demos import load_demonstrations
        from .experiments.robot_figures import write_robot_figures

        paths += write_robot_figures(GraspSet.load(args.model), load_demonstrations(args.demos), args.out)
    print(f"wrote {len(paths)} figure(s) to {args.out}: {', '.join(p.name for p in paths)}")
    return 0


def _cmd_demo(args) -> int:
    import time
    from pathlib import Path

    from .experiments.demo import format_table, run_demo
    from .experiments.showcase import run_cds_showcase, run_learning_showcase
    from .kinematics.profile import load_profile

    t0 = time.perf_counter()
    out = Path(args.out)
    model = out / "grasp_set.json"
    profile = load_profile(args.robot)  # a bad profile is refused before anything runs
    if args.lasa:
        run_learning_showcase(args.out, shapes=args.shapes.split(","), map_fn=_map_fn(args))
    if not model.is_file() or args.relearn:
        run_cds_showcase(args.out, n_unperturbed=args.cds_trials, n_perturbed=args.cds_perturbed, profile=profile)
    else:
        print(f"cds demo: using the grasp set {model} (--relearn to learn it again)", flush=True)
    scenarios = list(profile.scenarios) if args.scenarios is None else [s for s in args.scenarios.split(",") if s]
    print(
        f"\ncds demo: {args.trials} trial(s) x {len(scenarios)} scenario(s) x {args.modes} in PyBullet, service and sim in"
        " lockstep over Zenoh (loopback)",
        flush=True,
    )
    from .experiments.demo import DEFAULT_SEED_BASE

    seed_base = DEFAULT_SEED_BASE if args.seed_base is None else args.seed_base
    modes = [m for m in args.modes.split(",") if m]
    summary = run_demo(
        model, out, trials=args.trials, scenarios=scenarios, seed_base=seed_base, modes=modes,
        fig13_trials=args.fig13_trials, address=args.address, overrides=_robot_overrides(args.robot),
    )  # fmt: skip
    print()
    print(format_table(summary))
    print(f"\nwrote {out / 'results.json'}, plots and snapshots to {out} ({time.perf_counter() - t0:.0f} s in all)")
    return 0


def _robot_overrides(robot: str) -> dict:
    """The service's configuration for a robot other than the default (its profile; a path made absolute for workers)."""
    from .kinematics.profile import DEFAULT_PROFILE, shipped_profiles

    if robot == DEFAULT_PROFILE:
        return {}
    return {"robot.profile": robot if robot in shipped_profiles() else str(Path(robot).resolve())}


def _cmd_sweep(args) -> int:
    import time

    from .experiments.sweep import SweepError, load_spec, run_sweep
    from .experiments.sweep_report import report

    if args.spec == "report":
        if not args.results:
            raise SweepError("cds sweep report RESULTS.parquet: name the results file")
        results = Path(args.results)
        out = Path(args.out) if args.out else results.parent / "report"
        for path in report(results, out, model=args.model, earlier=args.against, caption_file=args.caption):
            print(f"wrote {path}")
        return 0
    if args.against or args.caption:
        raise SweepError("--against and --caption are for cds sweep report RESULTS.parquet")
    if args.results:
        raise SweepError(f"cds sweep SPEC: one spec, got also {args.results!r} (cds sweep report RESULTS for a report)")
    spec = load_spec(args.spec)  # refused here, before anything runs
    out = Path(args.out or f"out/sweeps/{spec.name}")
    results = out / "trials.parquet"
    model = Path(spec.model or args.model or "out/demo/grasp_set.json")
    grasp_set = _grasp_set_for(model)
    tasks = spec.tasks()
    print(
        f"cds sweep {spec.name}: {len(tasks)} trial(s) ({len(spec.cells)} cell(s) x modes x {len(spec.seeds)} seed(s))"
        f" -> {results}",
        flush=True,
    )
    t0 = time.perf_counter()
    rows = run_sweep(spec, results, grasp_set, resume=args.resume, address=args.address)
    errors = sum(1 for r in rows if r.get("error"))
    print(f"{len(rows)} trial(s) in {results}, {errors} raised ({time.perf_counter() - t0:.0f} s)")
    for path in report(results, out / "report", model=model):
        print(f"wrote {path}")
    return 0


def _grasp_set_for(model: Path) -> dict:
    """The grasp set to sweep with, as data: ``model``, learned as ``cds demo`` learns it when it is absent."""
    from .cds.grasp_set import GraspSet

    if not model.is_file():
        from .experiments.showcase import run_cds_showcase

        print(f"cds sweep: no grasp set at {model}: learning it as cds demo does", flush=True)
        run_cds_showcase(model.parent)
    return GraspSet.load(model).to_dict()


def _cmd_sim(args) -> int:
    from .service.transport.runners import on_stop_signals
    from .sim.client import SimClient

    overrides = {"sim.gui": True if args.gui else None}
    config = _config_from(args)
    for key, value in overrides.items():
        if value is not None:
            config.set(key, value)
    client = None
    asked = threading.Event()

    def on_signal(*_):  # only flags: the client stops at its next tick, where no lock is held
        asked.set()
        if client is not None:
            client.stop()

    restore = on_stop_signals(on_signal)  # before the client starts up: a signal meanwhile is not lost
    try:
        client = SimClient(config)
        if asked.is_set():
            client.stop()
        rc = _run_sim(client, config, args)
    except KeyboardInterrupt:  # raised by the client at its next tick after a stop: a clean one
        rc = 0
    finally:
        if client is not None:
            client.close()
        restore()
    if asked.is_set():
        print("cds sim: stopped", flush=True)
    return rc


def _place_object(client, args) -> None:
    """Real time: put ``--object`` on its stand (``--object-at``, or the scene's middle) and say where."""
    from .sim.world import OBJECTS

    if args.object == "none":
        return
    w = client.world
    x, y = args.object_at if args.object_at else (sum(w.scene.object_x) / 2, sum(w.scene.object_y) / 2)
    at = [round(x, 4), round(y, 4), round(w.resting_height(OBJECTS[args.object].size), 4)]
    client.place_object(args.object, at)
    print(
        f"cds sim: the {args.object} stands at {at} (its events on {client.keys.sim_events}):"
        f" `cds send target {at[0]:g} {at[1]:g} {at[2]:g}` reaches for it",
        flush=True,
    )


def _run_sim(client, config, args) -> int:
    """``cds sim``'s run: real-time streaming, or lockstep scenario trials."""
    from .sim.world import OBJECTS

    if args.object != "none" and args.object not in OBJECTS:
        raise ParameterError(f"--object {args.object!r}: not an object; choose one of {[*OBJECTS, 'none']}")
    print(f"cds sim: waiting for the service on {client.keys.joint_state} (up to {args.timeout:g} s)", flush=True)
    client.wait_for_service(timeout_s=args.timeout)
    theirs = client.service_rate_hz()
    if theirs is not None and abs(theirs - config.service.rate_hz) > 1e-6 * theirs:
        print(
            f"cds sim: warning: the service ticks at {theirs:g} Hz and this client runs at"
            f" {config.service.rate_hz:g} Hz (--rate): run both at one rate",
            file=sys.stderr,
            flush=True,
        )
    if args.realtime or config.sim.clock == "realtime":
        how_long = "until stopped (Ctrl-C)" if args.duration is None else f"for {args.duration:g} s (--duration)"
        _place_object(client, args)
        print(f"cds sim: streaming at {config.service.rate_hz:g} Hz {how_long}, in real time", flush=True)
        client.run_realtime(args.duration)
        if not client.stopping:
            print(f"cds sim: stopped after {args.duration:g} s (--duration)", flush=True)
        return 0
    from .sim.scenarios import ScenarioRunner

    runner = ScenarioRunner(client, coupled=config.service.coupled)
    ok = 0
    for k in range(args.trials):
        res = runner.run(args.scenario, seed=args.seed + k)
        ok += res.success
        print(
            f"{args.scenario} seed {res.seed}: {'grasped' if res.success else 'failed'}"
            f"{' (premature closure)' if res.premature_closure else ''}"
            f", time to grasp {res.time_to_grasp_s if res.time_to_grasp_s is None else round(res.time_to_grasp_s, 2)} s",
            flush=True,
        )
    print(f"{ok}/{args.trials} grasped; {client.rejected} command(s) refused by the simulator")
    return 0


def _add_sim(sub) -> None:
    """``cds sim``."""
    sim = sub.add_parser("sim", help="the PyBullet simulation client (connects to a running `cds serve`)")
    sim.add_argument("--gui", action="store_true", help="PyBullet GUI instead of headless")
    sim.add_argument("--realtime", action="store_true", help="stream in real time (serve without --lockstep)")
    sim.add_argument(
        "--duration", type=float, default=None, help="real-time mode: stop after this many seconds (default: Ctrl-C)"
    )
    sim.add_argument(
        "--object",
        default="cylinder",
        metavar="NAME",
        help="real-time mode: the object put on its stand at the start (cylinder, cube, ball; none: an empty table)",
    )
    sim.add_argument(
        "--object-at",
        type=float,
        nargs=2,
        default=None,
        metavar=("X", "Y"),
        help="real-time mode: where on the table [m] (default: the middle of the robot's scene)",
    )
    sim.add_argument("--scenario", default="target_jump", help="lockstep mode: the scenario to run")
    sim.add_argument("--trials", type=int, default=3, help="lockstep mode: trials to run")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--rate", type=float, default=None, help="control rate [Hz]; must match the service's")
    sim.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the service")
    _zenoh_flags(sim)
    sim.set_defaults(func=_cmd_sim)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``cds``."""
    p = argparse.ArgumentParser(prog="cds", description="Coupled Dynamical Systems for reach-and-grasp.")
    sub = p.add_subparsers(dest="command", required=True)
    for add in (_add_demo, _add_offline, _add_sim, _add_bench, _add_sweep, _add_service, _add_tools):
        add(sub)
    return p


def _add_demo(sub) -> None:
    """``cds demo``: learn, then every scenario in every mode."""
    from .demos.format import DEFAULT_PERTURBED, DEFAULT_UNPERTURBED
    from .experiments.demo import DEMO_FIG13_TRIALS, DEMO_TRIALS

    demo = sub.add_parser(
        "demo", help="the end-to-end demo: learn, then every scenario coupled and uncoupled in PyBullet"
    )
    demo.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    demo.add_argument(
        "--trials",
        type=int,
        default=DEMO_TRIALS,
        help=f"trials per scenario and mode (default: {DEMO_TRIALS}: a few minutes; the full tables: make experiments)",
    )
    demo.add_argument(
        "--robot",
        default="icub",
        metavar="PROFILE",
        help="the robot: a shipped profile (cds robot --list) or a profile file (default: icub)",
    )
    demo.add_argument(
        "--scenarios",
        default=None,
        help="comma-separated scenarios (default: every scenario the robot's profile runs)",
    )
    demo.add_argument("--modes", default="coupled,uncoupled,clocked", help="comma-separated modes")
    demo.add_argument(
        "--fig13-trials",
        type=int,
        default=DEMO_FIG13_TRIALS,
        help="trials per mode of the pinch-to-power switch at each of Fig. 13's three instants"
        f" (default {DEMO_FIG13_TRIALS}; 0: none)",
    )
    demo.add_argument(
        "--seed-base",
        type=int,
        default=None,
        help="trial k has seed BASE + k (default 50000: held out; the tuning seeds are 1000-29999)",
    )
    demo.add_argument(
        "--relearn", action="store_true", help="learn the grasp set again even if OUT/grasp_set.json exists"
    )
    demo.add_argument("--lasa", action="store_true", help="also learn and plot LASA shapes (the learning showcase)")
    demo.add_argument("--shapes", default="Angle,CShape,Sine,GShape", help="LASA shapes for --lasa")
    demo.add_argument("--jobs", type=int, default=2, help="CPUs for --lasa's fits (default: 2; 1: in this process)")
    demo.add_argument("--address", default=None, help="a running Ray cluster (default: RAY_ADDRESS, else local Ray)")
    demo.add_argument(
        "--cds-trials",
        type=int,
        default=DEFAULT_UNPERTURBED,
        help="synthetic unperturbed trials per grasp (default %(default)s)",
    )
    demo.add_argument(
        "--cds-perturbed",
        type=int,
        default=DEFAULT_PERTURBED,
        help="synthetic perturbed trials per grasp (default %(default)s)",
    )
    demo.set_defaults(func=_cmd_demo)


def _add_robot(sub) -> None:
    """``robot``: the profiles, a profile's check, a robot's URDF."""
    robot = sub.add_parser(
        "robot", help="the robot profiles: list the shipped ones, check one, or export a robot's URDF (docs/robots.md)"
    )
    what = robot.add_mutually_exclusive_group()
    what.add_argument("--list", action="store_true", help="name the shipped robot profiles")
    what.add_argument(
        "--check",
        default=None,
        metavar="PROFILE",
        help="load a profile (a shipped name or a file) in Pinocchio, placo and PyBullet; check its frames, motors,"
        " reach and aperture",
    )
    robot.add_argument("--robot", default=None, metavar="PROFILE", help="the robot profile (default: icub)")
    robot.add_argument("--urdf-out", default=None, metavar="FILE", help="write the URDF with absolute mesh paths here")
    robot.set_defaults(func=_cmd_robot)


def _add_offline(sub) -> None:
    """``generate-demos``, ``learn``, ``robot`` and ``figures``."""
    from .demos.format import DEFAULT_PERTURBED, DEFAULT_UNPERTURBED

    gen = sub.add_parser("generate-demos", help="write SYNTHETIC human-like reach-and-grasp demonstrations")
    gen.add_argument("-o", "--out", required=True, help="output folder")
    gen.add_argument("--robot", default="icub", metavar="PROFILE", help="the robot whose hand the trials are for")
    gen.add_argument("--grasps", default=None, help="comma-separated grasp labels (default: the robot profile's)")
    gen.add_argument("--unperturbed", type=int, default=DEFAULT_UNPERTURBED, help="per grasp (default %(default)s)")
    gen.add_argument("--perturbed", type=int, default=DEFAULT_PERTURBED, help="per grasp (default %(default)s)")
    gen.add_argument("--rate", type=float, default=50.0, help="sampling rate [Hz] (default 50, as the paper)")
    gen.add_argument("--seed", type=int, default=0)
    gen.set_defaults(func=_cmd_generate)

    learn = sub.add_parser("learn", help="learn a grasp set (one CDS per grasp) from demonstrations")
    learn.add_argument("demos", help="folder of *.npz trials (docs/demonstrations.md)")
    learn.add_argument(
        "--robot", default="icub", metavar="PROFILE", help="the robot the trials are for: their motors and grasp labels"
    )
    learn.add_argument("-o", "--out", required=True, help="grasp-set file to write (JSON)")
    learn.add_argument("--k-inference", type=int, default=5, help="K of each inference model (default 5)")
    learn.add_argument("--no-alpha-beta", action="store_true", help="skip fitting alpha/beta to perturbed trials")
    learn.add_argument(
        "--skip-bad", action="store_true", help="learn from the good files, naming each bad one skipped and why"
    )
    learn.add_argument(
        "--jobs", type=int, default=2, help="CPUs fitting alpha/beta (default: 2, on a local Ray; 1: in this process)"
    )
    learn.add_argument("--address", default=None, help="fit on a running Ray cluster")
    learn.add_argument("--seed", type=int, default=0)
    learn.add_argument(
        "--rate-hz",
        type=_positive,
        default=100.0,
        help="the service rate the gains are for: alpha/beta are fitted with the slave stepped at it (default 100)",
    )
    learn.set_defaults(func=_cmd_learn)

    _add_robot(sub)

    about = "the paper's figures as PNG: the 2D example (Figs. 3-7) and, with --model, the robot's (Figs. 5, 8, 9)"
    figs = sub.add_parser("figures", help=about, description=about[0].upper() + about[1:] + ".")
    figs.add_argument("--out", default="out/figures", help="output folder (default: out/figures)")
    figs.add_argument("--model", default=None, help="grasp set: also Figs. 5, 8, 9 on the robot and the fit's profile")
    figs.add_argument("--demos", default=None, help="the demonstrations the grasp set was learned from (with --model)")
    figs.set_defaults(func=_cmd_figures)


def _add_bench(sub) -> None:
    """``cds bench ...``: every benchmark, each beside a baseline."""
    bench = sub.add_parser("bench", help="benchmarks (figures beside a baseline)")
    bsub = bench.add_subparsers(dest="bench", required=True)
    _add_bench_speed(bsub)
    _add_bench_studies(bsub)


def _add_bench_speed(bsub) -> None:
    """The benchmarks of the learning, the CDS, the IK and the service."""
    lasa = bsub.add_parser("lasa", help="SEDS on the LASA handwriting dataset")
    lasa.add_argument("--shapes", default="", help="comma-separated shape names (default: all 26)")
    lasa.add_argument("--json", default=None, help="write one record per shape to this file")
    lasa.add_argument("--models-out", default=None, help="write each model as <shape>.json here")
    lasa.add_argument("--jobs", type=int, default=1, help="CPUs (default: 1, in this process; > 1: on a local Ray)")
    lasa.add_argument("--address", default=None, help="run on a running Ray cluster")
    lasa.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    lasa.set_defaults(func=_cmd_bench_lasa)
    gmr = bsub.add_parser("gmr", help="cost of one GMR query and of a batch")
    gmr.set_defaults(func=_cmd_bench_gmr)
    cds = bsub.add_parser("cds", help="one CDS step (master 3, fingers 9, orientation 3, K = 8)")
    cds.set_defaults(func=_cmd_bench_cds)
    ik = bsub.add_parser("ik", help="one whole-body IK tick beside a damped-least-squares loop")
    ik.add_argument("--targets", type=int, default=30, help="reachable palm poses to track (default: 30)")
    ik.add_argument("--ticks", type=int, default=600, help="ticks per target (default: 600, 3 s at 200 Hz)")
    ik.add_argument("--robot", default="icub", metavar="PROFILE", help="the robot profile (default: icub)")
    ik.add_argument("--markdown", default=None, metavar="FILE", help="also write the table (docs/bench-ik.md)")
    ik.set_defaults(func=_cmd_bench_ik)
    bloop = bsub.add_parser("loop", help="service tick time at 200 Hz and 1 kHz, reaction latency over Zenoh")
    bloop.add_argument("--seconds", type=float, default=6.0, help="duration of each run (default: 6 s)")
    bloop.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="times each 200 Hz run is made, in turn with the others, its targets pooled (default: 3)",
    )
    bloop.add_argument(
        "--robot", default="icub", metavar="PROFILE", help="the robot profile the service drives (default: icub)"
    )
    bloop.add_argument("--markdown", default=None, metavar="FILE", help="also write the runs as a markdown table")
    bloop.set_defaults(func=_cmd_bench_loop)
    bros = bsub.add_parser("ros2", help="ticks to a fresh service's first target, over ROS 2 beside native")
    bros.add_argument("--starts", type=int, default=20, help="fresh services per way in (default: 20)")
    bros.add_argument("--model", default=None, help="grasp set file (default: a small one learned first)")
    bros.add_argument("--markdown", default=None, metavar="FILE", help="also write the table to this file")
    bros.set_defaults(func=_cmd_bench_ros2)
    _add_bench_soak_fuzz(bsub)


def _add_bench_soak_fuzz(bsub) -> None:
    """The benchmarks that run the service for long or against hostile input."""
    soak = bsub.add_parser(
        "soak", help="the service and its clients at 200 Hz for minutes: memory slope, rate, reaction"
    )
    soak.add_argument("--minutes", type=float, default=30.0, help="how long (default: 30)")
    soak.add_argument(
        "--model", default=None, help="grasp set file (default: the demo's, else a small one learned first)"
    )
    soak.add_argument(
        "--rate", type=float, default=200.0, help="control rate of the service and the sim (default: 200)"
    )
    soak.add_argument("--sample-s", type=float, default=10.0, help="seconds between samples (default: 10)")
    soak.add_argument("--ros2", action="store_true", help="with the service's ROS 2 bridge")
    soak.add_argument("--record", action="store_true", help="with `cds record` running")
    soak.add_argument("--view", action="store_true", help="with `cds view` running")
    soak.add_argument("--markdown", default=None, metavar="FILE", help="also write the report as markdown")
    soak.add_argument("--json", default=None, metavar="FILE", help="also write the report as JSON")
    soak.set_defaults(func=_cmd_bench_soak)
    ses = bsub.add_parser("sessions", help="the service's memory against the number of short-lived client sessions")
    ses.add_argument("--sessions", type=int, default=10_000, help="client sessions (default: 10000)")
    ses.add_argument("--model", default=None, help="grasp set file with power_palm_down (default: a small one)")
    ses.add_argument("--markdown", default=None, metavar="FILE", help="also write the report to this file")
    ses.set_defaults(func=_cmd_bench_sessions)
    fuzz = bsub.add_parser("fuzz", help="hostile messages on every input key of a `cds serve` process")
    fuzz.add_argument("--messages", type=int, default=12_000, help="messages in all (default: 12000)")
    fuzz.add_argument("--realtime-share", type=float, default=0.3, help="share sent in real time (default: 0.3)")
    fuzz.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    fuzz.add_argument("--model", default=None, help="grasp set file (default: a small one learned first)")
    fuzz.add_argument("--json", default=None, help="write the result record to this file")
    fuzz.set_defaults(func=_cmd_bench_fuzz)


def _add_bench_keepout(bsub) -> None:
    """``cds bench keepout``: the census of targets into the body and the table."""
    keepout = bsub.add_parser("keepout", help="targets into the body and the table, sent to the running service")
    keepout.add_argument("--robot", default="icub", metavar="PROFILE", help="the robot profile (default: icub)")
    keepout.add_argument("--model", default="out/demo/grasp_set.json", help="grasp set (default: the demo's)")
    keepout.add_argument("--seconds", type=float, default=5.0, help="simulated time per target (default 5)")
    keepout.add_argument("--markdown", default=None, metavar="FILE", help="write the table (docs/bench-keepout.md)")
    no_avoid = "the IK without its avoidance ([ik] avoid = false): the census before it"
    keepout.add_argument("--no-avoid", action="store_true", help=no_avoid)
    keepout.set_defaults(func=_cmd_bench_keepout)


def _add_bench_studies(bsub) -> None:
    """The studies: alpha/beta recovery, the palm's turn, the catch, a cluster's throughput."""
    ab = bsub.add_parser("alphabeta", help="recovery study: the alpha/beta fit on trials made at known gains")
    ab.add_argument("--trials", type=int, default=40, help="trials per set, related and null (default: 40)")
    ab.add_argument("--seed", type=int, default=50000, help="first seed (default: 50000; 1000-29999 are tuning seeds)")
    ab.add_argument("--seeds", type=int, default=1, help="run this many seeds from --seed, one line each (default: 1)")
    ab.add_argument("--jobs", type=int, default=2, help="CPUs (default: 2, on a local Ray; 1: in this process)")
    ab.add_argument("--address", default=None, help="run on a running Ray cluster")
    ab.add_argument("--grasp", default="power_palm_down", help="the grasp whose finger slave is studied")
    ab.add_argument("--json", default=None, help="write the report to this file")
    ab.set_defaults(func=_cmd_bench_alphabeta)
    turn = bsub.add_parser("turn", help="the shortest palm-down to palm-up turn the joint velocity limits allow")
    turn.add_argument("--placements", type=int, default=10, help="catch points (default 10)")
    turn.add_argument("--seed", type=int, default=0, help="seed of the catch points")
    turn.add_argument("--json", default=None, help="also write the figures as JSON")
    turn.add_argument("--robot", default="icub", metavar="PROFILE", help="the robot profile (default: icub)")
    turn.set_defaults(func=_cmd_bench_turn)
    catch = bsub.add_parser("catch", help="the tossed-ball catch at real gravity against the flight time")
    catch.add_argument("--model", default="out/demo/grasp_set.json", help="grasp set (default: the demo's)")
    catch.add_argument("--out", default="out/bench/catch", help="output folder")
    catch.add_argument("--flights", default="0.5,0.7,0.9,1.0,1.2,1.4", help="flight times [s], comma-separated")
    catch.add_argument("--trials", type=int, default=10, help="trials per flight time and mode (default 10)")
    catch.add_argument("--modes", default="coupled,uncoupled,clocked", help="comma-separated modes")
    catch.add_argument("--seed-base", type=int, default=50000, help="trial k has seed BASE + k (default: held out)")
    catch.set_defaults(func=_cmd_bench_catch)
    _add_bench_keepout(bsub)
    kern = bsub.add_parser("kernels", help="the same demonstrations learned under each OpenBLAS kernel, compared")
    kern.add_argument(
        "--kernels", default="Haswell,Prescott,SkylakeX", help="OPENBLAS_CORETYPE names, the first the reference"
    )
    kern.add_argument("--robot", default="icub", metavar="PROFILE", help="the robot profile (default: icub)")
    kern.add_argument("--seed", type=int, default=0, help="the demonstrations' and the learning's seed (the demo's: 0)")
    kern.add_argument(
        "--perturbed", type=int, default=None, help="perturbed demonstrations per grasp (default: the demo's count)"
    )
    kern.add_argument(
        "--demo-trials",
        type=int,
        default=0,
        help="also run cds demo under each kernel, this many seeds per scenario and mode (default 0: not)",
    )
    kern.add_argument("--seed-base", type=int, default=50000, help="the demo's first seed (default 50000: held out)")
    kern.add_argument("--out", default="out/bench/kernels", help="output folder")
    kern.set_defaults(func=_cmd_bench_kernels)
    cl = bsub.add_parser(
        "cluster", help="a sweep's throughput on a two-node Ray cluster on this machine against one node"
    )
    cl.add_argument("--model", default="out/demo/grasp_set.json", help="grasp set (default: the demo's)")
    cl.add_argument("--trials", type=int, default=2, help="trials per scenario and mode (default 2: 30 trials)")
    cl.add_argument("--json", default=None, help="also write the figures as JSON")
    cl.set_defaults(func=_cmd_bench_cluster)


def _add_sweep(sub) -> None:
    """``cds sweep SPEC`` and ``cds sweep report RESULTS``."""
    sweep = sub.add_parser(
        "sweep",
        help="perturbation sweeps on Ray: cds sweep SPEC.toml, or cds sweep report RESULTS.parquet",
        description="Run a sweep spec (docs/sweeps.md) on Ray, one Parquet row per trial; or, as "
        "`cds sweep report RESULTS.parquet`, write its success table and plots.",
    )
    sweep.add_argument("spec", help="the spec (TOML), or the word report")
    sweep.add_argument("results", nargs="?", help="with report: the results file (trials.parquet)")
    sweep.add_argument(
        "--out", default=None, help="output folder (default: out/sweeps/NAME; report: RESULTS' folder/report)"
    )
    sweep.add_argument("--resume", action="store_true", help="skip the trials already in the results, append the rest")
    sweep.add_argument(
        "--address", default=None, help="a running Ray cluster (default: RAY_ADDRESS, else a local Ray started now)"
    )
    sweep.add_argument(
        "--model",
        default=None,
        help="grasp set when the spec names none (default out/demo/grasp_set.json, learned if absent); "
        "report: the sweep's grasp set, for the gains' relation",
    )
    sweep.add_argument(
        "--caption",
        default=None,
        metavar="FILE",
        help="report: a file (the README) whose caption markers take the overview's figures (docs/sweeps.md)",
    )
    sweep.add_argument(
        "--against",
        default=None,
        metavar="REPORT_MD",
        help="report: an earlier run's report.md; its success counts beside this run's, cell by cell",
    )
    sweep.set_defaults(func=_cmd_sweep)


def _add_service(sub) -> None:
    """``cds serve`` and ``cds send``."""
    serve = sub.add_parser("serve", help="run the CDS control service on Zenoh")
    serve.add_argument("--model", default=None, help="grasp set file (cds learn output)")
    serve.add_argument("--rate", type=float, default=None, help="control rate [Hz] (default 200)")
    serve.add_argument("--lockstep", action="store_true", help="one tick per joint-state message (simulation)")
    serve.add_argument("--uncoupled", action="store_true", help="run the uncoupled baseline")
    serve.add_argument("--clocked", action="store_true", help="run the time-indexed baseline (fingers on a clock)")
    serve.add_argument("--max-ticks", type=int, default=None, help=argparse.SUPPRESS)
    serve.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    _zenoh_flags(serve)
    serve.set_defaults(func=_cmd_serve)

    send = sub.add_parser("send", help="send a target, a grasp or a reset to the service")
    ssub = send.add_subparsers(dest="what", required=True)
    st = ssub.add_parser("target", help="move the target (object pose, world frame)")
    for axis in "xyz":  # three positionals: argparse cannot print help for one with a tuple metavar
        st.add_argument(axis, type=float, metavar=axis.upper(), help=f"position {axis} [m], world frame")
    st.add_argument("--quat", type=float, nargs=4, metavar=("X", "Y", "Z", "W"), default=None, help="orientation")
    st.add_argument("--hold", action="store_true", help="move with the grasp held (for example to lift)")
    st.add_argument(
        "--object",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        default=None,
        help="where the object is, when not yet at the target (the fingers follow the hand's distance from it)",
    )
    sg = ssub.add_parser("grasp", help="switch the grasp type (no name: list the service's grasps)")
    sg.add_argument("name", nargs="?", default=None)
    sr = ssub.add_parser("reset", help="start a new episode (the hand's state taken again from the robot)")
    stp = ssub.add_parser("teleop", help="teleoperate: the hand to a pose, the fingers to a closure (no CDS)")
    stp.add_argument("position", type=float, nargs="*", metavar="X Y Z", help="the grasp frame's position [m]")
    stp.add_argument("--quat", type=float, nargs=4, metavar=("X", "Y", "Z", "W"), default=None, help="orientation")
    stp.add_argument("--closure", type=float, default=0.0, help="0 (open) to 1 (the grasp's closed posture)")
    stp.add_argument("--grasp", default=None, help="whose postures and frame (default: the service's grasp)")
    stp.add_argument("--seconds", type=float, default=1.0, help="how long to stream it (the dead-man holds after)")
    stp.add_argument("--stop", action="store_true", help="leave teleoperation: the hand holds (phase idle)")
    for sp in (st, sg, sr, stp):
        sp.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the service")
        _zenoh_flags(sp)
    send.set_defaults(func=_cmd_send)


def _add_tools(sub) -> None:
    """The service's tools: ``monitor``, ``record``, ``replay``, ``view``, ``health``, ``config``."""
    mon = sub.add_parser("monitor", help="live status of the service")
    mon.add_argument("--count", type=int, default=None, help="stop after N status lines")
    mon.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
    _zenoh_flags(mon)
    mon.set_defaults(func=_cmd_monitor)

    rec = sub.add_parser("record", help="record one robot's traffic as MCAP with ROS 2 schemas (Foxglove opens it)")
    rec.add_argument("-o", "--out", required=True, help="the .mcap file to write")
    rec.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    _zenoh_flags(rec)
    rec.set_defaults(func=_cmd_record)

    rp = sub.add_parser("replay", help="send a recording's targets and grasps to the service, spaced as recorded")
    rp.add_argument("file", help="an .mcap file written by `cds record` or `cds demo`")
    rp.add_argument("--speed", type=float, default=1.0, help="faster (>1) or slower (<1) than recorded")
    _zenoh_flags(rp)
    rp.set_defaults(func=_cmd_replay)

    vw = sub.add_parser("view", help="a live view of the robot in the browser (viser)")
    vw.add_argument("--host", default="127.0.0.1", help="address to serve the page on (default: loopback)")
    vw.add_argument("--port", type=int, default=8080)
    vw.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    _zenoh_flags(vw)
    vw.set_defaults(func=_cmd_view)

    hl = sub.add_parser("health", help="ask the service's health queryable (exit 0 when alive)")
    hl.add_argument("--timeout", type=float, default=3.0)
    _zenoh_flags(hl)
    hl.set_defaults(func=_cmd_health)

    conf = sub.add_parser("config", help="print every option with its default, or check a file")
    conf.add_argument("--defaults", action="store_true", help="print the defaults as TOML (the default action)")
    conf.add_argument("--check", default=None, metavar="FILE", help="validate a configuration file")
    conf.add_argument(
        "--model",
        default=None,
        metavar="M.json",
        help="with --check: also check the file against this grasp set and its robot (grasp names, the hand's motors)",
    )
    conf.set_defaults(func=_cmd_config)


def main(argv=None) -> int:
    """Entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CDSError as exc:
        print(f"cds: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
