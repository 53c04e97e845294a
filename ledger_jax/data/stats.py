"""Normalisation statistics of a dataset's state and actions (openpi's keys), cached (host code)."""
from __future__ import annotations

import json
import os
from typing import Dict, List

import numpy as np

from ledger_jax.data import schema


def compute(values: np.ndarray) -> Dict[str, List[float]]:
    """mean, std, q01, q99 per dim of values [N, D] (quantiles: NumPy's linear interpolation)."""
    v = np.asarray(values, np.float64)
    return {"mean": v.mean(0).tolist(), "std": v.std(0).tolist(),
            "q01": np.quantile(v, 0.01, axis=0).tolist(), "q99": np.quantile(v, 0.99, axis=0).tolist()}


def norm_stats(ds) -> Dict[str, Dict[str, List[float]]]:  # host
    """Over every frame of every committed episode; ``meta/norm_stats.json`` keeps them with the frame
    count they were computed over (recomputed when the dataset has grown)."""
    from ledger_jax.results import atomic_write
    path = os.path.join(ds.root, schema.NORM_STATS_PATH)
    total = int(sum(ep["length"] for ep in ds.episodes))
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            cached = json.load(f)
        if cached.get("frames") == total and cached.get("episodes") == len(ds.episodes):
            return cached["norm_stats"]
    state = np.concatenate([ds.frames(e)["state"] for e in range(len(ds.episodes))])
    action = np.concatenate([ds.frames(e)["action"] for e in range(len(ds.episodes))])
    stats = {"state": compute(state), "actions": compute(action)}
    atomic_write(path, json.dumps({"frames": total, "episodes": len(ds.episodes), "norm_stats": stats}, indent=1))
    return stats
