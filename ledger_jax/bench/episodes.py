"""``python -m ledger_jax.bench episodes --tasks A,B --episodes 50 [--backend cpu] [--json]``.

Oracle subgoals + the scripted executor on seeded test episodes of each task: success table
per task (overall and per difficulty), failure reasons, episodes/s (wall clock of the run,
compile included and, separately, a second timed pass when ``--repeat`` is given).
The last line with ``--json`` is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.bench episodes")
    ap.add_argument("--tasks", default="VideoUnmask", help="comma-separated task names, or 'all'")
    ap.add_argument("--episodes", type=int, default=50, help="test episodes 0..N-1 per task")
    ap.add_argument("--indices", default="", help="comma-separated episode indices (overrides --episodes)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--mode", default="oracle", choices=("oracle", "privileged"))
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--repeat", action="store_true", help="time a second (compiled) pass too")
    ap.add_argument("--compile-only", action="store_true",
                    help="compile each task's programs into the persistent cache and exit (no episodes run): "
                         "run several of these in parallel, then time the tasks one after another")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import envs
    from envs.physics import enable_compilation_cache
    from ledger_jax.harness import RunTiming
    from policies.rollout import Runner, run_episodes
    from envs.tasks import base
    enable_compilation_cache()
    names = list(envs.TASKS) if args.tasks == "all" else [t.strip() for t in args.tasks.split(",") if t.strip()]
    for n in names:
        envs.TASKS[n]                                  # unknown names fail here, with the valid ones
    rows = {}
    for n in names:
        t0 = time.time()
        runner = Runner(envs.make(n, backend=args.backend), chunk=args.chunk)
        idx = [int(v) for v in args.indices.split(",")] if args.indices else list(range(args.episodes))
        if args.compile_only:
            row = dict(compile_only=True, **runner.compile(runner.env.episodes(args.split, args.seed, np.asarray(idx, np.int32)),
                                                          mode=args.mode))
            rows[n] = row
            print("[row] " + json.dumps(dict(task=n, **row)), flush=True)
            continue
        tm = RunTiming(len(idx))     # JAX compile seconds seen while the episodes ran (jax.monitoring)
        try:
            res = run_episodes(n, idx, split=args.split, seed=args.seed, mode=args.mode, runner=runner)
        finally:
            tm.close()
        steady = tm.wall_s - tm.compile_s      # both over the whole call (episode setup included)
        row = dict(success=res["success_rate"], episodes=len(res["status"]), wall_s=round(res["wall_s"], 2),
                   episodes_per_s=round(res["episodes_per_s"], 3), backend=runner.env.physics.backend,
                   compile_s=round(tm.compile_s, 2),
                   episodes_per_s_steady=round(len(res["status"]) / steady, 3) if steady > 0 else None)
        for d, dn in enumerate(base.DIFFICULTIES):
            sel = res["difficulty"] == d
            row[dn] = float(np.mean(res["status"][sel] == base.SUCCESS)) if sel.any() else None
        reasons = {}
        for r in res["reasons"]:
            reasons[r] = reasons.get(r, 0) + 1
        row["reasons"] = reasons
        row["n_privileged"] = int(np.sum(res["n_privileged"]))
        row["mean_steps"] = float(np.mean(res["steps"]))
        if args.repeat:
            res2 = run_episodes(n, idx, split=args.split, seed=args.seed, mode=args.mode, runner=runner)
            row["episodes_per_s_compiled"] = round(res2["episodes_per_s"], 3)
        row["total_s"] = round(time.time() - t0, 1)
        rows[n] = row
        print("[row] " + json.dumps(dict(task=n, **row)), flush=True)   # a run cut short keeps its finished tasks
        print(f"{n:18s} success {row['success']*100:5.1f}%  easy {row['easy']}  medium {row['medium']}  "
              f"hard {row['hard']}  {row['episodes_per_s']:.3f} ep/s  reasons {reasons}", flush=True)
        bad = [int(i) for i, s in zip(res["index"], res["status"]) if s != base.SUCCESS]
        if bad:
            print(f"  not successful: {bad} {[res['reasons'][i] for i, s in enumerate(res['status']) if s != base.SUCCESS]}"
                  f" stages {[int(res['stage'][i]) for i, s in enumerate(res['status']) if s != base.SUCCESS]}", flush=True)
    if args.compile_only:
        return 0
    mean = float(np.mean([r["success"] for r in rows.values()])) if rows else 0.0
    print(f"mean success {mean*100:.1f}% over {len(rows)} tasks")
    if args.json:
        import jax
        print(json.dumps(dict(bench="episodes", tasks=rows, mean_success=mean, device=str(jax.devices()[0]),
                              mode=args.mode, split=args.split, seed=args.seed)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
