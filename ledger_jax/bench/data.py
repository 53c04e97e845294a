"""``python -m ledger_jax.bench data --dataset DIR [--batch 64 --memory 32 --iters 10] [--json]``.

Times the device re-render of training batches from a ``states`` dataset: per step one jitted
call renders, for ``--batch`` samples of ``ds.stratified_sampler``, the front and wrist frames at
the sample and ``--memory`` front frames of its frame memory (``np.linspace(0, t, 32)``), i.e.
batch x (2 + memory) frames. Reports frames per second (compile excluded, the mean of ``--iters``
calls after one warm call), the dataset's device bytes and what one batch would read as decoded
pixels. The last line with ``--json`` is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.bench data")
    ap.add_argument("--dataset", required=True, help="a dataset folder holding the states format")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--memory", type=int, default=32)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np
    from envs.physics import enable_compilation_cache
    from ledger_jax.data import open_dataset
    enable_compilation_cache()
    ds = open_dataset(args.dataset, format="states")
    t0 = time.time()
    frames = ds.device_source()
    load_s = time.time() - t0

    def step(tables, episode, frame):
        # the frame memory's np.linspace(0, t, memory).astype(int), on the device
        idx = jnp.linspace(jnp.zeros_like(frame, jnp.float32), frame.astype(jnp.float32), args.memory,
                           axis=-1).astype(jnp.int32)
        now = frames.render(tables, episode, frame[:, None])
        past = frames.render(tables, episode, idx, cameras=("front",))
        return now["front"], now["wrist"], past["front"]

    fn = jax.jit(step)
    sampler = ds.stratified_sampler(args.batch, args.seed)
    batches = [jnp.asarray(next(sampler)) for _ in range(args.iters + 1)]
    t0 = time.time()
    jax.block_until_ready(fn(frames.tables, batches[0][:, 0], batches[0][:, 1]))
    compile_s = time.time() - t0
    t0 = time.time()
    for b in batches[1:]:
        out = fn(frames.tables, b[:, 0], b[:, 1])
    jax.block_until_ready(out)
    per = (time.time() - t0) / args.iters
    n_frames = args.batch * (2 + args.memory)
    row = dict(dataset=args.dataset, device=str(jax.devices()[0].device_kind), tasks=len(frames.tasks),
               episodes=len(ds.episodes), frames_total=int(sum(e["length"] for e in ds.episodes)), res=ds.res,
               batch=args.batch, memory=args.memory, frames_per_batch=n_frames, load_s=round(load_s, 2),
               compile_s=round(compile_s, 2), batch_ms=round(1e3 * per, 2), frames_per_s=round(n_frames / per, 1),
               device_bytes=frames.nbytes(), batch_pixel_bytes=n_frames * ds.res * ds.res * 3)
    print(f"re-render {args.batch} x (2 + {args.memory}) = {n_frames} frames at {ds.res}px: {row['batch_ms']} ms per batch, "
          f"{row['frames_per_s']} frames/s ({row['device_bytes'] / 1e6:.1f} MB of states on the device)")
    if args.json:
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
