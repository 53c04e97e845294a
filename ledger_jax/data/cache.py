"""A frame cache for the ``states`` format's host path (host code).

``StatesDataset.images`` re-renders every frame it is asked for: per training sample the frame, its
wrist view and 32 memory frames. Where the device path does not pay (the ray caster on a CPU), a
dataset can be rendered once instead: ``build_cache(ds)`` writes every frame of every episode, front
and wrist, at the dataset's resolution, into two uint8 arrays under ``DIR/cache/<res>/`` (``np.memmap``
files, frames in episode order), and ``images`` then gathers from them. The frames are the host
path's own renders (``SceneRender.render_episode``), so a cached batch equals an uncached one bit
for bit. The build is resumable: episodes are rendered in order and ``done.json`` records how many
are written; a cache counts only once it holds every episode of the dataset as it is now.

    python -m ledger_jax.data cache runs/demos          # then train with --images host
"""
from __future__ import annotations

import json
import os
from typing import Dict, Optional

import numpy as np

from ledger_jax.data import schema

CAMERAS = tuple(schema.CAMERAS)


def cache_dir(ds) -> str:
    return os.path.join(ds.root, "cache", str(ds.res))


def _offsets(ds) -> np.ndarray:
    """int64[E + 1]: first frame of each episode in the cache arrays (episode order)."""
    return np.concatenate([[0], np.cumsum([int(ep["length"]) for ep in ds.episodes])]).astype(np.int64)


def _layout(ds) -> Dict:
    """What a cache was built for: a cache of another dataset state is never read."""
    return {"res": int(ds.res), "episodes": len(ds.episodes), "frames": int(_offsets(ds)[-1]),
            "cameras": list(CAMERAS)}


def _arrays(ds, mode: str) -> Dict[str, np.memmap]:
    n, R = int(_offsets(ds)[-1]), int(ds.res)
    return {cam: np.memmap(os.path.join(cache_dir(ds), f"{cam}.u8"), np.uint8, mode, shape=(n, R, R, 3))
            for cam in CAMERAS}


class FrameCache:
    """# host: the rendered frames of a dataset, read by ``StatesDataset.images``."""

    def __init__(self, ds):
        self.offsets = _offsets(ds)
        self.arrays = _arrays(ds, "r")

    def images(self, samples, memory_index) -> Dict[str, np.ndarray]:
        samples = np.asarray(samples, np.int64).reshape(-1, 2)
        memory_index = np.asarray(memory_index, np.int64).reshape(len(samples), -1)
        base = self.offsets[samples[:, 0]]
        return {"front": self.arrays["front"][base + samples[:, 1]],
                "wrist": self.arrays["wrist"][base + samples[:, 1]],
                "memory": self.arrays["front"][base[:, None] + memory_index]}


def open_cache(ds) -> Optional[FrameCache]:
    """# host: the dataset's complete cache, or None (none built, partly built, or built for a
    dataset with other episodes or another resolution)."""
    path = os.path.join(cache_dir(ds), "done.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        done = json.load(f)
    if done.get("layout") != _layout(ds) or done.get("written") != len(ds.episodes):
        return None
    return FrameCache(ds)


def build_cache(ds, progress: bool = True) -> str:
    """# host: render every frame of ``ds`` (front and wrist) into its cache, resuming a partial
    build of the same layout; returns the cache folder."""
    from ledger_jax.data.dataset import DatasetError
    if ds.format != "states":
        raise DatasetError(f"{ds.root}: a frame cache is built from the states format (this dataset is {ds.format})")
    os.makedirs(cache_dir(ds), exist_ok=True)
    path = os.path.join(cache_dir(ds), "done.json")
    layout, written = _layout(ds), 0
    if os.path.exists(path):
        with open(path) as f:
            done = json.load(f)
        if done.get("layout") == layout:
            written = int(done.get("written", 0))
    arrs = _arrays(ds, "r+" if written else "w+")
    off = _offsets(ds)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(ds.episodes), initial=written, desc="frame cache", unit="episode")
    for e in range(written, len(ds.episodes)):
        a = ds.frames(e)["arrays"]
        pics = ds.scene(ds.episodes[e]["task"]).render_episode(
            a["xpos"], a["xquat"], a["rgba_palette"][a["rgba_index"]], batch=ds.render_batch, cameras=CAMERAS)
        for cam in CAMERAS:
            arrs[cam][off[e]:off[e + 1]] = pics[cam]
            arrs[cam].flush()
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump({"layout": layout, "written": e + 1}, f)
        os.replace(tmp, path)      # the count moves only after the episode's frames are on disk
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return cache_dir(ds)

