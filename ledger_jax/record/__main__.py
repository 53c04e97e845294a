"""``python -m ledger_jax.record``: write demonstration datasets (LeRobot v2.1 and/or states).

    python -m ledger_jax.record --tasks Permanence --split train --episodes 100 --seeds 0 --out runs/demos
    python -m ledger_jax.record --tasks all --split val --episodes 50 --seeds 0,1 --format states --out runs/val
    python -m ledger_jax.record ... --out runs/demos --resume      # continue an interrupted recording
    python -m ledger_jax.record --tasks all --format states --workers 8 --out runs/demos   # 8 processes, merged
"""
from __future__ import annotations

import argparse
import sys

from ledger_jax import config as C


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m ledger_jax.record", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="all", help="task names, suite names or 'all' (comma-separated)")
    p.add_argument("--split", default="train", help="train or val (the test split is refused)")
    p.add_argument("--episodes", type=int, default=None,
                   help="episode indices 0..N-1 per task and seed (default: the whole split: train 100, val 50)")
    p.add_argument("--seeds", default="0", help="comma-separated seeds")
    p.add_argument("--backend", default="auto", help="physics backend: auto, cpu, mjx")
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument("--format", default="both", help="lerobot, states or both")
    p.add_argument("--res", type=int, default=256,
                   help="image side in pixels: RoboMME's 224 or 256; smaller for CPU runs (at least 8)")
    p.add_argument("--batch", type=int, default=0, help="episodes stepped at once (default: cpu 16, mjx 1024)")
    p.add_argument("--chunk", type=int, default=100, help="control steps per compiled chunk")
    p.add_argument("--workers", type=int, default=1,
                   help="recorder processes at once, each a share of the tasks, merged into --out (states format)")
    p.add_argument("--resume", action="store_true", help="continue the dataset in --out (same settings)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def settings_from(args):
    from envs.tasks.base import SPLITS
    from ledger_jax.record import Settings
    try:
        seeds = tuple(int(x) for x in args.seeds.split(",") if x.strip())
    except ValueError:
        raise C.ConfigError(f"field 'seeds': {args.seeds!r} is not a comma-separated list of integers") from None
    episodes = args.episodes if args.episodes is not None else SPLITS.get(args.split, 1)
    return Settings(tasks=tuple(t.strip() for t in args.tasks.split(",") if t.strip()), split=args.split,
                    episodes=episodes, seeds=seeds, res=args.res, format=args.format, backend=args.backend,
                    batch=args.batch, chunk=args.chunk)


def main(argv=None) -> int:
    from envs.physics import enable_compilation_cache
    from ledger_jax.record import record, summary_table
    args = parse_args(argv)
    try:
        settings = settings_from(args)
        enable_compilation_cache()
        if args.workers < 1:
            raise C.ConfigError(f"field 'workers': must be >= 1, got {args.workers}")
        if args.workers > 1:
            return _main_parallel(settings, args)
        summary = record(settings, args.out, resume=args.resume, progress=not args.no_progress)
    except C.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: every committed episode is kept in {args.out}; rerun with --resume", file=sys.stderr)
        return 130
    print(summary_table(summary))
    print(f"{summary['episodes']} episodes in {args.out}; this run: {summary['frames']} frames in "
          f"{summary['wall_s']:.1f} s ({summary['frames_per_s']:.0f} frames/s; device {summary['device_s']:.1f} s, "
          f"writing {summary['write_s']:.1f} s)")
    return 0


def _main_parallel(settings, args) -> int:
    from ledger_jax.data import DatasetError
    from ledger_jax.record import summary_table
    from ledger_jax.record.parallel import record_parallel
    try:
        summary = record_parallel(settings, args.out, args.workers, resume=args.resume)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary_table(summary))
    print(f"{summary['episodes']} episodes, {summary['frames']} frames in {args.out} (merged from "
          f"{summary['processes']} recorder processes; this run {summary['wall_s']:.1f} s)")
    for line in summary["failed"]:
        print(f"error: {line}", file=sys.stderr)
    if summary["interrupted"]:
        print(f"interrupted: every committed episode is kept in {args.out}; rerun with --resume", file=sys.stderr)
        return 130
    return 1 if summary["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
