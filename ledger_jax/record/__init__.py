"""Demonstration datasets: ``python -m ledger_jax.record`` (see docs/DATASETS.md).

Episodes of any tasks and seeds of the train or val split run with oracle subgoals and the
scripted executor (``policies.rollout.Runner``, one jit(vmap) chunk function per task, demonstration
included); only successful episodes are kept (failures are counted, with their reasons, in
``meta/attempts.jsonl``). Each kept episode is committed whole (``ledger_jax.record.store``) as a
LeRobot v2.1 episode (parquet + one mp4 per camera, re-rendered from the recorded state), a
``states`` episode (the physics state that re-renders its frames, no pixels), or both.

    from ledger_jax.record import Settings, record
    summary = record(Settings(tasks=("VideoUnmask",), split="train", episodes=100, seeds=(0,)), "runs/demos")
"""
from __future__ import annotations

import time
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from ledger_jax import config as C
from ledger_jax.data import schema
from ledger_jax.record.store import Settings, Store

__all__ = ["Settings", "record", "check_settings", "check_not_test"]

DEFAULT_BATCH = {"cpu": 16, "mjx": 1024}
RECORD_SPLITS = ("train", "val")


def check_settings(s: Settings) -> Settings:
    """Resolve task names and check every field (ConfigError naming it); returns the resolved settings."""
    import envs
    from envs.physics import resolve_backend
    from envs.tasks.base import SPLITS
    if s.split == "test":
        raise C.ConfigError("field 'split': the test split is never recorded: test episodes are evaluation data, "
                            "never training data (valid: train, val)")
    if s.split not in RECORD_SPLITS:
        raise C.ConfigError(f"field 'split': unknown split {s.split!r}{C.suggest(s.split, RECORD_SPLITS)} "
                            f"(valid: {', '.join(RECORD_SPLITS)})")
    if s.format not in schema.FORMATS + ("both",):
        valid = schema.FORMATS + ("both",)
        raise C.ConfigError(f"field 'format': unknown format {s.format!r}{C.suggest(s.format, valid)} "
                            f"(valid: {', '.join(valid)})")
    if not 1 <= s.episodes <= SPLITS[s.split]:
        raise C.ConfigError(f"field 'episodes': {s.episodes} per task and seed; the {s.split} split has "
                            f"{SPLITS[s.split]} episode indices (1..{SPLITS[s.split]})")
    if not s.seeds:
        raise C.ConfigError("field 'seeds': needs at least one seed")
    if s.res < 8:
        raise C.ConfigError(f"field 'res': {s.res} px is too small (the datasets are {', '.join(map(str, schema.RESOLUTIONS))})")
    for field in ("chunk",):
        if getattr(s, field) < 1:
            raise C.ConfigError(f"field {field!r}: must be >= 1, got {getattr(s, field)}")
    if s.batch < 0:
        raise C.ConfigError(f"field 'batch': must be >= 1 (or 0 for the backend's default), got {s.batch}")
    try:
        backend = resolve_backend(s.backend)
    except ValueError as e:
        raise C.ConfigError(f"field 'backend': {e}") from None
    tasks = C.resolve_tasks(list(s.tasks), envs.TASKS)
    batch = s.batch or DEFAULT_BATCH[backend]
    out = Settings(tasks=tasks, split=s.split, episodes=s.episodes, seeds=tuple(int(x) for x in s.seeds),
                   res=int(s.res), format=s.format, backend=s.backend, batch=batch, chunk=s.chunk)
    check_not_test(out.tasks, out.split, out.seeds, range(out.episodes))
    return out


def check_not_test(tasks: Sequence[str], split: str, seeds: Sequence[int], indices: Sequence[int]) -> None:
    """Assert that no requested (task, split, seed, index) has the key of a test episode: the test
    episodes of the requested seeds and of every shipped sweep config's seeds."""
    import jax
    import jax.numpy as jnp
    from envs.tasks.base import SPLITS, episode_key
    test_seeds = set(int(x) for x in seeds)
    for name in C.available_configs():
        test_seeds |= set(int(x) for x in C.load_file(name).seeds)
    keys = lambda task, sp, seed, n: np.asarray(jax.vmap(lambda i: episode_key(task, sp, seed, i))(jnp.asarray(n)))
    idx = np.asarray(list(indices), np.int32)
    for task in tasks:
        test = {tuple(k) for seed in sorted(test_seeds) for k in keys(task, "test", seed, np.arange(SPLITS["test"]))}
        for seed in seeds:
            hit = [int(i) for i, k in zip(idx, keys(task, split, int(seed), idx)) if tuple(k) in test]
            if hit:
                raise AssertionError(f"{task} {split} seed {seed} index {hit[0]} has the key of a test episode")


