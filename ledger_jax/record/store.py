"""The dataset folder the recorder writes: settings check, resume, whole-episode commits (host code).

An episode is committed whole or not at all. Its files are written under ``.staging/`` first
(outside ``data/``, ``videos/`` and ``states/``, where readers never look); the commit then
writes a journal (``meta/commit.json``: the episode, its files, the task count before it), moves
the files into place, appends its lines to ``meta/tasks.jsonl`` (a new instruction),
``meta/episodes_stats.jsonl`` and ``meta/episodes.jsonl``, and rewrites ``meta/info.json`` (its
``total_episodes`` is what readers trust), appends the attempt and removes the journal. A crash
anywhere leaves a readable dataset: readers see ``total_episodes`` episodes; ``--resume`` rolls a
journal's episode back (files and lines) and runs it again.

``meta/attempts.jsonl`` holds every finished attempt, kept or failed, keyed like the sweep's
episodes: (task, split, seed, index). ``--resume`` runs only keys without an attempt.
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
from typing import Any, Dict, List, Optional, Set, Tuple

from ledger_jax.config import ConfigError
from ledger_jax.data import schema
from ledger_jax.data.dataset import committed_episodes, read_json, read_jsonl
from ledger_jax.results import append_episode, atomic_write

# settings a resumed recording must repeat (the backend, batch and chunk may change)
SAME_ON_RESUME = ("tasks", "split", "seeds", "episodes", "res", "format")


@dataclasses.dataclass(frozen=True)
class Settings:
    tasks: Tuple[str, ...]
    split: str
    episodes: int
    seeds: Tuple[int, ...]
    res: int = 256
    format: str = "both"
    backend: str = "auto"
    batch: int = 0              # 0: by backend (see record.default_batch)
    chunk: int = 100

    @property
    def formats(self) -> Tuple[str, ...]:
        return schema.FORMATS if self.format == "both" else (self.format,)

    def as_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["tasks"], d["seeds"] = list(self.tasks), list(self.seeds)
        return d


def attempt_key(rec) -> Tuple[str, str, int, int]:
    return (rec["task"], rec["split"], int(rec["seed"]), int(rec["index"]))


class Store:
    """An output folder opened for recording (``resume`` continues one with the same settings)."""

    def __init__(self, out: str, settings: Settings, resume: bool):
        self.out, self.settings = out, settings
        rec_path = os.path.join(out, schema.RECORD_PATH)
        if os.path.exists(rec_path):
            if not resume:
                raise ConfigError(f"field 'out': {out} already holds a dataset (meta/record.json); pass --resume to "
                                  f"continue it with the same settings, or choose another --out")
            held = read_json(out, schema.RECORD_PATH)["settings"]
            for field in SAME_ON_RESUME:
                if held.get(field) != settings.as_dict()[field]:
                    raise ConfigError(f"field {field!r}: {out} was recorded with {field}={held.get(field)!r}, this "
                                      f"run asks for {settings.as_dict()[field]!r}; --resume needs the same settings")
            self.recover()
        elif os.path.isdir(out) and os.listdir(out):
            raise ConfigError(f"field 'out': {out} is not empty and holds no ledger_jax dataset (no meta/record.json); "
                              f"refusing to write a dataset into it")
        else:
            os.makedirs(os.path.join(out, "meta"), exist_ok=True)
            atomic_write(rec_path, json.dumps({"settings": settings.as_dict()}, indent=1))
            self.info = self._new_info()
            atomic_write(os.path.join(out, schema.INFO_PATH), json.dumps(self.info, indent=1))
        self.info = read_json(out, schema.INFO_PATH)
        self.episodes = committed_episodes(out, self.info)
        self.tasks = [t["task"] for t in sorted(read_jsonl(out, schema.TASKS_PATH), key=lambda t: t["task_index"])]
        self.done: Set[Tuple] = {attempt_key(r) for r in read_jsonl(out, schema.ATTEMPTS_PATH)}
        self.done |= {attempt_key(e) for e in self.episodes}
        shutil.rmtree(self.staging_root, ignore_errors=True)

    @property
    def staging_root(self) -> str:
        return os.path.join(self.out, schema.STAGING_DIR)

    def staging(self, name: str) -> str:
        d = os.path.join(self.staging_root, name)
        os.makedirs(d, exist_ok=True)
        return d

    def _new_info(self) -> Dict[str, Any]:
        s = self.settings
        info: Dict[str, Any] = {"formats": list(s.formats), "res": s.res, "fps": schema.FPS,
                                "robot_type": schema.ROBOT_TYPE, "split": s.split, "total_episodes": 0,
                                "total_frames": 0, "total_tasks": 0, "total_chunks": 0,
                                "chunks_size": schema.CHUNKS_SIZE, "splits": {}}
        if "lerobot" in s.formats:
            info = {"codebase_version": schema.CODEBASE_VERSION, **info, "total_videos": 0,
                    "data_path": schema.DATA_PATH, "video_path": schema.VIDEO_PATH,
                    "features": schema.lerobot_features(s.res)}
        if "states" in s.formats:
            info.update(states_version=schema.STATES_VERSION, states_path=schema.STATES_PATH,
                        states_features=schema.state_features(), scenes={})
        return info

    # ---- recovery
    def recover(self) -> None:
        """Roll back an interrupted commit and drop meta lines past ``info.json``'s episodes."""
        out = self.out
        info = read_json(out, schema.INFO_PATH)
        n = int(info["total_episodes"])
        journal = os.path.join(out, schema.COMMIT_PATH)
        n_tasks = int(info.get("total_tasks", 0))
        if os.path.exists(journal):
            j = read_json(out, schema.COMMIT_PATH)
            if int(j["episode_index"]) >= n:       # not reached info.json: undo it
                for rel in j["files"]:
                    p = os.path.join(out, rel)
                    if os.path.exists(p):
                        os.unlink(p)
                n_tasks = int(j["tasks_before"])
        for rel, keep in ((schema.EPISODES_PATH, lambda r: int(r["episode_index"]) < n),
                          (schema.EPISODES_STATS_PATH, lambda r: int(r["episode_index"]) < n),
                          (schema.TASKS_PATH, lambda r: int(r["task_index"]) < n_tasks)):
            if os.path.exists(os.path.join(out, rel)):
                rows = [r for r in read_jsonl(out, rel) if keep(r)]
                atomic_write(os.path.join(out, rel), "".join(json.dumps(r) + "\n" for r in rows))
        if os.path.exists(journal):
            os.unlink(journal)

    # ---- commits
    def task_index(self, instruction: str) -> int:
        return self.tasks.index(instruction) if instruction in self.tasks else len(self.tasks)

    def commit(self, meta: Dict[str, Any], staged: Dict[str, str], ep_stats: Optional[Dict[str, Any]],
               scene: Optional[Dict[str, Any]] = None) -> int:
        """Move ``staged`` {final path relative to out: staged file} into place and add the episode
        ``meta`` (its episodes.jsonl line) to the dataset; returns its episode_index."""
        out, info = self.out, self.info
        k = int(info["total_episodes"])
        assert meta["episode_index"] == k
        tasks_before = len(self.tasks)
        atomic_write(os.path.join(out, schema.COMMIT_PATH),
                     json.dumps({"episode_index": k, "files": sorted(staged), "tasks_before": tasks_before}))
        for rel, src in staged.items():
            dst = os.path.join(out, rel)
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            os.replace(src, dst)
        instruction = meta["tasks"][0]
        if instruction not in self.tasks:
            append_episode(os.path.join(out, schema.TASKS_PATH), {"task_index": len(self.tasks), "task": instruction})
            self.tasks.append(instruction)
        if ep_stats is not None:
            append_episode(os.path.join(out, schema.EPISODES_STATS_PATH), {"episode_index": k, "stats": ep_stats})
        append_episode(os.path.join(out, schema.EPISODES_PATH), meta)
        info["total_episodes"] = k + 1
        info["total_frames"] = int(info["total_frames"]) + int(meta["length"])
        info["total_tasks"] = len(self.tasks)
        info["total_chunks"] = schema.episode_chunk(k) + 1
        info["splits"] = {self.settings.split: f"0:{k + 1}"}
        if "total_videos" in info:
            info["total_videos"] = (k + 1) * len(schema.CAMERAS)
        if scene is not None and "scenes" in info:
            info["scenes"][meta["task"]] = scene
        atomic_write(os.path.join(out, schema.INFO_PATH), json.dumps(info, indent=1))
        self.attempt(meta, "success", "success", k)
        os.unlink(os.path.join(out, schema.COMMIT_PATH))
        self.episodes.append(meta)
        return k

    def attempt(self, key_rec: Dict[str, Any], status: str, reason: str, episode_index: Optional[int] = None) -> None:
        rec = {k: key_rec[k] for k in ("task", "split", "seed", "index")}
        rec.update(status=status, reason=reason, episode_index=episode_index)
        append_episode(os.path.join(self.out, schema.ATTEMPTS_PATH), rec)
        self.done.add(attempt_key(rec))

    def attempts(self) -> List[Dict[str, Any]]:
        return read_jsonl(self.out, schema.ATTEMPTS_PATH)
