"""``python -m ledger_jax.data``: dataset tools (host code).

    python -m ledger_jax.data cache DIR      # render every frame of a states dataset once (ledger_jax.data.cache)
    python -m ledger_jax.data info DIR       # what the dataset holds: tasks, episodes, frames
    python -m ledger_jax.data merge OUT SRC...   # states datasets of disjoint episodes become one (ledger_jax.data.merge)
"""
from __future__ import annotations

import argparse
import collections
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ledger_jax.data", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("cache", help="render every frame of a states dataset once, for the host image path")
    c.add_argument("dataset")
    c.add_argument("--no-progress", action="store_true")
    i = sub.add_parser("info", help="tasks, episodes and frames of a dataset")
    i.add_argument("dataset")
    m = sub.add_parser("merge", help="states datasets of disjoint episodes become one new dataset")
    m.add_argument("out")
    m.add_argument("sources", nargs="+")
    args = p.parse_args(argv)
    from ledger_jax.data import DatasetError, open_dataset
    if args.cmd == "merge":
        from ledger_jax.data.merge import merge
        try:
            info = merge(args.out, args.sources)
        except DatasetError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"{args.out}: {info['total_episodes']} episodes, {info['total_frames']} frames, "
              f"{info['total_tasks']} tasks from {len(args.sources)} datasets")
        return 0
    try:
        ds = open_dataset(args.dataset)
        if args.cmd == "cache":
            from ledger_jax.data.cache import build_cache
            print(build_cache(ds, progress=not args.no_progress))
        else:
            per = collections.Counter(ep["task"] for ep in ds.episodes)
            frames = collections.Counter()
            for ep in ds.episodes:
                frames[ep["task"]] += int(ep["length"])
            print(f"{args.dataset}: {ds.format}, {len(ds.episodes)} episodes, {sum(frames.values())} frames, "
                  f"{ds.res} px")
            for task in ds.tasks:
                print(f"  {task}: {per[task]} episodes, {frames[task]} frames")
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
