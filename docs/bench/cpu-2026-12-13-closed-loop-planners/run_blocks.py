"""# host: the closed-loop figures of docs/bench/cpu-2026-12-13-closed-loop-planners with mixed difficulties.

Test indices ``index % 50`` < 26 are easy, < 38 medium, else hard, so the first N indices of a
split are all easy. This runs ``python -m ledger_jax.sweep`` once per block of indices into one
output directory (``resume``: results.json / table.md aggregate every block), in one process so
each task's runner compiles once (equal block sizes keep the batch, and so the runner, the same).

  python docs/bench/cpu-2026-12-13-closed-loop-planners/run_blocks.py --planner ledger --tasks Permanence,Reference \
      --blocks 0,3,26,38 --per-block 3 --out runs/planners-ledger

``--task-major`` runs every block of one task before the next task (one task's runner serves all of
its blocks, whatever the runner cache keeps); ``--perception`` / ``--on-defer`` / ``--config`` pass
the sweep's settings of those names.
"""
import argparse
import dataclasses
import time

from ledger_jax import config as C
from ledger_jax import sweep


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--planner", required=True)
    p.add_argument("--tasks", required=True)
    p.add_argument("--blocks", default="0,3,26,38", help="first index of each block")
    p.add_argument("--per-block", type=int, default=3)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--backend", default="cpu")
    p.add_argument("--out", required=True)
    p.add_argument("--config", default=None, help="shipped config or file the run starts from")
    p.add_argument("--perception", default=None)
    p.add_argument("--on-defer", default=None)
    p.add_argument("--task-major", action="store_true", help="all blocks of a task before the next task")
    a = p.parse_args(argv)
    import envs
    tasks = C.resolve_tasks([t for t in a.tasks.replace(",", " ").split() if t], envs.TASKS)
    base = C.load_file(a.config) if a.config else C.SweepConfig()
    extra = {k: v for k, v in (("perception", a.perception), ("on_defer", a.on_defer)) if v is not None}
    t0 = time.time()
    groups = [(t,) for t in tasks] if a.task_major else [tasks]
    for group in groups:
        for off in (int(b) for b in a.blocks.split(",")):
            cfg = dataclasses.replace(base, tasks=group, planner=a.planner, backend=a.backend, batch=a.per_block,
                                      episodes=a.per_block, episode_offset=off, seeds=(a.seed,), out=a.out,
                                      resume=True, name=f"closed-loop-planners-{a.planner}", **extra)
            res = sweep.run(cfg, progress=False)
            print(f"[blocks] {a.planner} {','.join(group)} block {off}..{off + a.per_block - 1} done at "
                  f"{time.time() - t0:.0f} s; avg so far {100 * res['avg']:.1f}% ({100 * res['avg_assisted']:.1f}% assisted)", flush=True)


if __name__ == "__main__":
    main()
