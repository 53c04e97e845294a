"""``python -m ledger_jax.bench record --task T --backend B --batch N --format states|lerobot|both``.

Times ``ledger_jax.record`` on one task: the chunk program is compiled first (``Runner.compile``,
and for the LeRobot layout one re-render batch), then ``--batch`` episodes are recorded into
``--out`` (a temporary folder by default). Reports frames written per second (= control steps of
the kept episodes, demonstration included) over the recording's wall clock, its device and writing
seconds, bytes per frame of each format, and with ``--mp4`` the host's mp4v encoding alone
(frames per second of one camera at ``--res``). The last line with ``--json`` is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np


def mp4_rate(res: int, frames: int = 400) -> float:
    """# host: mp4v frames written per second at res x res (a moving test picture, one writer)."""
    from envs.render.video import write_mp4
    yy, xx = np.mgrid[:res, :res]
    pics = np.stack([np.stack([(xx + 3 * t) % 256, (yy + t) % 256, (xx + yy + t) % 256], -1) for t in range(frames)])
    with tempfile.TemporaryDirectory() as d:
        t0 = time.time()
        write_mp4(pics.astype(np.uint8), os.path.join(d, "x.mp4"))
        return frames / (time.time() - t0)


def _dir_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(path) for f in fs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.bench record")
    ap.add_argument("--task", default="PickXtimes")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--batch", type=int, default=16, help="episodes recorded at once (one batch)")
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--format", default="states", choices=("states", "lerobot", "both"))
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="", help="dataset folder (default: a temporary one, removed)")
    ap.add_argument("--mp4", action="store_true", help="also time mp4v encoding alone on the host")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import jax
    from envs.physics import enable_compilation_cache
    from policies.rollout import cached_runner
    from envs.tasks.base import SPLITS
    from ledger_jax.data.device import scene_render
    from ledger_jax.record import Settings, record
    enable_compilation_cache()
    # exactly one batch: n indices per seed, n the largest divisor of the batch within the train split
    n = max(d for d in range(1, min(args.batch, SPLITS["train"]) + 1) if args.batch % d == 0)
    seeds = tuple(range(args.seed, args.seed + args.batch // n))
    settings = Settings(tasks=(args.task,), split="train", episodes=n, seeds=seeds, res=args.res, format=args.format,
                        backend=args.backend, batch=args.batch, chunk=args.chunk)
    t0 = time.time()
    runner = cached_runner(args.task, args.backend, args.chunk, states=True)
    eps = runner.env.episodes("train", args.seed, np.arange(args.batch, dtype=np.int32) % n)
    comp = runner.compile(eps)
    if args.format != "states":
        sc = scene_render(args.task, args.res)
        z = np.zeros((1, len(sc.bodies), 3), np.float32)
        sc.render_episode(z, np.concatenate([np.ones((1, len(sc.bodies), 1)), z], -1).astype(np.float32),
                          np.asarray(runner.env.task.scene.geom_rgba, np.float32)[None])
    compile_s = time.time() - t0
    out = args.out or tempfile.mkdtemp(prefix="bench_record_")
    try:
        s = record(settings, out, progress=False)
        row = dict(task=args.task, backend=runner.env.physics.name if hasattr(runner.env.physics, "name") else args.backend,
                   device=str(jax.devices()[0].device_kind), batch=args.batch, format=args.format, res=args.res,
                   compile_s=round(compile_s, 2), chunk_compile_s=comp.get("chunk_compile_s"),
                   kept=s["episodes"], attempted=sum(r["attempted"] for r in s["tasks"].values()),
                   frames=s["frames"], wall_s=round(s["wall_s"], 3), device_s=round(s["device_s"], 3),
                   write_s=round(s["write_s"], 3), frames_per_s=round(s["frames_per_s"], 1))
        for sub in ("states", "data", "videos"):
            if os.path.isdir(os.path.join(out, sub)) and s["frames"]:
                row[f"{sub}_bytes_per_frame"] = round(_dir_bytes(os.path.join(out, sub)) / s["frames"], 1)
        row["pixels_bytes_per_frame"] = 2 * args.res * args.res * 3
    finally:
        if not args.out:
            import shutil
            shutil.rmtree(out, ignore_errors=True)
    if args.mp4:
        row["mp4_frames_per_s"] = round(mp4_rate(args.res), 1)
    print(f"{args.task} {args.format} batch {args.batch}: {row['kept']}/{row['attempted']} kept, {row['frames']} frames "
          f"in {row['wall_s']} s = {row['frames_per_s']} frames/s (device {row['device_s']} s, writing {row['write_s']} s; "
          f"compile {row['compile_s']} s before)")
    if args.json:
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
