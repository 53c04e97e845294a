"""Feeding the training step from a dataset (host code).

The dataset is anything with the interface of ``ledger_jax.data.open_dataset`` (the recorder's
``states`` format or a LeRobot dataset; docs/TRAINING.md lists the calls). Every batch is a pure
function of (seed, step): a resumed run sees the batches the uninterrupted run saw.

Per step: the sampler's (episode, frame) rows (``StepSampler``: a new permutation of
``ds.samples()`` each epoch, or the dataset's ``stratified_sampler`` when it has one), the
dataset's host fields, the subgoal dropout (each sample's probability from its task, else its
suite; a dropped subgoal is ``""``, what the planner sends when it defers), quantile-normalised
state and actions (openpi's pi0.5 normalisation, ``NormStats``), the prompt tokens (state
discretised into the prompt) and the images: uint8 arrays from ``ds.images`` (host path) or the
(episode, frame) indices for ``DeviceFrames.render`` inside the step (device path).
"""
from __future__ import annotations

import collections
import concurrent.futures
import time
from typing import Any, Dict, Tuple

import numpy as np

from ledger_jax.train.config import TrainConfig
from ledger_jax.train.step import Batch
from policies.pi05.config import Pi05Config

ROBOT_DIM = 8
CHUNK = 20
NUM_FRAMES = 32


class DatasetMismatch(ValueError):
    """A dataset feature or shape does not match the training config (the message names both)."""


def open_dataset(path: str):  # host
    """``ledger_jax.data.open_dataset`` (the dataset package reads both formats)."""
    try:
        from ledger_jax.data import DatasetError, open_dataset as _open
    except ImportError as e:
        raise DatasetMismatch(f"--data {path}: the dataset reader ledger_jax.data is not available ({e})") from None
    try:
        return _open(path)
    except DatasetError as e:
        raise DatasetMismatch(f"--data: {e}") from None


def _check(name: str, got, want, where: str) -> None:
    if tuple(got) != tuple(want):
        raise DatasetMismatch(f"feature {name!r}: the dataset gives shape {tuple(got)} per sample, the {where} "
                              f"expects {tuple(want)}")


def check_dataset(ds, tcfg: TrainConfig, cfg: Pi05Config, host_images: bool = True) -> None:
    """The dataset's declared features and one sample's arrays (and images, for the host path)
    against what the config trains on."""
    where = f"training config {tcfg.name!r} (model {cfg.name!r})"
    feats = (ds.info or {}).get("features", {})
    for name, want in (("observation.state", (ROBOT_DIM,)), ("action", (ROBOT_DIM,)), ("actions", (ROBOT_DIM,))):
        if name in feats and "shape" in feats[name]:
            _check(name, feats[name]["shape"], want, where)
    if cfg.action_horizon != CHUNK:
        raise DatasetMismatch(f"model {cfg.name!r}: action_horizon {cfg.action_horizon} != the dataset's chunk {CHUNK}")
    samples = np.asarray(ds.samples())
    if samples.ndim != 2 or samples.shape[1] != 2 or len(samples) == 0:
        raise DatasetMismatch(f"ds.samples(): expected a non-empty int [N, 2] of (episode, frame), got {samples.shape}")
    one = samples[:1]
    f = ds.host_fields(one)
    for name, want in (("state", (ROBOT_DIM,)), ("actions", (CHUNK, ROBOT_DIM)), ("action_is_pad", (CHUNK,)),
                       ("memory_index", (cfg.modulator.num_frames,))):
        if name not in f:
            raise DatasetMismatch(f"feature {name!r}: missing from ds.host_fields (have {sorted(f)})")
        _check(name, np.shape(f[name])[1:], want, where)
    for name in ("instruction", "subgoal", "task", "suite"):
        if name not in f or len(f[name]) != 1:
            raise DatasetMismatch(f"feature {name!r}: ds.host_fields must give one string per sample")
    if host_images:
        R, N = int(ds.res), cfg.modulator.num_frames
        im = ds.images(one, np.asarray(f["memory_index"], np.int32))
        for name, want in (("front", (R, R, 3)), ("wrist", (R, R, 3)), ("memory", (N, R, R, 3))):
            if name not in im:
                raise DatasetMismatch(f"image {name!r}: missing from ds.images (have {sorted(im)})")
            _check(f"images.{name}", np.shape(im[name])[1:], want, where)
            if np.asarray(im[name]).dtype != np.uint8:
                raise DatasetMismatch(f"image {name!r}: dtype {np.asarray(im[name]).dtype}, expected uint8")


