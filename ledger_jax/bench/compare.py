"""``python -m ledger_jax.bench compare A B [--json]``: are two sweeps' per-episode results the same?

A and B are sweep output directories (their ``episodes.jsonl`` and any part files) or episode
files (``.jsonl``, or ``.jsonl.gz`` as kept in docs/bench). Over the episodes both hold (same task, split, seed, index), per task: how many differ in
anything the closed loop decided (status, reason, steps, the subgoals given, the completed
steps, the plans and prompt hashes, privileged steps), how many changed status, and each side's
success rate on those common episodes.

Why: the sweep promises that an episode's result depends only on (task, split, seed, index). On a
CPU the tests check that exactly (batch sizes, device counts, workers). On a GPU, MJX's float32
physics with unordered reductions is not bitwise reproducible, and contact-rich episodes amplify
the difference (the paper protocol twice on one H100: BENCHMARKS.md, GPU reproducibility); this tool
says how much, e.g. with and without ``XLA_FLAGS=--xla_gpu_deterministic_ops=true``.
The last line with ``--json`` is one JSON object (host code only; no JAX).
"""
from __future__ import annotations

import argparse
import gzip
import json
import os
import sys
from typing import Any, Dict, List, Mapping, Tuple

from ledger_jax import distributed as DI
from ledger_jax import results as R


def load(path: str) -> Dict[Tuple, Dict[str, Any]]:
    """Episode records by key from a sweep directory (merged file and part files) or a .jsonl file."""
    return {R.episode_key(r): r for r in records(path)}


def records(path: str) -> List[Dict[str, Any]]:
    """Episode records of a sweep directory (merged file and part files, one per key) or of an
    episodes file (``.jsonl``, or ``.jsonl.gz`` as kept in docs/bench)."""
    if os.path.isdir(path):
        recs = DI.read_all(path)
    elif path.endswith(".gz") and os.path.exists(path):
        with gzip.open(path, "rt", encoding="utf-8") as f:
            recs = [json.loads(line) for line in f if line.strip()]
    elif os.path.exists(path):
        recs = R.read_episodes(path)
    else:
        raise FileNotFoundError(f"{path}: no such sweep directory or episodes file")
    return recs


def outcome(rec: Mapping[str, Any]) -> Tuple:
    """What the closed loop decided in an episode (wall times and token counts left out): status,
    reason, steps, demonstration steps, privileged steps, fallback boundaries, every decision's
    prompt hash, plan and subgoal, and the completed steps."""
    return (rec["status"], rec.get("reason"), rec["steps"], rec.get("demo_steps"), rec.get("privileged_steps"),
            rec.get("fallback_boundaries"),
            tuple((d.get("prompt_sha"), json.dumps(d.get("plan"), sort_keys=True), d.get("subgoal"))
                  for d in rec.get("decisions", [])),
            tuple((c.get("subgoal"), c.get("obj"), c.get("t")) for c in rec.get("completed", [])))


def compare(a: Mapping[Tuple, Mapping], b: Mapping[Tuple, Mapping]) -> Dict[str, Any]:
    common = sorted(a.keys() & b.keys())
    tasks: Dict[str, Dict[str, Any]] = {}
    for k in common:
        t = tasks.setdefault(k[0], {"common": 0, "differ": 0, "status_changed": 0, "success_a": 0, "success_b": 0})
        ra, rb = a[k], b[k]
        t["common"] += 1
        t["differ"] += outcome(ra) != outcome(rb)
        t["status_changed"] += ra["status"] != rb["status"]
        t["success_a"] += ra["status"] == "success"
        t["success_b"] += rb["status"] == "success"
    for t in tasks.values():
        n = t["common"]
        t["success_rate_a"], t["success_rate_b"] = round(t.pop("success_a") / n, 4), round(t.pop("success_b") / n, 4)
    n = len(common)
    return {"common": n, "only_a": len(a.keys() - b.keys()), "only_b": len(b.keys() - a.keys()),
            "differ": sum(t["differ"] for t in tasks.values()),
            "status_changed": sum(t["status_changed"] for t in tasks.values()),
            "identical": n > 0 and all(t["differ"] == 0 for t in tasks.values()), "tasks": tasks}


def main(argv: List[str] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.bench compare",
                                 description="per-episode differences between two sweeps")
    ap.add_argument("a", help="sweep output directory or episodes .jsonl")
    ap.add_argument("b", help="sweep output directory or episodes .jsonl")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        res = compare(load(args.a), load(args.b))
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    res.update(bench="compare", a=args.a, b=args.b)
    print(f"{res['common']} episodes in both ({res['only_a']} only in A, {res['only_b']} only in B): "
          f"{res['differ']} differ, {res['status_changed']} changed status")
    for name, t in sorted(res["tasks"].items()):
        print(f"  {name:<18} {t['common']:>5} common  {t['differ']:>5} differ  {t['status_changed']:>4} status  "
              f"success {100 * t['success_rate_a']:5.1f} vs {100 * t['success_rate_b']:5.1f}")
    if args.json:
        print(json.dumps(res))
    return 0
