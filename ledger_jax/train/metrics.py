"""Training outputs (host code): ``metrics.jsonl``, ``loss.png``, the matmul ceiling for MFU.

``metrics.jsonl`` holds one JSON object per logged step: ``step`` (optimizer steps done), ``loss``,
``grad_norm``, ``lr``, ``samples_per_s`` and ``mfu`` (over the steps since the previous line),
``data_wait_s`` (host seconds the loop waited for batches per step), ``wall_s`` (since the run
started) and, on an evaluation step, ``eval`` (success rate per task). Every line is flushed and
fsynced; a resumed run first drops the lines past the checkpoint it restarts from.
"""
from __future__ import annotations

import json
import os
from typing import Any, Dict, List

import numpy as np


def matmul_rate() -> Dict[str, Any]:
    """The device's measured matmul ceiling (TFLOP/s): an 8192^3 bf16 product on an accelerator,
    a 1024^3 float32 one on a CPU (its bf16 matmuls are emulated)."""
    import jax
    import jax.numpy as jnp

    from ledger_jax.bench.policy import matmul_peak
    cpu = jax.devices()[0].platform == "cpu"
    n, dtype = (1024, jnp.float32) if cpu else (8192, jnp.bfloat16)
    return {"tflops": matmul_peak(jax, jnp, n, reps=5 if cpu else 10, dtype=dtype), "n": n,
            "dtype": jnp.dtype(dtype).name, "device": jax.devices()[0].device_kind}


class MetricsLog:
    """Append-only ``metrics.jsonl`` writer (process 0)."""

    def __init__(self, path: str, resume_step: int = 0):
        self.path = path
        if os.path.exists(path):
            keep = [r for r in read(path) if r.get("step", 0) <= resume_step] if resume_step else []
            with open(path, "w") as f:
                f.write("".join(json.dumps(r) + "\n" for r in keep))
        self._f = open(path, "a")

    def write(self, rec: Dict[str, Any]) -> None:
        self._f.write(json.dumps(rec) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


def read(path: str) -> List[Dict[str, Any]]:
    out = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a line cut by a crash
    return out


def plot(metrics_path: str, out_png: str) -> None:  # host
    """Loss (log scale) and learning rate against step; evaluation success per task beside them."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = read(metrics_path) if os.path.exists(metrics_path) else []
    if not recs:
        return
    steps = np.array([r["step"] for r in recs])
    loss = np.array([r["loss"] for r in recs], np.float64)
    evals = [(r["step"], r["eval"]) for r in recs if r.get("eval")]
    fig, axes = plt.subplots(1, 2 if evals else 1, figsize=(11 if evals else 6, 3.6), squeeze=False)
    ax = axes[0, 0]
    ax.plot(steps, loss, lw=0.8, color="tab:blue")
    if len(loss) >= 20:
        k = max(len(loss) // 20, 2)
        ax.plot(steps[k - 1:], np.convolve(loss, np.ones(k) / k, "valid"), color="tab:blue", lw=2, label=f"mean of {k}")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("flow-matching loss")
    ax2 = ax.twinx()
    ax2.plot(steps, [r.get("lr", np.nan) for r in recs], color="tab:gray", lw=0.8, ls="--")
    ax2.set_ylabel("learning rate", color="tab:gray")
    if evals:
        ax = axes[0, 1]
        for task in sorted({t for _, e in evals for t in e}):
            pts = [(s, e[task]) for s, e in evals if task in e]
            ax.plot([p[0] for p in pts], [100 * p[1] for p in pts], marker="o", label=task)
        ax.set_xlabel("step")
        ax.set_ylabel("success (%)")
        ax.set_ylim(-5, 105)
        ax.legend(fontsize=7)
        ax.set_title("evaluation sweep")
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
