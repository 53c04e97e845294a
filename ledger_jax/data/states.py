"""The ``states`` format: per episode one ``.npz`` of the arrays ``schema.STATE_ARRAYS`` (host code).

No pixels: the poses of the bodies the renderer reads, the colour palette, the robot state, the
action, the subgoal (template id, slot values, ``<y, x>``) and flags per frame. ``images`` and
``device_source`` re-render frames with the engine's renderer (``ledger_jax.data.device``).
"""
from __future__ import annotations

import os
from typing import Dict, List

import numpy as np

from ledger_jax.data import schema
from ledger_jax.data.dataset import Dataset, DatasetError


def read_states(path: str) -> Dict[str, np.ndarray]:  # host
    """One episode's arrays, checked against ``schema.STATE_ARRAYS`` (DatasetError naming the array)."""
    if not os.path.exists(path):
        raise DatasetError(f"{path}: missing states file")
    try:
        with np.load(path) as z:
            arrs = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - a corrupt archive becomes a DatasetError naming the file
        raise DatasetError(f"{path}: unreadable states file ({type(e).__name__}: {e})") from None
    T = None
    for name, (dtype, shape) in schema.STATE_ARRAYS.items():
        if name not in arrs:
            raise DatasetError(f"{path}: array {name!r} missing (holds {', '.join(sorted(arrs))})")
        a = arrs[name]
        if a.dtype != np.dtype(dtype) or a.ndim != len(shape):
            raise DatasetError(f"{path}: array {name!r} is {a.dtype}{list(a.shape)}, declared {dtype} {list(shape)}")
        if shape[0] == "T":
            T = len(a) if T is None else T
            if len(a) != T:
                raise DatasetError(f"{path}: array {name!r} has {len(a)} frames, the others {T}")
    return arrs


class StatesDataset(Dataset):
    format = "states"

    render_batch = 64          # frames per compiled re-render (the recorder's batch: one program)

    def arrays(self, e: int) -> Dict[str, np.ndarray]:
        arrs = read_states(os.path.join(self.root, schema.states_path(e)))
        ep = self.episodes[e]
        if len(arrs["state"]) != ep["length"]:
            raise DatasetError(f"{schema.states_path(e)}: {len(arrs['state'])} frames, meta/episodes.jsonl says "
                               f"{ep['length']}")
        return arrs

    def _load(self, e):
        a = self.arrays(e)
        return dict(state=a["state"], action=a["action"], is_demo=a["is_demo"],
                    subgoal=schema.subgoal_texts(a["sub_tid"], a["sub_slots"], a["sub_yx"]), arrays=a)

    def scene(self, task: str):
        from ledger_jax.data.device import scene_render
        sr = scene_render(task, self.res)
        declared = self.info.get("scenes", {}).get(task)
        if declared is not None and list(declared["bodies"]) != sr.bodies.tolist():
            raise DatasetError(f"{os.path.join(self.root, schema.INFO_PATH)}: scene of {task!r} keeps bodies "
                               f"{declared['bodies']}, this engine's renderer reads {sr.bodies.tolist()} "
                               f"(recorded with another scene version)")
        return sr

    def images(self, samples, memory_index):
        """# host: re-rendered front/wrist at each sample and the front frames of its memory (read
        from the dataset's frame cache when one is complete: ``ledger_jax.data.cache``)."""
        if not hasattr(self, "_frame_cache"):
            from ledger_jax.data.cache import open_cache
            self._frame_cache = open_cache(self)
        if self._frame_cache is not None:
            return self._frame_cache.images(samples, memory_index)
        samples = np.asarray(samples, np.int64).reshape(-1, 2)
        memory_index = np.asarray(memory_index, np.int64).reshape(len(samples), -1)
        B, M, R = len(samples), memory_index.shape[1], self.res
        out = dict(front=np.zeros((B, R, R, 3), np.uint8), wrist=np.zeros((B, R, R, 3), np.uint8),
                   memory=np.zeros((B, M, R, R, 3), np.uint8))
        for i, (e, t) in enumerate(samples):
            a = self.frames(e)["arrays"]
            sc = self.scene(self.episodes[int(e)]["task"])
            at = np.concatenate([[t], memory_index[i]])
            pics = sc.render_episode(a["xpos"][at], a["xquat"][at], a["rgba_palette"][a["rgba_index"][at]],
                                     batch=self.render_batch)
            out["front"][i], out["wrist"][i], out["memory"][i] = pics["front"][0], pics["wrist"][0], pics["front"][1:]
        return out

    def device_source(self):
        """# host: every episode's render state on the device (``DeviceFrames``)."""
        import jax.numpy as jnp
        from ledger_jax.data.device import DeviceFrames
        tasks = self.tasks
        ep_local = np.zeros(len(self.episodes), np.int32)
        tables, scenes, sample_counts = [], [], []
        for task in tasks:
            eps = [ep for ep in self.episodes if ep["task"] == task]
            parts: Dict[str, List[np.ndarray]] = {k: [] for k in ("xpos", "xquat", "rgba_index", "palette")}
            starts, n_rows, n_pal = [], 0, 0
            for j, ep in enumerate(eps):
                a = self.arrays(ep["episode_index"])
                ep_local[ep["episode_index"]] = j
                starts.append(n_rows)
                n_rows += len(a["xpos"])
                parts["xpos"].append(a["xpos"])
                parts["xquat"].append(a["xquat"])
                parts["rgba_index"].append(a["rgba_index"] + n_pal)
                parts["palette"].append(a["rgba_palette"])
                n_pal += len(a["rgba_palette"])
            tables.append({k: jnp.asarray(np.concatenate(v)) for k, v in parts.items()} |
                          {"ep_start": jnp.asarray(np.asarray(starts, np.int32))})
            scenes.append(self.scene(task))
            sample_counts.append(sum(ep["length"] - ep["demo_length"] for ep in eps))
        return DeviceFrames(scenes, {"ep_local": jnp.asarray(ep_local), "tasks": tuple(tables)}, sample_counts)
