"""``python -m ledger_jax.record --workers N``: N recorder processes at once, merged into one dataset (host code).

One recorder process steps one task at a time, so a many-core host (or one GPU shared by several
processes) records faster with several of them: their compiles run at once and each keeps its own
cores busy. The tasks are dealt out longest first (``ledger_jax.workers.MEASURED_S_PER_EPISODE``),
in turn, to N child processes ``python -m ledger_jax.record --tasks <share> --out OUT/.parts/part-K``;
when all have ended, their committed episodes are merged into OUT (``ledger_jax.data.merge``, hard
links) and OUT is a ``states`` dataset like any other. The parts stay in ``OUT/.parts`` (readers
never look there): ``--resume`` continues each part and merges again, so an interrupted run loses
no committed episode. Only the ``states`` format is recorded this way (merging renumbers episodes,
which LeRobot's parquet rows carry).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from typing import Any, Dict, List, Sequence

from ledger_jax import config as C
from ledger_jax.data import schema
from ledger_jax.record.store import SAME_ON_RESUME, Settings

PARTS_DIR = ".parts"
INTERRUPT_GRACE_S = 10.0          # a child's own SIGINT handling before the parent forwards one
PLAN_PATH = os.path.join(PARTS_DIR, "plan.json")


def deal_tasks(tasks: Sequence[str], workers: int) -> List[List[str]]:
    """Tasks longest first, dealt in turn to ``min(workers, len(tasks))`` groups."""
    from ledger_jax.workers import MEASURED_S_PER_EPISODE as M
    order = sorted(tasks, key=lambda t: -M.get(t, 0.0))
    n = max(1, min(int(workers), len(order)))
    return [order[k::n] for k in range(n)]


def _child_argv(s: Settings, tasks: Sequence[str], out: str, resume: bool) -> List[str]:
    argv = [sys.executable, "-m", "ledger_jax.record", "--tasks", ",".join(tasks), "--split", s.split,
            "--episodes", str(s.episodes), "--seeds", ",".join(str(x) for x in s.seeds), "--backend", s.backend,
            "--format", "states", "--res", str(s.res), "--batch", str(s.batch), "--chunk", str(s.chunk),
            "--out", out, "--no-progress"]
    return argv + (["--resume"] if resume else [])


def _clear_merged(out: str) -> None:
    """Remove the merged dataset in ``out`` (meta/, states/), never the parts."""
    for name in ("states", "meta"):
        p = os.path.join(out, name)
        if os.path.isdir(p):
            shutil.rmtree(p)


def record_parallel(settings: Settings, out: str, workers: int, resume: bool = False,
                    log=print) -> Dict[str, Any]:
    """# host: record ``settings`` in ``workers`` child processes and merge them into ``out``.
    Returns a summary shaped like ``record``'s (per-task counts over the merged dataset's attempts)."""
    from ledger_jax.data.dataset import read_json, read_jsonl
    from ledger_jax.data.merge import merge
    from ledger_jax.record import check_settings
    s = check_settings(settings)
    if s.formats != ("states",):
        raise C.ConfigError(f"field 'workers': {workers} recorder processes write the 'states' format only (their "
                            f"parts are merged, and LeRobot parquet rows carry their episode indices); got "
                            f"format {s.format!r}")
    plan_path = os.path.join(out, PLAN_PATH)
    if os.path.exists(plan_path):
        held = read_json(out, PLAN_PATH)
        if not resume:
            raise C.ConfigError(f"field 'out': {out} already holds a parallel recording ({PLAN_PATH}); pass --resume "
                                f"to continue it with the same settings, or choose another --out")
        for field in SAME_ON_RESUME:
            if held["settings"].get(field) != s.as_dict()[field]:
                raise C.ConfigError(f"field {field!r}: {out} was recorded with {field}={held['settings'].get(field)!r}, "
                                    f"this run asks for {s.as_dict()[field]!r}; --resume needs the same settings")
        groups = held["groups"]
    else:
        if os.path.isdir(out) and os.listdir(out):
            raise C.ConfigError(f"field 'out': {out} is not empty and holds no parallel recording ({PLAN_PATH}); "
                                f"refusing to write a dataset into it")
        groups = deal_tasks(s.tasks, workers)
        os.makedirs(os.path.join(out, PARTS_DIR), exist_ok=True)
        with open(plan_path, "w", encoding="utf-8") as f:
            json.dump({"settings": s.as_dict(), "groups": groups}, f, indent=1)
    parts = [os.path.join(out, PARTS_DIR, f"part-{k}") for k in range(len(groups))]
    t0 = time.time()
    procs = []
    for k, (group, part) in enumerate(zip(groups, parts)):
        again = os.path.exists(os.path.join(part, schema.RECORD_PATH))
        logf = open(part + ".log", "a", encoding="utf-8")
        procs.append((subprocess.Popen(_child_argv(s, group, part, again), stdout=logf, stderr=subprocess.STDOUT),
                      logf, group, part))
        log(f"[record] process {k}: {', '.join(group)} -> {part} ({'resumed' if again else 'new'})")
    interrupted = False
    try:
        for p, *_ in procs:
            p.wait()
    except KeyboardInterrupt:
        # A Ctrl-C (or `timeout --signal=INT`) reaches the whole process group: the children stop on
        # their own, keeping their committed episodes; those that did not get it are sent SIGINT.
        interrupted = True
        deadline = time.time() + INTERRUPT_GRACE_S
        for p, *_ in procs:
            try:
                p.wait(timeout=max(0.0, deadline - time.time()))
            except subprocess.TimeoutExpired:
                pass
        for p, *_ in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p, *_ in procs:
            p.wait()
    failed = []
    for p, logf, group, part in procs:
        logf.close()
        if p.returncode not in (0, 130):
            failed.append(f"process for {', '.join(group)} exited {p.returncode} (log: {part}.log)")
    have = [d for d in parts if os.path.exists(os.path.join(d, schema.INFO_PATH))
            and read_json(d, schema.INFO_PATH)["total_episodes"] > 0]
    _clear_merged(out)
    info = merge(out, have, keep=(PARTS_DIR,)) if have else None
    summary: Dict[str, Any] = {"tasks": {}, "episodes": info["total_episodes"] if info else 0,
                               "frames": info["total_frames"] if info else 0, "wall_s": time.time() - t0,
                               "processes": len(groups), "failed": failed, "interrupted": interrupted}
    for task in s.tasks:
        summary["tasks"][task] = {"attempted": 0, "kept": 0, "failed": 0, "reasons": {}}
    for part in parts:
        for a in read_jsonl(part, schema.ATTEMPTS_PATH):
            row = summary["tasks"].setdefault(a["task"], {"attempted": 0, "kept": 0, "failed": 0, "reasons": {}})
            row["attempted"] += 1
            if a["status"] == "success":
                row["kept"] += 1
            else:
                row["failed"] += 1
                row["reasons"][a["reason"]] = row["reasons"].get(a["reason"], 0) + 1
    return summary
