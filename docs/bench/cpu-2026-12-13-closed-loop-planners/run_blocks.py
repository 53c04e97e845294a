"""# host: the closed-loop figures of docs/bench/cpu-2026-12-13-closed-loop-planners with mixed difficulties.

Test indices ``index % 50`` < 26 are easy, < 38 medium, else hard, so the first N indices of a
split are all easy. This runs ``python -m ledger_jax.sweep`` once per block of indices into one
output directory (``resume``: results.json / table.md aggregate every block), in one process so
each task's runner compiles once (equal block sizes keep the batch, and so the runner, the same).

  python docs/bench/cpu-2026-12-13-closed-loop-planners/run_blocks.py --planner ledger --tasks Permanence,Reference \
      --blocks 0,3,26,38 --per-block 3 --out runs/planners-ledger
"""
import argparse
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
    a = p.parse_args(argv)
    tasks = tuple(t for t in a.tasks.replace(",", " ").split() if t)
    t0 = time.time()
    for off in (int(b) for b in a.blocks.split(",")):
        cfg = C.SweepConfig(tasks=tasks, planner=a.planner, backend=a.backend, batch=a.per_block,
                            episodes=a.per_block, episode_offset=off, seeds=(a.seed,), out=a.out, resume=True,
                            name=f"closed-loop-planners-{a.planner}")
        res = sweep.run(cfg, progress=False)
        print(f"[blocks] {a.planner} block {off}..{off + a.per_block - 1} done at {time.time() - t0:.0f} s; "
              f"avg so far {100 * res['avg']:.1f}%", flush=True)


if __name__ == "__main__":
    main()