class StepSampler:
    """The global batch of step s: rows ``s*B .. s*B+B-1`` of an endless stream of per-epoch
    permutations of the samples (epoch e's permutation from ``default_rng([seed, e])``)."""

    def __init__(self, samples: np.ndarray, batch: int, seed: int):
        self.samples, self.batch, self.seed = np.asarray(samples, np.int32), batch, seed
        self._perms: "collections.OrderedDict[int, np.ndarray]" = collections.OrderedDict()

    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perms:
            self._perms[epoch] = np.random.default_rng([self.seed, epoch]).permutation(len(self.samples))
            while len(self._perms) > 2:
                self._perms.popitem(last=False)
        return self._perms[epoch]

    def __call__(self, step: int) -> np.ndarray:
        g = step * self.batch + np.arange(self.batch)
        n = len(self.samples)
        idx = np.empty(self.batch, np.int64)
        for e in np.unique(g // n):
            sel = g // n == e
            idx[sel] = self._perm(int(e))[g[sel] % n]
        return self.samples[idx]


class IteratorSampler:
    """A dataset's own sampler (``ds.stratified_sampler(batch, seed)``, deterministic), made step-
    indexable: a resumed run restarts it and skips the steps already trained."""

    def __init__(self, ds, batch: int, seed: int):
        self._make = lambda: ds.stratified_sampler(batch, seed)
        self._it, self._next = self._make(), 0

    def __call__(self, step: int) -> np.ndarray:
        if step < self._next:
            self._it, self._next = self._make(), 0
        while self._next < step:
            next(self._it)
            self._next += 1
        self._next += 1
        return np.asarray(next(self._it), np.int32)


def dropout_mask(tasks, suites, tcfg: TrainConfig, step: int) -> np.ndarray:
    """bool[B]: which samples of step ``step`` lose their subgoal (``default_rng([seed, step, 1])``)."""
    p = np.asarray([tcfg.dropout_for(t, s) for t, s in zip(tasks, suites)], np.float64)
    return np.random.default_rng([tcfg.seed, step, 1]).random(len(p)) < p


class Feeder:
    """Host batches of one process: ``batch(step) -> (Batch of numpy arrays, info)``."""

    def __init__(self, ds, tcfg: TrainConfig, cfg: Pi05Config, tokenizer, norm, *, device_images: bool,
                 rows: Tuple[int, int]):
        self.ds, self.tcfg, self.cfg, self.tok, self.norm = ds, tcfg, cfg, tokenizer, norm
        self.device_images, self.rows = device_images, rows
        has_own = callable(getattr(ds, "stratified_sampler", None))
        self.sampler = (IteratorSampler(ds, tcfg.batch, tcfg.seed) if has_own
                        else StepSampler(ds.samples(), tcfg.batch, tcfg.seed))
        self.episode_task = {int(e["episode_index"]): (e["task"], e["suite"]) for e in ds.episodes}

    def tokens(self, instructions, subgoals, norm_state) -> Tuple[np.ndarray, np.ndarray]:
        tokens, mask = self.tok.tokenize_batch(instructions, subgoals, norm_state)
        if mask[:, -1].any():  # full: the prompt may have been cut
            for b in np.nonzero(mask[:, -1])[0]:
                n = self.tok.count(instructions[b], subgoals[b], norm_state[b])
                if n > self.cfg.max_token_len:
                    raise DatasetMismatch(f"prompt of sample {b} is {n} tokens, more than the model's max_token_len "
                                          f"{self.cfg.max_token_len}: {instructions[b]!r} / {subgoals[b]!r}")
        return tokens, mask

    def batch(self, step: int) -> Tuple[Batch, Dict[str, Any]]:
        samples = self.sampler(step)
        if samples.shape != (self.tcfg.batch, 2):
            raise DatasetMismatch(f"sampler: step {step} gave samples of shape {samples.shape}, "
                                  f"expected ({self.tcfg.batch}, 2)")
        lo, hi = self.rows
        mine = samples[lo:hi]
        f = self.ds.host_fields(mine)
        # drawn for the whole global batch (every process draws the same), this process's rows kept
        drop = dropout_mask(*zip(*(self.episode_task[int(e)] for e in samples[:, 0])), self.tcfg, step)[lo:hi]
        subgoals = ["" if d else s for d, s in zip(drop, f["subgoal"])]
        state = np.asarray(f["state"], np.float32)
        norm_state = self.norm.normalize("state", state)
        tokens, mask = self.tokens(list(f["instruction"]), subgoals, norm_state)
        actions = self.norm.normalize("actions", np.asarray(f["actions"], np.float32))
        pad = np.zeros(actions.shape[:-1] + (self.cfg.action_dim - actions.shape[-1],), np.float32)
        b = dict(tokens=tokens.astype(np.int32), token_mask=mask.astype(bool),
                 actions=np.concatenate([actions, pad], -1).astype(np.float32),
                 action_pad=np.asarray(f["action_is_pad"], bool))
        mem = np.asarray(f["memory_index"], np.int32)
        if self.device_images:
            b.update(episode=mine[:, 0].astype(np.int32),
                     frames=np.concatenate([mine[:, 1:2], mem], axis=1).astype(np.int32))
        else:
            im = self.ds.images(mine, mem)
            b.update(front=np.asarray(im["front"], np.uint8), wrist=np.asarray(im["wrist"], np.uint8),
                     memory=np.asarray(im["memory"], np.uint8))
        return Batch(**b), {"samples": samples, "dropped": drop, "tasks": list(f["task"])}


class Prefetcher:
    """Prepares ``fn(step)`` for the next ``depth`` steps on a background thread (host)."""

    def __init__(self, fn, start: int, stop: int, depth: int):
        self._fn, self._stop, self._depth = fn, stop, depth
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="train-data")
        self._futs: Dict[int, concurrent.futures.Future] = {}
        for s in range(start, min(start + depth, stop)):
            self._futs[s] = self._pool.submit(fn, s)
        self.wait_s = 0.0

    def get(self, step: int):
        t = time.perf_counter()
        fut = self._futs.pop(step, None) or self._pool.submit(self._fn, step)
        out = fut.result()
        self.wait_s += time.perf_counter() - t
        nxt = step + self._depth
        if nxt < self._stop and nxt not in self._futs:
            self._futs[nxt] = self._pool.submit(self._fn, nxt)
        return out

    def close(self) -> None:
        for f in self._futs.values():
            f.cancel()
        self._pool.shutdown(wait=True, cancel_futures=True)


def norm_stats_of(ds) -> Dict[str, Dict[str, list]]:  # host
    """``ds.norm_stats()`` checked: openpi's quantile stats (``NormStats``) of the 8 robot dims."""
    from policies.pi05.checkpoint import NormStats
    st = ds.norm_stats()
    try:
        NormStats(st)
    except ValueError as e:
        raise DatasetMismatch(str(e)) from None
    for key in ("state", "actions"):
        for q in ("q01", "q99"):
            _check(f"norm_stats.{key}.{q}", np.shape(st[key][q]), (ROBOT_DIM,), "policy")
    return {k: {q: [float(x) for x in v] for q, v in d.items()} for k, d in st.items()}
