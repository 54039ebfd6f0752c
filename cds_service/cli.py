"""The ``cds`` command line (also ``python -m cds_service``).

Sub-commands:
    cds demo [--out DIR]                       the main job (see README)
    cds bench lasa [--shapes A,B] [--json F] [--models-out DIR] [--jobs N]
    cds bench gmr                              GMR query cost beside a naive GMR
"""

from __future__ import annotations

import argparse
import os
import sys

from .errors import CDSError

__all__ = ["main", "build_parser"]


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

    results = run_lasa(shapes, jobs=args.jobs, random_state=args.seed, models_out=args.models_out, progress=progress)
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


def _cmd_demo(args) -> int:
    from .showcase import run_learning_showcase

    run_learning_showcase(args.out, shapes=args.shapes.split(","), jobs=args.jobs)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``cds``."""
    p = argparse.ArgumentParser(prog="cds", description="Coupled Dynamical Systems for reach-and-grasp.")
    sub = p.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="run the main demonstration and write its outputs")
    demo.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    demo.add_argument("--shapes", default="Angle,CShape,Sine,GShape", help="LASA shapes to learn")
    demo.add_argument("--jobs", type=int, default=2, help="worker processes (default: 2)")
    demo.set_defaults(func=_cmd_demo)

    bench = sub.add_parser("bench", help="benchmarks (figures beside a baseline)")
    bsub = bench.add_subparsers(dest="bench", required=True)
    lasa = bsub.add_parser("lasa", help="SEDS on the LASA handwriting dataset")
    lasa.add_argument("--shapes", default="", help="comma-separated shape names (default: all 26)")
    lasa.add_argument("--json", default=None, help="write one record per shape to this file")
    lasa.add_argument("--models-out", default=None, help="write each model as <shape>.json here")
    lasa.add_argument("--jobs", type=int, default=1, help="worker processes (default: 1)")
    lasa.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    lasa.set_defaults(func=_cmd_bench_lasa)
    gmr = bsub.add_parser("gmr", help="cost of one GMR query and of a batch")
    gmr.set_defaults(func=_cmd_bench_gmr)
    return p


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
