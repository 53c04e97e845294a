"""Stage one recorded episode's files for a commit: states ``.npz``, LeRobot parquet + mp4s (host)."""
from __future__ import annotations

import os
from typing import Any, Dict, Tuple

import numpy as np

from envs.render.video import write_mp4
from ledger_jax.data import schema
from ledger_jax.data.lerobot import arrow_schema
from ledger_jax.record.collect import EpisodeLog

VIDEO_STATS_FRAMES = 100       # frames sampled evenly for an episode's per-channel video stats


def episode_meta(log: EpisodeLog, k: int) -> Dict[str, Any]:
    """The episode's ``meta/episodes.jsonl`` line: LeRobot's keys, then the engine's episode key."""
    return {"episode_index": k, "tasks": [log.instruction], "length": log.length, "task": log.task,
            "suite": log.suite, "split": log.split, "seed": log.seed, "index": log.index,
            "difficulty": log.difficulty, "demo_length": log.demo_length, "instruction": log.instruction,
            "steps": log.steps}


def stage_states(store, k: int, log: EpisodeLog) -> Dict[str, str]:
    path = os.path.join(store.staging(f"{k:06d}"), "states.npz")
    np.savez_compressed(path, **log.arrays)
    return {schema.states_path(k): path}


def _stats(values: np.ndarray) -> Dict[str, list]:
    v = np.asarray(values, np.float64).reshape(len(values), -1)
    return {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
            "std": v.std(0).tolist(), "count": [int(len(v))]}


def _video_stats(frames: np.ndarray) -> Dict[str, list]:
    """Per-channel stats of evenly sampled frames in [0, 1], shaped [3, 1, 1] (LeRobot's layout)."""
    idx = np.round(np.linspace(0, len(frames) - 1, min(len(frames), VIDEO_STATS_FRAMES))).astype(int)
    x = frames[idx].astype(np.float64) / 255.0
    per = lambda f: [[[float(c)]] for c in f(x, axis=(0, 1, 2))]
    return {"min": per(np.min), "max": per(np.max), "mean": per(np.mean), "std": per(np.std), "count": [int(len(idx))]}


def frame_columns(log: EpisodeLog, k: int, first_index: int, task_index: int) -> Dict[str, Any]:
    """Every parquet column of the episode (numpy arrays / lists of str)."""
    a = log.arrays
    T = log.length
    subgoals = schema.subgoal_texts(a["sub_tid"], a["sub_slots"], a["sub_yx"])
    frame = np.arange(T, dtype=np.int64)
    return {"observation.state": a["state"], "action": a["action"], "subgoal": subgoals,
            "prompt": [schema.prompt(log.instruction, s) for s in subgoals], "suite": [log.suite] * T,
            "is_demo": a["is_demo"], "timestamp": (frame / schema.FPS).astype(np.float32), "frame_index": frame,
            "episode_index": np.full(T, k, np.int64), "index": first_index + frame,
            "task_index": np.full(T, task_index, np.int64)}


def stage_lerobot(store, k: int, log: EpisodeLog, scene_render, render_batch: int = 64
                  ) -> Tuple[Dict[str, str], Dict[str, Any]]:
    """Re-render the episode's frames from its states, write its mp4s and parquet file under staging;
    returns ({final path: staged path}, its episodes_stats entry)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    a = log.arrays
    d = store.staging(f"{k:06d}")
    staged, stats = {}, {}
    pics = scene_render.render_episode(a["xpos"], a["xquat"], a["rgba_palette"][a["rgba_index"]], batch=render_batch)
    for cam in schema.CAMERAS:
        path = os.path.join(d, f"{cam}.mp4")
        write_mp4(pics[cam], path, fps=schema.FPS)
        staged[schema.video_path(k, cam)] = path
        stats[schema.video_key(cam)] = _video_stats(pics[cam])
    features = store.info["features"]
    cols = frame_columns(log, k, int(store.info["total_frames"]), store.task_index(log.instruction))
    sch = arrow_schema(features)
    arrays = []
    for f in sch:
        v = cols[f.name]
        if pa.types.is_fixed_size_list(f.type):
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(np.ravel(v), f.type.value_type), f.type.list_size))
        else:
            arrays.append(pa.array(v, f.type))
        if features[f.name]["dtype"] != "string":
            stats[f.name] = _stats(np.asarray(v))
    path = os.path.join(d, "episode.parquet")
    pq.write_table(pa.Table.from_arrays(arrays, schema=sch), path)
    staged[schema.data_path(k)] = path
    return staged, stats
