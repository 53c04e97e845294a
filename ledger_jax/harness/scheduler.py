"""# host: the closed loop's scheduler: one ``TaskRunner`` per task, continuous batching over its slots.

``TaskRunner.run`` loops between device chunks: apply the plans that have arrived
(``planning.apply``), record the finished episodes and refill their slots from the queue, start
decisions for the waiting ones (``planning.request``), let the policy prepare the chunk
(``before_chunk``), run one chunk (``device.chunk``), keep the demonstrations' observations for
their transcripts and the filmed episodes' frames. The device stays full however long the
episodes are. Per-episode RNG comes from (task, split, seed, episode index) only: results do not
depend on the batch size or the order in which episodes run.

Runners (and so their compiled programs) are cached per task, backend, batch, chunk, split,
decision loop, planner, videos and the policy's ``key`` (``run_task``), so further seeds or a
resumed sweep in the same process reuse them; a policy loaded again with the same key keeps the
compiled programs and brings its own host part.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import os
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.programs import ProgramCache
from envs.tasks import base as TB
from envs.tasks import subgoal as sg
from ledger_jax import sharding as SH
from ledger_jax.harness import device as D
from ledger_jax.harness import planning as PL
from ledger_jax.harness.episodes import EndState, RunningEpisode, episode_record, transcript
from ledger_jax.harness.perception import make_perception
from ledger_jax.harness.timing import RunTiming
from ledger_jax.harness.video import Frames
from policies.base import ChunkStart

DEBUG = bool(os.environ.get("LEDGER_JAX_DEBUG"))


class TaskRunner:
    """Runs episodes of one task through the closed loop (device chunks + host decisions)."""

    def __init__(self, task, cfg, planner, policy, env=None):
        import envs
        from ledger_jax.config import privilege
        from policies.scripted import Executor
        self.task = task
        self.env = env if env is not None else envs.make(task.name, backend=cfg.backend)
        self.scene = self.env.scene
        self.B = cfg.batch
        # Episodes sharded over the local devices (ledger_jax.sharding): every slot leaf is [B, ...]
        # split in n_dev blocks; the batched units run per device on their block (shard_map).
        self.n_dev = SH.resolve(getattr(cfg, "devices", 1), self.B)
        self.mesh = SH.episode_mesh(self.n_dev)
        self.privilege = privilege(cfg)          # the run's privilege settings, auto values decided
        self.loaded, self.policy = policy, self._bind(policy, cfg.split)
        self.cfg = cfg = dataclasses.replace(cfg, chunk=self.policy.chunk or cfg.chunk)
        self.K = cfg.chunk
        self.planner = planner
        self.mode = cfg.decision_loop
        self.record_video = cfg.videos > 0
        self.videos_left = cfg.videos
        self.perception = make_perception(self.env, self.privilege)
        self.frames = Frames(self.env, task.name)
        demo_ex = self.policy.executor if self.policy.executor is not None else Executor(self.env)
        self.loop = D.Loop(env=self.env, policy=self.policy, perception=self.perception, demo_ex=demo_ex, K=self.K,
                           record_video=self.record_video,
                           demo_frames=task.has_demo and self.privilege.captioner == "vlm",
                           track_after=bool(self.perception.renders) and track_after())
        self.timing: Optional[RunTiming] = None
        shard = functools.partial(SH.over_episodes, mesh=self.mesh)
        loop = self.loop
        # The big units go through the traced-program cache where it applies (``_program``).
        self._export = self._export_key(env)
        renders = bool(self.perception.renders) and self.B >= D.RENDER_OPT_MIN_BATCH
        self._jit_chunk = self._program("chunk", shard(functools.partial(D.chunk, loop), in_axes=(0, None),
                                                       out_axes=(0, 1, None)), donate=(0,), renders=renders)
        self._jit_track = (jax.jit(shard(functools.partial(D.track, loop), in_axes=(0, 1, None), out_axes=(0, 1)),
                                   donate_argnums=(0,)) if loop.track_after else None)
        self._jit_fresh = self._program("fresh", shard(jax.vmap(functools.partial(D.fresh, loop)), in_axes=(0,) * 3,
                                                       out_axes=0), renders=renders)
        # Every unit that returns slots goes through ``_program``, so their outputs share one placement
        # and the units taking slots compile once (each input placement is its own executable).
        self._jit_select = self._program("select", shard(D.select, in_axes=(0,) * 3, out_axes=0), donate=(2,))
        self._jit_begin = self._program("begin", shard(functools.partial(D.begin, loop), in_axes=(0,) * 4,
                                                       out_axes=0), donate=(0,))
        self._jit_stop = self._program("stop", shard(D.stop, in_axes=(0, 0), out_axes=0), donate=(0,))
        self._jit_privileged = D.jit(functools.partial(D.privileged_steps, loop))
        self._jit_oracle = D.jit(jax.vmap(self.env.oracle))
        self._jit_target = D.jit(jax.vmap(self.policy.target_slot))
        self._jit_episodes = self._program("episodes", jax.vmap(lambda s, i: task.episode(cfg.split, s, i)))

    def _export_key(self, env):
        """What the runner's device programs close over, for ``ledger_jax.export_cache`` (None: that
        cache is off for this runner: no directory set, a caller's own env, several devices, or a
        policy that is not ``exportable``). The policy's ``key`` names its type, static attributes
        and options; module constants patched at run time (a test's ``EPISODE_LIMIT``) are in every
        export key already (``EC.patched_constants``)."""
        from ledger_jax import export_cache as EC
        if EC.directory() is None or env is not None or not self.policy.exportable or self.n_dev != 1:
            return None
        p = self.perception
        return (__name__, self.task.name, self.B, self.n_dev, self.K, *(getattr(self.cfg, f) for f in RUNNER_FIELDS),
                self.policy.key, self.record_video, f"{type(p).__module__}.{type(p).__qualname__}", repr(p.cfg),
                repr(self.loop.bcfg), jax.default_backend(), self.loop.track_after)

    def _program(self, name, fn, donate=(), renders=False):
        """``fn`` jitted: through the traced-program cache when this runner may use it."""
        if self._export is None:
            return D.jit(fn, renders=renders, donate_argnums=donate)
        from ledger_jax import export_cache as EC
        return EC.ExportedJit(name, fn, self._export, donate_argnums=donate, **D.jit_options(renders))

    def _bind(self, policy, split: str):
        """The loaded policy with the run's deferral (``on_defer``), bound to this task."""
        return policy.with_on_defer(self.privilege.on_defer).bind(self.env, self.task, split, self.mesh)

    def use(self, planner, policy) -> None:
        """The planner and the loaded policy of the next ``run``: a policy loaded again (same ``key``,
        not equal: new weights) is bound anew, so its host part is the new one's; the compiled device
        programs stay (they depend on the ``key`` only)."""
        self.planner = planner
        if policy != self.loaded:
            self.loaded, self.policy = policy, self._bind(policy, self.cfg.split)

    def stop(self, mask) -> None:
        self.slots = self._jit_stop(self.slots, jnp.asarray(mask))

    def _stop_after(self, runnable: int) -> np.int32:
        """How many running slots must stop before a chunk ends early."""
        return np.int32(max(1, -(-runnable // D.EXIT_DIV)) if self.loop.early_exit else self.B + 1)

    # ------------------------------------------------------------------ the loop
    def run(self, queue: Sequence[Tuple[int, int]], on_done: Callable[[Dict[str, Any]], None],
            should_stop: Optional[Callable[[], None]] = None) -> None:
        """Run every (seed, index) in ``queue``; ``on_done(record)`` per finished episode.
        ``should_stop()`` is called between chunks and may raise (KeyboardInterrupt) to stop there."""
        queue = list(queue)
        if not queue:
            return
        self.B = B = SH.round_up(min(self.B, len(queue)), self.n_dev)
        tm = self.timing = RunTiming(B)
        aplanner = PL.AsyncPlanner(self.planner)
        self.slots = self._init_slots(B, queue[0], pad=len(queue) < B)
        host: List[Optional[RunningEpisode]] = [None] * B
        qi = self._fill(host, queue, 0, list(range(B)))
        try:
            while any(h is not None for h in host):
                if should_stop is not None:
                    should_stop()
                PL.apply(self, host)
                st = jax.device_get((self.slots.active, self.slots.waiting, self.slots.s.task.status))
                finished = [i for i in range(B) if host[i] is not None and
                            (st[2][i] != TB.RUNNING or host[i].end_reason is not None)]
                if finished:
                    self._finish(host, finished, on_done)
                    qi = self._fill(host, queue, qi, finished)
                    continue
                started = PL.request(self, host, aplanner, st)
                if started and getattr(self.planner, "answers_at_once", False):
                    # A local planner's plans are ready within milliseconds: apply them now, so the
                    # episodes that just reached a boundary step in this chunk instead of the next.
                    PL.wait_any(host, concurrent.futures.ALL_COMPLETED, timeout=60.0)
                    continue
                runnable = st[0] & ~st[1] & (st[2] == TB.RUNNING)
                if not runnable.any():
                    if not started:
                        PL.wait_any(host)
                    continue
                t_chunk = time.time()
                live = np.array([h is not None for h in host]) & st[0] & (st[2] == TB.RUNNING)
                start = ChunkStart(env_state=self.slots.s, live=live, waiting=np.asarray(st[1]), episodes=list(host))
                pol = self.policy.before_chunk(self.slots.pol, start)
                if pol is not self.slots.pol:
                    self.slots = self.slots.replace(pol=pol)
                n_pending = sum(1 for i in range(B) if host[i] is not None and host[i].pending is not None)
                n_run = int(runnable.sum())
                c0, t1 = tm.compile_s, time.time()
                self.slots, rec, n = self._jit_chunk(self.slots, self._stop_after(n_run))
                if self._jit_track is not None:
                    self.slots, rec = self._jit_track(self.slots, rec, n)
                n = int(n)                      # waits for the device: this times the chunk
                self.env.physics.raise_pending_errors()   # C MuJoCo failed inside the chunk (cpu)
                tm.chunk(n_run, n, time.time() - t1 - (tm.compile_s - c0))
                tm.plan_wait_slot_steps += n * n_pending
                self._collect_demo(host, rec)
                if self.record_video:
                    self.frames.collect(host, rec["video"])
                if DEBUG:
                    tt = jax.device_get(self.slots.s.task.t)
                    print(f"[harness] {self.task.name} chunk of {n} steps, {n_run} running, "
                          f"{time.time() - t_chunk:.2f}s t={tt.tolist()} "
                          f"status={st[2].tolist()} waiting={st[1].astype(int).tolist()}", file=sys.stderr)
        finally:
            aplanner.close()
            tm.close()

    def warm(self, queue: Sequence[Tuple[int, int]]) -> None:
        """Compile the programs a ``run(queue)`` uses, running no episode: the episode generator,
        ``fresh`` and the slot selection on real first episodes, ``chunk`` ahead of time from the
        slots' shapes, ``begin``, ``stop`` and the views on slots that no mask selects (results
        discarded). A sweep calls it in a thread for the next task while the current one steps
        (``ledger_jax.compile_ahead``)."""
        queue = list(queue)
        if not queue:
            return
        B = SH.round_up(min(self.B, len(queue)), self.n_dev)
        slots = self._init_slots(B, queue[0], pad=len(queue) < B)
        seeds = jnp.asarray([q[0] for q in queue[:B]] + [queue[0][0]] * max(0, B - len(queue)), jnp.int32)
        idx = jnp.asarray([q[1] for q in queue[:B]] + [queue[0][1]] * max(0, B - len(queue)), jnp.int32)
        cands = jnp.zeros((B, self.scene.nobj), bool)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(B))
        slots = self._refill(slots, jnp.ones((B,), bool), self._jit_episodes(seeds, idx), cands, keys)
        # ``begin`` with no slot masked changes nothing.
        none = (jnp.zeros((B,), bool), jax.tree.map(jnp.asarray, sg.empty_np(B)), jnp.zeros((B,), jnp.int32))
        _compile(self._jit_chunk, slots, np.int32(1))
        slots = self._jit_begin(slots, *none)
        self.perception.view(slots.trk)                  # the small programs of a decision and an end
        self._jit_privileged(slots)
        if getattr(self.planner, "needs_oracle", False):
            self._jit_oracle(slots.ep, slots.s)
        self._jit_stop(slots, none[0])

    # ------------------------------------------------------------------ slots
    def _init_slots(self, B, first, pad=False):
        """Empty slots (zeros of the right shapes; ``_fill`` puts the episodes in), so ``fresh``
        compiles once, inside ``_refill``. ``pad``: some slots will never hold an episode (the batch
        was rounded up to a multiple of the device count); they get a real, inactive episode state
        instead of zeros, so the physics never steps a zero (unnormalised-quaternion) world."""
        seeds = jnp.full((B,), first[0], jnp.int32)
        idx = jnp.full((B,), first[1], jnp.int32)
        eps = self._jit_episodes(seeds, idx)
        cands = jnp.zeros((B, self.scene.nobj), bool)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(B))
        if hasattr(self._jit_fresh, "out_shapes"):
            shapes = self._jit_fresh.out_shapes(eps, cands, keys)
        else:
            shapes = jax.eval_shape(jax.vmap(functools.partial(D.fresh, self.loop)), eps, cands, keys)
        slots = jax.tree.map(lambda x: jnp.asarray(np.zeros(x.shape, x.dtype)), shapes)   # no program per leaf
        if pad:
            every = jnp.ones((B,), bool)
            slots = self._jit_stop(self._refill(slots, every, eps, cands, keys), every)
        return slots

    def _refill(self, slots, mask, eps, cands, keys):
        """Fresh episodes ``eps`` into the slots where ``mask`` (two programs: the fresh slots, then
        the selection, so the slots' shapes come from the first without tracing)."""
        return self._jit_select(mask, self._jit_fresh(eps, cands, keys), slots)

    def _fill(self, host, queue, qi, free) -> int:
        """Put the next queued episodes into the ``free`` slots; returns the new queue position."""
        from ledger_jax.planner import Accounting
        B = self.B
        take = list(free)[: max(0, len(queue) - qi)]
        if not take:
            return qi
        seeds = np.zeros(B, np.int32)
        idx = np.zeros(B, np.int32)
        mask = np.zeros(B, bool)
        for j, i in enumerate(take):
            seeds[i], idx[i] = queue[qi + j]
            mask[i] = True
        eps = self._jit_episodes(jnp.asarray(seeds), jnp.asarray(idx))
        eps_np = jax.device_get(eps)
        cands = np.zeros((B, self.scene.nobj), bool)
        infos = {}
        for i in take:
            ep_i = jax.tree.map(lambda x: x[i], eps_np)
            tracked = self.task.tracked(ep_i)
            for t in tracked:
                cands[i, t.slot] = True
            infos[i] = (ep_i, {t.slot: t.description for t in tracked})
        keys = jax.vmap(episode_key)(jnp.asarray(seeds), jnp.asarray(idx))
        self.slots = self._refill(self.slots, jnp.asarray(mask), eps, jnp.asarray(cands), keys)
        trk = jax.device_get(self.slots.trk)
        for i in take:
            ep_i, desc = infos[i]
            trk_i = jax.tree.map(lambda x: x[i], trk)
            ts = [int(o) for o in np.asarray(trk_i.obj) if o >= 0]
            host[i] = RunningEpisode(seed=int(seeds[i]), index=int(idx[i]), instruction=self.task.instruction(ep_i),
                                     letters=self.perception.letters(len(ts)),
                                     descriptions=self.perception.descriptions(trk_i, desc),
                                     track_slots=ts, demo_rows={} if self.task.has_demo else None,
                                     accounting=Accounting(), started=time.time(), desc_by_slot=desc)
        for i in take:
            if self.videos_left > 0:
                self.videos_left -= 1
                host[i].video = []
        return qi + len(take)

    def _collect_demo(self, host, rec):
        """Keep the demonstration's per-step observations (for the transcript)."""
        in_demo = np.asarray(jax.device_get(rec["in_demo"]))  # [K, B]
        rows = [i for i in range(self.B) if host[i] is not None and host[i].demo_rows is not None
                and in_demo[:, i].any()]
        if rows:
            part = jax.device_get(rec)
            for i in rows:
                m = in_demo[:, i]
                for k, v in part.items():
                    if k not in ("in_demo", "video"):
                        host[i].demo_rows.setdefault(k, []).append(np.asarray(v)[:, i][m])
        # Transcripts for demonstrations that just ended (the episode now waits for its first decision).
        st = jax.device_get((self.slots.s.task.in_demo, self.slots.waiting))
        for i in range(self.B):
            h = host[i]
            if h is not None and h.demo_rows is not None and h.transcript is None and not st[0][i] and st[1][i]:
                h.transcript = transcript(self.task, h, self._episode_np(h), self.privilege, self.cfg.split,
                                          frames=self.frames.demonstration)

    def _episode_np(self, h: RunningEpisode):
        """One episode's arrays (through the batch's own program: an episode depends only on its
        seed and index, so no program of batch 1 is compiled for it)."""
        return jax.device_get(jax.tree.map(lambda x: x[0], self._jit_episodes(
            jnp.full((self.B,), h.seed, jnp.int32), jnp.full((self.B,), h.index, jnp.int32))))

    def _finish(self, host, idx, on_done):
        """Record finished episodes and free their slots."""
        slots = self.slots
        st = jax.device_get((slots.s.task.status, slots.s.task.reason, slots.s.task.t, slots.s.task.demo_t,
                             self._jit_privileged(slots), slots.n_fallback, slots.ep.difficulty))
        for i in idx:
            h = host[i]
            on_done(episode_record(self.task, self.cfg, h, EndState(*(int(x[i]) for x in st)), self.privilege,
                                   self.policy.weights()))
            if h.video:
                self.frames.write(h, self.cfg.out)
            host[i] = None
        mask = np.zeros(self.B, bool)
        mask[idx] = True
        self.stop(mask)


def episode_key(seed, index):
    """The perception's key of episode (seed, index) (the pixel tracker's frame relabelling), from
    those two only: it never depends on the batch or the slot."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), 7919), index)


def _compile(program, *args) -> None:
    """Compile a runner program (an ``ExportedJit`` or a ``jax.jit``) for these arguments."""
    if hasattr(program, "compile"):
        program.compile(*args)
    else:
        program.lower(*args).compile()


RUNNER_CACHE = 4      # runners kept per process (envs.programs: each holds its compiled programs)
_RUNNERS = ProgramCache(RUNNER_CACHE)
# The sweep config's fields a runner is built from (with batch, devices, chunk, videos and the
# policy's key): the runner cache's key and the traced programs'. A field the runner reads goes here.
RUNNER_FIELDS = ("backend", "split", "decision_loop", "planner", "perception", "on_defer", "perception_res",
                 "perception_every", "perception_shadows", "captioner")


def track_after() -> bool:
    """On a CPU the pixel tracker runs after each chunk, in a program of its own at full optimisation
    (``device.track``: the closed loop's programs compile at XLA level 0, where the renderer runs
    about 10x slower); ``LEDGER_JAX_TRACK_AFTER=0`` keeps it inside the chunk. Same records either way."""
    return jax.default_backend() == "cpu" and os.environ.get("LEDGER_JAX_TRACK_AFTER", "1") == "1"


def _runner(task, cfg, planner, policy, queue, env=None) -> Tuple[TaskRunner, int]:
    """The cached runner of a run of ``queue`` (built on first use) and its batch."""
    n_dev = SH.resolve(getattr(cfg, "devices", 1), cfg.batch)
    B = SH.round_up(min(cfg.batch, len(queue)), n_dev) if queue else cfg.batch
    if env is not None:
        return TaskRunner(task, dataclasses.replace(cfg, batch=B, devices=n_dev), planner, policy, env=env), B
    key = (task.name, B, n_dev, *(getattr(cfg, f) for f in RUNNER_FIELDS), cfg.chunk, cfg.videos > 0, policy.key,
           track_after())
    runner = _RUNNERS.get(key)
    if runner is None:
        runner = _RUNNERS.put(key, TaskRunner(task, dataclasses.replace(cfg, batch=B, devices=n_dev), planner, policy))
    return runner, B


def keep_runners(n: int) -> None:
    """Keep at least ``n`` runners cached (a sweep compiling N tasks ahead keeps N + 2: the task
    stepping, the N compiled for it, and one to spare)."""
    _RUNNERS.ensure(n)


def warm_task(task, cfg, planner, policy, queue) -> None:
    """Compile the programs ``run_task`` with these arguments will use (``TaskRunner.warm``), running
    no episode; safe in another thread for another task (``ledger_jax.compile_ahead``)."""
    queue = list(queue)
    runner, B = _runner(task, cfg, planner, policy, queue)
    runner.B = B
    runner.warm(queue)


def run_task(task, cfg, planner, policy, queue, on_done, env=None, should_stop=None,
             timings: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """Run the (seed, index) episodes of ``queue`` for one task; returns its timing
    (``RunTiming.as_dict``: wall, compile and steady-state seconds, chunks, slot steps).
    ``timings``: also stored there under the task's name, even when the run is interrupted
    (then with ``"interrupted": True``), so a stopped sweep still reports where its time went."""
    from ledger_jax.config import privilege
    queue = list(queue)
    runner, B = _runner(task, cfg, planner, policy, queue, env)
    runner.use(planner, policy)
    runner.B = B
    # The fields a runner is not keyed on (host only: output, transcript realism, ...) are this run's.
    runner.cfg = dataclasses.replace(cfg, batch=runner.cfg.batch, devices=runner.cfg.devices, chunk=runner.cfg.chunk)
    runner.privilege = privilege(runner.cfg)
    runner.videos_left = cfg.videos
    runner.timing = None
    finished = [0]

    def counted(rec):
        finished[0] += 1
        on_done(rec)
    done = False
    try:
        runner.run(queue, counted, should_stop)
        done = True
    finally:
        timing = runner.timing.as_dict() if runner.timing is not None else {}
        timing["episodes"] = finished[0]
        if not done:
            timing["interrupted"] = True
        if timings is not None:
            timings[task.name] = timing
    return timing
