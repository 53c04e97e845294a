"""``open_dataset(path)``: one reader interface over both formats (host code).

    ds = open_dataset("runs/demos")        # format detected from meta/info.json
    stats = ds.norm_stats()                 # state / actions mean, std, q01, q99 (cached)
    samples = ds.samples()                  # int32[N, 2] (episode_index, frame_index), rollout frames
    fields = ds.host_fields(samples[:64])   # state, actions [B, 20, 8], memory_index [B, 32], strings
    pics = ds.images(samples[:64], fields["memory_index"])   # front, wrist, memory (host path)

Only committed episodes are read: ``meta/info.json`` is rewritten last when an episode is
committed, so its ``total_episodes`` names the first episodes of ``meta/episodes.jsonl`` that are
whole; anything past them (an interrupted commit) is ignored.
"""
from __future__ import annotations

import json
import os
from collections import OrderedDict
from typing import Any, Dict, Iterator, List, Optional, Sequence

import numpy as np

from ledger_jax.data import schema


class DatasetError(ValueError):
    """A dataset folder or file is missing, corrupt, or does not match its declared features."""


def read_json(root: str, rel: str) -> Any:  # host
    path = os.path.join(root, rel)
    if not os.path.exists(path):
        raise DatasetError(f"{path}: missing (not a dataset written by ledger_jax.record?)")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None


def read_jsonl(root: str, rel: str) -> List[Dict[str, Any]]:  # host
    """Every whole line; a torn last line (a write cut off) is skipped."""
    path = os.path.join(root, rel)
    if not os.path.exists(path):
        return []
    out = []
    with open(path, encoding="utf-8") as f:
        lines = f.read().split("\n")
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if i < len(lines) - 1 and any(x.strip() for x in lines[i + 1:]):
                raise DatasetError(f"{path}: line {i + 1} is not valid JSON") from None
    return out


def committed_episodes(root: str, info: Dict[str, Any]) -> List[Dict[str, Any]]:  # host
    n = int(info.get("total_episodes", 0))
    eps = sorted((e for e in read_jsonl(root, schema.EPISODES_PATH) if int(e["episode_index"]) < n),
                 key=lambda e: int(e["episode_index"]))
    if [int(e["episode_index"]) for e in eps] != list(range(n)):
        raise DatasetError(f"{os.path.join(root, schema.EPISODES_PATH)}: info.json declares {n} episodes, the file "
                           f"holds episode indices {[int(e['episode_index']) for e in eps][:10]}...")
    return eps


class Dataset:
    """What both formats share (``ds.format`` says which one this is)."""

    format = ""

    def __init__(self, root: str, info: Dict[str, Any]):
        self.root = root
        self.info = info
        self.episodes = committed_episodes(root, info)
        self.res = int(info["res"])
        self._cache: "OrderedDict[int, Dict[str, Any]]" = OrderedDict()

    # ---- per-episode frames (format-specific)
    def _load(self, e: int) -> Dict[str, Any]:
        """state f32[T, 8], action f32[T, 8], subgoal list[str], is_demo bool[T] of episode ``e``."""
        raise NotImplementedError

    def frames(self, e: int) -> Dict[str, Any]:
        if not 0 <= int(e) < len(self.episodes):
            raise DatasetError(f"episode_index {e}: the dataset has episodes 0..{len(self.episodes) - 1}")
        e = int(e)
        if e not in self._cache:
            self._cache[e] = self._load(e)
            if len(self._cache) > 256:
                self._cache.popitem(last=False)
        self._cache.move_to_end(e)
        return self._cache[e]

    # ---- samples and fields
    def samples(self) -> np.ndarray:
        """int32[N, 2] (episode_index, frame_index) of every rollout frame (not the demonstration's)."""
        rows = [np.stack([np.full(ep["length"] - ep["demo_length"], ep["episode_index"]),
                          np.arange(ep["demo_length"], ep["length"])], -1) for ep in self.episodes]
        return np.concatenate(rows).astype(np.int32) if rows else np.zeros((0, 2), np.int32)

    def host_fields(self, samples) -> Dict[str, Any]:
        samples = np.asarray(samples, np.int64).reshape(-1, 2)
        B = len(samples)
        out = dict(state=np.zeros((B, 8), np.float32), actions=np.zeros((B, schema.ACTION_HORIZON, 8), np.float32),
                   action_is_pad=np.zeros((B, schema.ACTION_HORIZON), bool),
                   memory_index=schema.memory_index(samples[:, 1]), instruction=[], subgoal=[], task=[], suite=[])
        for i, (e, t) in enumerate(samples):
            f, ep = self.frames(e), self.episodes[int(e)]
            if not 0 <= t < ep["length"]:
                raise DatasetError(f"frame_index {t}: episode {e} has frames 0..{ep['length'] - 1}")
            out["state"][i] = f["state"][t]
            a, pad = schema.action_chunk(f["action"], [t])
            out["actions"][i], out["action_is_pad"][i] = a[0], pad[0]
            out["instruction"].append(ep["instruction"])
            out["subgoal"].append(f["subgoal"][t])
            out["task"].append(ep["task"])
            out["suite"].append(ep["suite"])
        return out

    def images(self, samples, memory_index) -> Dict[str, np.ndarray]:
        raise NotImplementedError

    def device_source(self):
        return None

    def stratified_sampler(self, batch: int, seed: int = 0) -> Iterator[np.ndarray]:
        """Endless batches of samples [batch, 2], drawn uniformly with replacement within each task,
        ``counts(batch)`` rows per task (in ``tasks`` order): the layout ``DeviceFrames.render`` needs."""
        from ledger_jax.data.device import batch_counts
        samples = self.samples()
        task_of = np.array([self.episodes[e]["task"] for e in samples[:, 0]])
        groups = [samples[task_of == t] for t in self.tasks]
        counts = batch_counts(batch, [len(g) for g in groups])
        rng = np.random.default_rng(seed)
        while True:
            yield np.concatenate([g[rng.integers(0, len(g), n)] for g, n in zip(groups, counts)]).astype(np.int32)

    @property
    def tasks(self) -> List[str]:
        """Task names in the order of their first episode."""
        return list(dict.fromkeys(ep["task"] for ep in self.episodes))

    # ---- normalisation statistics
    def norm_stats(self) -> Dict[str, Dict[str, List[float]]]:
        """mean, std, q01, q99 per dim of the state and the actions over every frame (openpi's keys),
        cached in ``meta/norm_stats.json`` for this number of frames."""
        from ledger_jax.data.stats import norm_stats
        return norm_stats(self)


def open_dataset(path: str, format: Optional[str] = None) -> Dataset:  # host
    """Open a dataset written by ``python -m ledger_jax.record``. A folder holding both formats opens
    as ``states`` unless ``format="lerobot"``."""
    if not os.path.isdir(path):
        raise DatasetError(f"{path}: no such dataset folder")
    info = read_json(path, schema.INFO_PATH)
    formats = info.get("formats")
    if not formats:
        raise DatasetError(f"{os.path.join(path, schema.INFO_PATH)}: no 'formats' field (not written by "
                           f"ledger_jax.record)")
    if format is None:
        format = "states" if "states" in formats else formats[0]
    if format not in formats:
        raise DatasetError(f"format {format!r}: {path} holds {', '.join(formats)}")
    if format == "states":
        from ledger_jax.data.states import StatesDataset
        return StatesDataset(path, info)
    from ledger_jax.data.lerobot import LeRobotDataset
    return LeRobotDataset(path, info)
