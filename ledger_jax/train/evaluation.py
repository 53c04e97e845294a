"""The evaluation hook (host code): a short sweep with the weights of a saved checkpoint.

It runs the engine's public entry, ``python -m ledger_jax.sweep --policy pi05 --checkpoint
<step dir>`` (the ledger planner, CPU or GPU physics as the sweep picks), in a child process, so
the sweep's compiled programs and signal handling stay apart from training; its output goes to
``RUN/eval/<step>/`` and the success rate per task comes back from its ``results.json``. On a GPU
the child shares the device: training leaves room when ``XLA_PYTHON_CLIENT_PREALLOCATE=false``
(what ``ledger_jax/bench/gpu_train.sh`` sets).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Callable, Dict, List, Optional

from ledger_jax.train.config import TrainConfig


def sweep_command(tcfg: TrainConfig, step_dir: str, out: str) -> List[str]:
    return [sys.executable, "-m", "ledger_jax.sweep", "--policy", "pi05", "--checkpoint", step_dir,
            "--tasks", tcfg.eval_tasks, "--episodes", str(tcfg.eval_episodes), "--batch", str(tcfg.eval_batch),
            "--out", out, "--no-progress"]


def success_by_task(results_path: str) -> Dict[str, float]:
    with open(results_path) as f:
        res = json.load(f)
    return {t: float(r["success_rate"]) for t, r in res["tasks"].items()}


def run_sweep(cmd: List[str], log_path: str, timeout_s: Optional[float] = None) -> int:  # host
    with open(log_path, "w") as log:
        return subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, timeout=timeout_s,
                              env=dict(os.environ, PYTHONUNBUFFERED="1")).returncode


def evaluate(tcfg: TrainConfig, run_dir: str, step: int, step_dir: str,
             runner: Callable[[List[str], str], int] = run_sweep) -> Dict[str, object]:
    """``{"eval": {task: success}}`` of the checkpoint at ``step``, or ``{"eval_error": msg}``: a
    failed evaluation is logged, it never stops training."""
    out = os.path.join(run_dir, "eval", str(step))
    os.makedirs(out, exist_ok=True)
    log = os.path.join(out, "sweep.log")
    try:
        rc = runner(sweep_command(tcfg, step_dir, out), log)
    except (OSError, subprocess.SubprocessError) as e:
        return {"eval_error": f"sweep could not run: {e}"}
    results = os.path.join(out, "results.json")
    if rc != 0 or not os.path.exists(results):
        return {"eval_error": f"sweep exited {rc}; see {log}"}
    return {"eval": success_by_task(results)}