def _batch_episodes(env, split: str, items: List[tuple], B: int):
    """# host: Episode batch of ``items`` [(seed, index)], padded to B with the last item."""
    import jax
    items = items + [items[-1]] * (B - len(items))
    parts, order = [], []
    for seed in sorted(set(s for s, _ in items)):
        rows = [j for j, (s, _) in enumerate(items) if s == seed]
        idx = np.array([items[j][1] for j in rows] + [items[rows[-1]][1]] * (B - len(rows)), np.int32)
        parts.append(jax.tree.map(lambda x, n=len(rows): np.asarray(x)[:n], env.episodes(split, seed, idx)))
        order += rows
    eps = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    inv = np.argsort(np.asarray(order))
    return jax.tree.map(lambda x: x[inv], eps), [s for s, _ in items]


class _Progress:
    """# host: tqdm bar over the pending episodes, kept / failed in its postfix."""

    def __init__(self, total: int, enabled: bool):
        self.kept = self.failed = 0
        self.bar = None
        if enabled and total:
            from tqdm import tqdm
            self.bar = tqdm(total=total, unit="ep", dynamic_ncols=True, smoothing=0.1)

    def update(self, task: str, kept: bool):
        self.kept += kept
        self.failed += not kept
        if self.bar is not None:
            self.bar.set_description(task)
            self.bar.set_postfix_str(f"kept {self.kept} failed {self.failed}")
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def record(settings: Settings, out: str, resume: bool = False, progress: bool = True,
           on_log: Optional[Callable] = None, runner_for: Optional[Callable] = None) -> Dict[str, Any]:
    """# host: record ``settings`` into ``out``; returns a summary (per task kept / failed / reasons,
    frames, frames written per second). ``on_log(log)`` sees every finished episode's log;
    ``runner_for(task)`` replaces the cached ``Runner(env, states=True)`` (e.g. one with
    ``live_poses=True``, whose logs keep every body's pose to check the re-render against)."""
    import envs
    from policies.rollout import cached_runner
    from ledger_jax.data.device import scene_render
    from ledger_jax.record.collect import collect_batch
    from ledger_jax.record.writers import episode_meta, stage_lerobot, stage_states
    s = check_settings(settings)
    store = Store(out, s, resume)
    todo = {t: [(seed, i) for seed in s.seeds for i in range(s.episodes)
                if (t, s.split, seed, i) not in store.done] for t in s.tasks}
    bar = _Progress(sum(map(len, todo.values())), progress)
    summary: Dict[str, Any] = {"tasks": {}, "frames": 0, "device_s": 0.0, "write_s": 0.0}
    t_all = time.time()
    try:
        for task, items in todo.items():
            row = summary["tasks"].setdefault(task, {"attempted": 0, "kept": 0, "failed": 0, "reasons": {}})
            if not items:
                continue
            runner = runner_for(task) if runner_for else cached_runner(task, s.backend, s.chunk, states=True)
            scene = scene_render(task, s.res)
            scene_info = {"bodies": scene.bodies.tolist(), "nbody": scene.nbody, "ngeom": scene.ngeom}
            for a in range(0, len(items), s.batch):
                part = items[a:a + s.batch]
                eps, seeds = _batch_episodes(runner.env, s.split, part, s.batch)
                t0 = time.time()
                logs, steps = collect_batch(runner, eps, s.split, seeds, keep=len(part))
                t1 = time.time()
                summary["device_s"] += t1 - t0
                for log in logs:
                    row["attempted"] += 1
                    if on_log is not None:
                        on_log(log)
                    if log.status != "success":
                        row["failed"] += 1
                        row["reasons"][log.reason] = row["reasons"].get(log.reason, 0) + 1
                        store.attempt(dict(task=log.task, split=log.split, seed=log.seed, index=log.index),
                                      log.status, log.reason)
                    else:
                        k = int(store.info["total_episodes"])
                        staged, stats = {}, None
                        if "states" in s.formats:
                            staged.update(stage_states(store, k, log))
                        if "lerobot" in s.formats:
                            files, stats = stage_lerobot(store, k, log, scene)
                            staged.update(files)
                        store.commit(episode_meta(log, k), staged, stats, scene_info)
                        row["kept"] += 1
                        summary["frames"] += log.length
                    bar.update(task, log.status == "success")
                summary["write_s"] += time.time() - t1
    finally:
        bar.close()
    summary["wall_s"] = time.time() - t_all
    summary["episodes"] = len(store.episodes)
    summary["frames_per_s"] = summary["frames"] / summary["wall_s"] if summary["wall_s"] else 0.0
    return summary


def summary_table(summary: Dict[str, Any]) -> str:
    """# host: the summary as a Markdown table (one row per task)."""
    lines = ["| task | attempted | kept | failed | failure reasons |", "|---|---:|---:|---:|---|"]
    for task, r in summary["tasks"].items():
        why = ", ".join(f"{k} {v}" for k, v in sorted(r["reasons"].items())) or "-"
        lines.append(f"| {task} | {r['attempted']} | {r['kept']} | {r['failed']} | {why} |")
    return "\n".join(lines)
