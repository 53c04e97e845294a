"""# host: ButtonUnmaskSwap (and neighbours) closed loop on chosen blocks of (seed, first index).

Like docs/bench/cpu-2026-12-13-closed-loop-planners/run_blocks.py, but each block names its seed, so one output
directory (``resume``) aggregates blocks of several seeds: results.json / table.md cover them all.
Equal block sizes keep the batch (and so the compiled runner) the same across blocks.

  PYTHONPATH=. python docs/bench/cpu-2026-12-13-buttonunmaskswap-reveal/run_blocks.py --tasks ButtonUnmaskSwap \
      --blocks 7:0,7:4,7:26,7:38 --per-block 4 --out runs/bus-after

Run from the tree under test (``PYTHONPATH=.``: so that an installed copy elsewhere does not win).
"""
import argparse
import time

from ledger_jax import config as C
from ledger_jax import sweep


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--planner", default="ledger")
    p.add_argument("--tasks", required=True)
    p.add_argument("--blocks", required=True, help="seed:first_index,... (one block per item)")
    p.add_argument("--per-block", type=int, default=4)
    p.add_argument("--backend", default="cpu")
    p.add_argument("--out", required=True)
    p.add_argument("--name", default="buttonunmaskswap-reveal")
    a = p.parse_args(argv)
    tasks = tuple(t for t in a.tasks.replace(",", " ").split() if t)
    t0 = time.time()
    for blk in a.blocks.split(","):
        seed, off = (int(v) for v in blk.split(":"))
        cfg = C.SweepConfig(tasks=tasks, planner=a.planner, backend=a.backend, batch=a.per_block,
                            episodes=a.per_block, episode_offset=off, seeds=(seed,), out=a.out, resume=True,
                            name=a.name)
        res = sweep.run(cfg, progress=False)
        print(f"[blocks] seed {seed} indices {off}..{off + a.per_block - 1} done at {time.time() - t0:.0f} s; "
              f"avg so far {100 * res['avg']:.1f}%", flush=True)


if __name__ == "__main__":
    main()
