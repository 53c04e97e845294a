"""``python -m ledger_jax.bench scaling --devices 1,2,4,8 [--tasks PickXtimes] [--episodes 64] [--json]``.

Episodes/hour of the closed-loop sweep (``ledger_jax.sweep.run``) per device count: for each N
the same episodes run twice in one process, ``--devices N`` and batch ``--batch`` (default
16 per device), first to compile (``first_s``: compile + run), then timed on the compiled
runners (``timed_s``, ``episodes_per_hour``). Also per device, the speed-up over the first
count, and whether every count gave the same per-episode results (status, reason, steps,
subgoals) as the first. ``--policy pi05 --checkpoint random:small`` times pi0.5 (random weights).

On a CPU host, ``--cpu-devices K`` forces K host devices (``XLA_FLAGS``, set before JAX starts);
CPU numbers only show that the path runs (the callbacks of N devices share the same cores).
The last line with ``--json`` is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.bench scaling")
    ap.add_argument("--devices", default="1,2", help="comma-separated device counts, e.g. 1,2,4,8")
    ap.add_argument("--tasks", default="PickXtimes")
    ap.add_argument("--episodes", type=int, default=16, help="episodes per task (seed 7)")
    ap.add_argument("--batch", type=int, default=0, help="slots in the batch (default 16 x devices; "
                                                         "a fixed value compares the same batch)")
    ap.add_argument("--per-device", type=int, default=16, help="slots per device when --batch is 0")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--policy", default="scripted")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--planner", default="ledger")
    ap.add_argument("--chunk", type=int, default=25)
    ap.add_argument("--cpu-devices", type=int, default=0, help="force K CPU host devices (set before JAX starts)")
    ap.add_argument("--out", default=None, help="keep the sweep outputs here (default: a temp dir)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    counts = [int(v) for v in args.devices.split(",") if v.strip()]
    if args.cpu_devices:
        if "jax" in sys.modules:
            print("error: --cpu-devices must be applied before JAX is imported", file=sys.stderr)
            return 2
        flag = f"--xla_force_host_platform_device_count={args.cpu_devices}"
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()

    import jax

    from ledger_jax import config as C
    from ledger_jax import results as R
    from ledger_jax import sweep

    root = args.out or tempfile.mkdtemp(prefix="ledger_jax_scaling_")
    rows, ref = [], None
    for n in counts:
        batch = args.batch or args.per_device * n
        base = dict(tasks=tuple(t for t in args.tasks.split(",") if t), episodes=args.episodes, seeds=(7,),
                    batch=batch, devices=n, backend=args.backend, policy=args.policy, checkpoint=args.checkpoint,
                    planner=args.planner, chunk=args.chunk)
        try:
            C.validate(C.SweepConfig(**base))
        except C.ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        walls = []
        for phase in ("first", "timed"):
            out = os.path.join(root, f"d{n}_{phase}")
            t0 = time.time()
            res = sweep.run(C.SweepConfig(**base, out=out), progress=False)
            walls.append(time.time() - t0)
        recs = R.read_episodes(os.path.join(out, "episodes.jsonl"))
        per_ep = {(r["task"], r["seed"], r["index"]): (r["status"], r["reason"], r["steps"],
                                                        tuple(d.get("subgoal") for d in r["decisions"]))
                  for r in recs}
        ref = per_ep if ref is None else ref
        tp = res["metadata"]["throughput"]
        row = dict(devices=n, batch=batch, episodes=len(recs), first_s=round(walls[0], 2), timed_s=round(walls[1], 2),
                   episodes_per_hour=tp["episodes_per_hour"], episodes_per_hour_per_device=tp["episodes_per_hour_per_device"],
                   success=res["avg"], same_results_as_first=per_ep == ref)
        rows.append(row)
        print(f"devices {n}: batch {batch}, {row['episodes']} episodes, first pass {row['first_s']:.1f} s, "
              f"timed {row['timed_s']:.1f} s, {row['episodes_per_hour']:.0f} episodes/h "
              f"({row['episodes_per_hour_per_device']:.0f} per device), success {100 * row['success']:.1f}%, "
              f"same results {row['same_results_as_first']}", flush=True)
    for row in rows:
        row["speedup"] = round(row["episodes_per_hour"] / rows[0]["episodes_per_hour"], 3) if rows[0]["episodes_per_hour"] else None
    if args.json:
        d = jax.local_devices()[0]
        print(json.dumps(dict(bench="scaling", rows=rows, tasks=args.tasks, policy=args.policy,
                              checkpoint=args.checkpoint, planner=args.planner, backend=args.backend,
                              platform=d.platform, device_kind=d.device_kind, local_devices=jax.local_device_count(),
                              out=root)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
