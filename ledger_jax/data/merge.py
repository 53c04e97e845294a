"""``merge(out, sources)``: several ``states`` datasets become one (host code).

    python -m ledger_jax.data merge runs/demos runs/demos_part0 runs/demos_part1 ...

Recordings of disjoint task groups can run as separate processes (one GPU shared by several
``python -m ledger_jax.record`` processes compiles their tasks at once); merging renumbers their
committed episodes in the order of the sources, copies (hard-links where the file system allows)
their states files, joins ``meta/tasks.jsonl`` by instruction and ``meta/attempts.jsonl`` with the
new episode indices, and writes ``meta/info.json`` last, so an interrupted merge leaves no dataset
that reads as whole. The sources must share the format, resolution, split and states version, and
no (task, split, seed, index) episode key may be in two of them. Only the ``states`` format is
merged (a source holding both formats gives its states): LeRobot parquet files carry their episode
and task indices in every row.
"""
from __future__ import annotations

import json
import os
import shutil
from typing import Any, Dict, List, Sequence

from ledger_jax.data import schema
from ledger_jax.data.dataset import DatasetError, committed_episodes, read_json, read_jsonl
from ledger_jax.record.store import attempt_key
from ledger_jax.results import atomic_write

SAME = ("res", "split", "states_version", "fps", "robot_type")
LEROBOT_ONLY = ("codebase_version", "total_videos", "data_path", "video_path", "features")


def _link_or_copy(src: str, dst: str) -> None:
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def merge(out: str, sources: Sequence[str], keep: Sequence[str] = ()) -> Dict[str, Any]:  # host
    """Write the merged dataset to ``out`` (a new or empty folder, but for the entries named in
    ``keep``); returns its ``info``."""
    if not sources:
        raise DatasetError("merge: no source datasets named")
    if os.path.isdir(out) and set(os.listdir(out)) - set(keep):
        raise DatasetError(f"{out}: not empty; merge writes a new dataset")
    infos = [read_json(s, schema.INFO_PATH) for s in sources]
    for s, info in zip(sources, infos):
        if "states" not in (info.get("formats") or []):
            raise DatasetError(f"{s}: formats {info.get('formats')}; merge joins datasets of the 'states' format only "
                               f"(LeRobot parquet rows carry their episode and task indices)")
        for f in SAME:
            if info.get(f) != infos[0].get(f):
                raise DatasetError(f"{s}: field {f!r} is {info.get(f)!r}, {sources[0]} has {infos[0].get(f)!r}")
    records = [read_json(s, schema.RECORD_PATH)["settings"] for s in sources]
    committed = [committed_episodes(s, info) for s, info in zip(sources, infos)]
    held: Dict[tuple, str] = {}
    for s, eps in zip(sources, committed):
        for ep in eps:
            k = attempt_key(ep)
            if k in held:
                raise DatasetError(f"{s}: episode {k} is also in {held[k]}")
            held[k] = s
    os.makedirs(os.path.join(out, "meta"), exist_ok=True)
    tasks: List[str] = []
    episodes: List[Dict[str, Any]] = []
    attempts: List[Dict[str, Any]] = []
    scenes: Dict[str, Any] = {}
    frames = 0
    for s, info, eps in zip(sources, infos, committed):
        base = len(episodes)
        for ep in eps:
            new = dict(ep, episode_index=base + int(ep["episode_index"]))
            _link_or_copy(os.path.join(s, schema.states_path(ep["episode_index"])),
                          os.path.join(out, schema.states_path(new["episode_index"])))
            if ep["tasks"][0] not in tasks:
                tasks.append(ep["tasks"][0])
            episodes.append(new)
            frames += int(ep["length"])
        n = len(episodes) - base
        for a in read_jsonl(s, schema.ATTEMPTS_PATH):
            if a.get("episode_index") is not None:
                if int(a["episode_index"]) >= n:
                    continue          # an attempt of an episode the source did not commit
                a = dict(a, episode_index=base + int(a["episode_index"]))
            attempts.append(a)
        for task, scene in info.get("scenes", {}).items():
            if task in scenes and scenes[task] != scene:
                raise DatasetError(f"{s}: task {task}'s scene differs from the one in an earlier source")
            scenes[task] = scene
    settings = dict(records[0], format="states")
    settings["tasks"] = list(dict.fromkeys(t for r in records for t in r["tasks"]))
    settings["seeds"] = sorted({int(x) for r in records for x in r["seeds"]})
    settings["episodes"] = max(int(r["episodes"]) for r in records)
    atomic_write(os.path.join(out, schema.RECORD_PATH),
                 json.dumps({"settings": settings, "merged_from": [os.path.abspath(s) for s in sources]}, indent=1))
    atomic_write(os.path.join(out, schema.TASKS_PATH),
                 "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks)))
    atomic_write(os.path.join(out, schema.EPISODES_PATH), "".join(json.dumps(e) + "\n" for e in episodes))
    atomic_write(os.path.join(out, schema.ATTEMPTS_PATH), "".join(json.dumps(a) + "\n" for a in attempts))
    n = len(episodes)
    info = {k: v for k, v in infos[0].items() if k not in LEROBOT_ONLY}
    info = dict(info, formats=["states"], total_episodes=n, total_frames=frames, total_tasks=len(tasks),
                total_chunks=schema.episode_chunk(n - 1) + 1 if n else 0,
                splits={infos[0]["split"]: f"0:{n}"} if n else {}, scenes=scenes)
    atomic_write(os.path.join(out, schema.INFO_PATH), json.dumps(info, indent=1))
    return info
