"""The closed loop: scenes, tracker, ledger, step boundaries, planner and policy, for B episodes at once.

Device side (pure, single episode, ``vmap`` over the B slots at one edge, one ``jit`` per unit):
  ``_fresh``  a new episode in a slot: reset, first-frame enumeration of the tracked objects,
              executor / tracker / boundary-detector states.
  ``_step``   one 20 Hz control step: the demonstration robot (Video* tasks) or the low-level
              policy acts -> physics substeps + task live events + checks -> tracker + ledger
              update -> step-boundary detection. An episode that waits for a decision, or is
              finished, is frozen (its state is not advanced), so what the planner takes in
              wall time never changes an episode's outcome.
  ``chunk``   ``_step`` for all slots, up to K control steps (``while_loop``; ``jit``, donated),
              ending early once enough of its running slots reached a boundary or ended.
Host side (between chunks only; labelled ``# host``):
  decisions for the episodes that reached the start or a confirmed step boundary are built
  from the ledger (MEMORY JSON) and sent to the planner asynchronously, in one batch per
  chunk; the other episodes keep stepping. A plan that arrives is applied at the next chunk
  boundary: its first step's ``<>`` slots are filled with the live track positions then.
  Finished episodes are recorded and their slot is refilled from the queue (continuous
  batching), so the device stays full however long episodes are.

Per-episode RNG comes from (task, split, seed, episode index) only: results do not depend
on the batch size or the order in which episodes run.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import functools
import hashlib
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.tasks import base as TB
from envs.tasks import subgoal as sg
from envs.vocab import EVENTS
from ledger_jax import sharding as SH
from ledger_jax.ledger import boundaries as BD
from ledger_jax.ledger import tracker as TR

import os
import sys

DEBUG = bool(os.environ.get("LEDGER_JAX_DEBUG"))
EXEC_DONE_FALLBACK = 20      # control steps after the executor finished its step with no boundary event
MAX_TRACKS = 16


# ----------------------------------------------------------------------------- device state
@struct.dataclass
class Slot:
    """One episode slot (batched over B at the edge)."""
    ep: Any                  # envs.tasks.base.Episode
    s: Any                   # envs.tasks.env.EnvState
    est: Any                 # policies.scripted.ExecState
    trk: TR.TrackState
    bnd: BD.BoundaryState
    active: jax.Array        # bool: holds a live episode
    waiting: jax.Array       # bool: frozen until a decision is applied
    boundary_t: jax.Array    # int32: ledger tick of the last confirmed boundary
    demo_i: jax.Array        # int32: next item of the demonstration plan
    since_done: jax.Array    # int32: steps since the executor finished without a boundary event
    ref_rgba: jax.Array      # f32[ngeom, 4] colours at enumeration (appearance events)
    n_fallback: jax.Array    # int32: boundaries confirmed by the executor fallback
    cand: Any = None         # bool[nobj]: object slots the tracker may enumerate (the task's tracked())
    pol: Any = None          # policy-specific state (None for the scripted executor)


def planner_kwargs(cfg) -> Dict[str, Any]:
    """Options for ``make_planner`` from the sweep config (the rule planners take none)."""
    if cfg.planner not in ("openai", "anthropic"):
        return {}
    out = {"max_reprompts": cfg.max_reprompts, "concurrency": cfg.planner_concurrency,
           "timeout_s": cfg.planner_timeout_s}
    if cfg.planner_model:
        out["model"] = cfg.planner_model
    if cfg.planner_base_url:
        out["base_url"] = cfg.planner_base_url
    if cfg.planner_cache:
        out["cache_dir"] = cfg.planner_cache
    return out


def make_policy(cfg):
    """The low-level policy named in the config (registry ``policies.POLICIES``)."""
    from policies import make_policy as mk
    return mk(cfg.policy, checkpoint=cfg.checkpoint)


class _AsyncPlanner:
    """# host: the planner's asyncio loop on a background thread; ``submit`` returns a Future."""

    def __init__(self, planner):
        self.planner = planner
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="planner-loop", daemon=True)
        self.thread.start()

    def submit(self, decisions) -> concurrent.futures.Future:
        return asyncio.run_coroutine_threadsafe(self.planner.decide_batch(list(decisions)), self.loop)

    def close(self):
        """Cancel what is still pending, shut the loop's async generators and default executor down
        (as ``asyncio.run`` does: a thread finishing after ``loop.close`` would call into a closed
        loop), then stop the loop and its thread."""
        async def drain():
            pending = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in pending:
                t.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
            await self.loop.shutdown_asyncgens()
            await self.loop.shutdown_default_executor()
        if self.loop.is_running():
            try:
                asyncio.run_coroutine_threadsafe(drain(), self.loop).result(timeout=10)
            except Exception:   # a stuck executor thread: stop anyway (the thread is a daemon)
                pass
            self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)
        if not self.thread.is_alive():
            self.loop.close()


@dataclasses.dataclass
class _Episode:
    """# host: book-keeping of one running episode."""
    seed: int
    index: int
    instruction: str
    letters: List[str]
    descriptions: List[str]
    track_slots: List[int]
    transcript: Optional[str] = None
    demo_rows: Optional[Dict[str, list]] = None
    completed: List[Any] = dataclasses.field(default_factory=list)
    plan: List[Any] = dataclasses.field(default_factory=list)       # remaining steps after the current one
    current: Any = None                                              # the step being executed
    decisions: List[Dict[str, Any]] = dataclasses.field(default_factory=list)
    accounting: Any = None
    pending: Optional[concurrent.futures.Future] = None
    deferred: bool = False
    dropped_steps: int = 0                                           # steps whose held object slipped out
    end_reason: Optional[str] = None
    started: float = 0.0
    video: Optional[List[tuple]] = None        # per stepped control step: poses, colours, tracks (--videos)
    desc_by_slot: Dict[int, str] = dataclasses.field(default_factory=dict)


class TaskRunner:
    """Runs episodes of one task through the closed loop (device chunks + host decisions)."""

    # Confirm a boundary EXEC_DONE_FALLBACK steps after ``step_done`` when the awaited event never
    # fired (the scripted executor's safety net). A learned policy has no step_done of its own
    # (it returns True), so it turns this off: its boundaries come from proprioception alone.
    exec_fallback = True

    def __init__(self, task, cfg, planner, policy, env=None):
        import envs
        from policies.scripted import Executor
        self.task, self.cfg = task, cfg
        self.env = env if env is not None else envs.make(task.name, backend=cfg.backend)
        self.scene = self.env.scene
        self.policy = policy
        self.ex = Executor(self.env)
        self.tcfg = TR.TrackerConfig()
        self.tracker = TR.SimTracker.from_scene(self.scene, self.tcfg, n_tracks=min(MAX_TRACKS, self.scene.nobj))
        self.bcfg = BD.BoundaryConfig()
        from envs import vocab
        self._patch_slots = np.asarray(self.scene.slots("target"), np.int32)
        self._white = vocab.COLORS.index("white")
        self.planner = planner
        self.mode = cfg.decision_loop
        self.record_video = cfg.videos > 0
        self.videos_left = cfg.videos
        self.B = cfg.batch
        self.K = cfg.chunk
        # Episodes sharded over the local devices (ledger_jax.sharding): every slot leaf is [B, ...]
        # split in n_dev blocks; the batched units run per device on their block (shard_map).
        self.n_dev = SH.resolve(getattr(cfg, "devices", 1), self.B)
        self.mesh = SH.episode_mesh(self.n_dev)
        shard = functools.partial(SH.over_episodes, mesh=self.mesh)
        # The big units go through the traced-program cache where it applies (``_program``).
        self._export = self._export_key(env)
        self._jit_chunk = self._program("chunk", shard(self._chunk, in_axes=(0, None), out_axes=(0, 1, None)),
                                        donate=(0,))
        self._jit_fresh = self._program("fresh", shard(jax.vmap(self._fresh), in_axes=(0,) * 3, out_axes=0))
        self._jit_select = _jit(shard(self._select, in_axes=(0,) * 3, out_axes=0), donate_argnums=2)
        self._jit_begin = self._program("begin", shard(self._begin, in_axes=(0,) * 4, out_axes=0), donate=(0,))
        self._jit_stop = _jit(shard(self._stop, in_axes=(0, 0), out_axes=0), donate_argnums=0)
        self._jit_oracle = _jit(jax.vmap(self.env.oracle))
        self._jit_episodes = self._program("episodes", jax.vmap(lambda s, i: task.episode(cfg.split, s, i)))

    # Subclasses whose programs close over large constants (pi0.5 weights) set this False.
    exportable = True

    def _export_key(self, env):
        """What the runner's device programs close over, for ``ledger_jax.export_cache`` (None: that
        cache is off for this runner: no directory set, a caller's own env, several devices, or an
        ``exportable = False`` subclass). Module constants patched at run time (a test's
        ``EPISODE_LIMIT``) are in every export key already (``EC.patched_constants``)."""
        from ledger_jax import export_cache as EC
        if EC.directory() is None or env is not None or not type(self).exportable or self.n_dev != 1:
            return None
        c = self.cfg
        return (type(self).__module__, type(self).__qualname__, self.task.name, c.backend, self.B, self.n_dev,
                self.K, c.split, c.decision_loop, c.planner, c.policy, c.checkpoint, self.record_video,
                self.exec_fallback, self.early_exit, jax.default_backend())

    def _program(self, name, fn, donate=()):
        """# host: ``fn`` jitted: through the traced-program cache when this runner may use it."""
        if self._export is None:
            return _jit(fn, donate_argnums=donate)
        from ledger_jax import export_cache as EC
        return EC.ExportedJit(name, fn, self._export, donate_argnums=donate, **_jit_kw())

    # ------------------------------------------------------------------ device (single episode)
    def _observe(self, s, ep, ref_rgba):
        """The tracker's view of one step. Highlight patches: white target discs that are in the
        workspace (not parked); the tracker records a highlight on the object a patch lies under."""
        hl_xy = hl_on = None
        if len(self._patch_slots):
            slots = jnp.asarray(self._patch_slots)
            pos = s.obs.obj_pos[slots]
            hl_xy = self.env.renderer.project(pos, "front", s.phys.xpos, s.phys.xquat)
            hl_on = (ep.obj_color[slots] == self._white) & (pos[:, 0] < 1.0)   # not parked
        return TR.observe(self.env.renderer, self.scene, s.phys.xpos, s.phys.xquat, s.rgba, ref_rgba,
                          highlight_xy=hl_xy, highlight_on=hl_on, near_px=self.tcfg.near_px)

    def _fresh(self, ep, cand, key) -> Slot:
        s = self.env.reset(ep)
        est = self.ex.init(s)
        ref = s.rgba
        o0 = self._observe(s, ep, ref)
        track_obj = TR.enumerate_tracks(cand, o0.frac, self.tracker.n_tracks, self.tcfg.found_above)
        trk = self.tracker.step(self.tracker.init(track_obj, key), o0)
        bnd = BD.boundary_init(self.bcfg, s.obs.grip, s.obs.tcp_pos)
        z = jnp.int32(0)
        return Slot(ep=ep, s=s, est=est, trk=trk, bnd=bnd, active=jnp.bool_(True),
                    waiting=~s.task.in_demo, boundary_t=z, demo_i=z, since_done=z, ref_rgba=ref, n_fallback=z,
                    cand=jnp.asarray(cand, bool), pol=self._policy_fresh(ep, s))

    # ------------------------------------------------------------------ policy hooks
    # The scripted executor is the default low-level policy. A learned policy (pi05) subclasses
    # TaskRunner and overrides these; the demonstration robot is always the scripted executor.
    def _policy_fresh(self, ep, s):
        """Device: the policy's per-episode state for a new episode (None: the executor's ``est`` suffices)."""
        return None

    def _policy_act(self, sl: "Slot", est, demo_action):
        """Device: the rollout action. Returns (action f32[8], executor state, policy state, step_done).
        ``demo_action``/``est`` are the scripted executor's action and state after this step;
        ``step_done``: the policy's own end-of-step signal (the executor's; a learned policy has none)."""
        return demo_action, est, sl.pol, est.done

    def _before_chunk(self, host) -> None:
        """Host: called before every device chunk (a learned policy queries its action chunk here)."""

    def _on_subgoal(self, i: int, sentence: str, host) -> None:
        """Host: slot ``i`` was handed ``sentence`` ('' = empty subgoal)."""

    def _on_fill(self, idx: Sequence[int], host) -> None:
        """Host: new episodes entered slots ``idx``."""

    def _step(self, sl: Slot):
        env, ex, task = self.env, self.ex, self.task
        s, est, ep = sl.s, sl.est, sl.ep
        in_demo = s.task.in_demo
        demo_i = sl.demo_i
        if task.has_demo:
            plan, count = task.demo_plan(ep)
            take = in_demo & est.done & (demo_i < count)
            nxt = jax.tree.map(lambda p: p[jnp.minimum(demo_i, plan.tid.shape[0] - 1)], plan)
            est = jax.tree.map(lambda a, b: jnp.where(take, a, b), ex.begin(est, nxt, s), est)
            demo_i = demo_i + take.astype(jnp.int32)
        else:
            count = jnp.int32(0)
        demo_action, est = ex.act(est, s, ep)
        action, est, pol, step_done = self._policy_act(sl, est, demo_action)
        action = jnp.where(in_demo, demo_action, action)
        s2 = env.step(ep, s, action)
        if task.has_demo:
            over = in_demo & (((demo_i >= count) & est.done & task.demo_finished(ep, s2.task, s2.obs))
                              | (s2.task.demo_t >= task.demo_steps))
            s2 = jax.tree.map(lambda a, b: jnp.where(over, a, b), env.end_demo(ep, s2), s2)
        else:
            over = jnp.bool_(False)
        o2 = self._observe(s2, ep, sl.ref_rgba)
        trk = _discover(self.tracker.step(sl.trk, o2), sl.cand, o2.frac, self.tcfg.found_above)
        bnd, _ = BD.boundary_step(self.bcfg, sl.bnd, s2.obs.grip, s2.obs.tcp_pos)
        rollout = ~in_demo
        since = jnp.where(rollout & step_done & ~bnd.done, sl.since_done + 1, 0)
        by_event = rollout & bnd.done & step_done
        by_fallback = rollout & (since >= EXEC_DONE_FALLBACK) & self.exec_fallback
        boundary = by_event | by_fallback
        new = sl.replace(s=s2, est=est, trk=trk, bnd=bnd, demo_i=demo_i, since_done=since, pol=pol,
                         waiting=over | boundary,
                         boundary_t=jnp.where(boundary, trk.t, sl.boundary_t),
                         n_fallback=sl.n_fallback + (by_fallback & ~by_event))
        frozen = ~sl.active | sl.waiting | (s.task.status != TB.RUNNING)
        out = jax.tree.map(lambda a, b: jnp.where(frozen, a, b), sl, new)
        return out, self._record(sl, out, frozen)

    def _record(self, sl: Slot, out: Slot, frozen):
        """The chunk's per-step record of one slot: the observation before the step (kept for
        demonstration transcripts) and, with videos, the frame state after it."""
        o = sl.s.obs
        rec = dict(in_demo=sl.s.task.in_demo & ~frozen, q=o.q, grip=o.grip, tcp_pos=o.tcp_pos, obj_pos=o.obj_pos,
                   obj_quat=o.obj_quat, grasped=o.grasped, button_depth=o.button_depth)
        if self.record_video:
            rec["video"] = dict(stepped=~frozen, xpos=out.s.phys.xpos, xquat=out.s.phys.xquat, rgba=out.s.rgba,
                                pos=out.trk.position, vis=out.trk.visible, cov=out.trk.covered_since)
        return rec

    # ------------------------------------------------------------------ device (batched units)
    def _chunk(self, slots: Slot, stop_after):
        """Up to K control steps of every slot (``while_loop``); returns (slots, record [K, B, ...],
        steps taken). With ``early_exit`` the chunk ends as soon as ``stop_after`` of the slots that
        were running at its start have stopped (a step boundary or the episode's end), or none is
        running, so the host serves them at once instead of leaving them frozen for the rest of
        the chunk. Record rows past the steps taken are zeros (``in_demo`` / ``stepped`` False).
        Waiting slots are frozen either way, so where a chunk ends never changes an episode."""
        step = jax.vmap(self._step)
        # The record's shapes without tracing the step twice (a frozen record of the input slots).
        rec_shape = jax.eval_shape(jax.vmap(lambda sl: self._record(sl, sl, jnp.bool_(True))), slots)
        rec0 = jax.tree.map(lambda x: jnp.zeros((self.K,) + x.shape, x.dtype), rec_shape)

        def running(sl):
            return sl.active & ~sl.waiting & (sl.s.task.status == TB.RUNNING)

        r0 = running(slots)

        def body(c):
            i, sl, rec, _ = c
            sl, r = step(sl)
            rec = jax.tree.map(lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x, i, 0), rec, r)
            now = running(sl)
            # Over every device's block (shard_map): all devices stop at the same step.
            stopped = jax.lax.psum(jnp.sum(r0 & ~now, dtype=jnp.int32), SH.AXIS)
            left = jax.lax.psum(jnp.sum(now, dtype=jnp.int32), SH.AXIS)
            go = ((stopped < stop_after) & (left > 0)) if self.early_exit else jnp.bool_(True)
            return i + 1, sl, rec, go

        n, slots, rec, _ = jax.lax.while_loop(lambda c: (c[0] < self.K) & c[3], body,
                                              (jnp.int32(0), slots, rec0, jnp.bool_(True)))
        return slots, rec, n

    # A chunk ends early once this fraction (1 / EXIT_DIV, at least one) of its running slots has
    # stopped. Off for learned policies that execute fixed action chunks (their chunk is the policy's).
    early_exit = True
    EXIT_DIV = 8

    def _stop_after(self, runnable: int) -> np.int32:
        """# host: how many running slots must stop before a chunk ends early."""
        return np.int32(max(1, -(-runnable // self.EXIT_DIV)) if self.early_exit else self.B + 1)

    def _select(self, mask, new: Slot, slots: Slot):
        """Slots where ``mask`` from ``new`` (fresh episodes), the rest unchanged."""
        return jax.tree.map(lambda a, b: jnp.where(_bcast(mask, a), a, b), new, slots)

    def _refill(self, slots: Slot, mask, eps, cands, keys):
        """# host: fresh episodes ``eps`` into the slots where ``mask`` (two programs: the fresh
        slots, then the selection, so the slots' shapes come from the first without tracing)."""
        return self._jit_select(mask, self._jit_fresh(eps, cands, keys), slots)

    def _begin(self, slots: Slot, mask, subs, events):
        def one(sl, sub, ev):
            est = self.ex.begin(sl.est, sub, sl.s, sl.ep)
            bnd = BD.begin_step(sl.bnd, ev)
            return sl.replace(est=est, bnd=bnd, waiting=jnp.bool_(False), since_done=jnp.int32(0))
        new = jax.vmap(one)(slots, subs, events)
        return jax.tree.map(lambda a, b: jnp.where(_bcast(mask, a), a, b), new, slots)

    def _stop(self, slots: Slot, mask):
        return slots.replace(active=slots.active & ~mask)

    # ------------------------------------------------------------------ host
    def run(self, queue: Sequence[Tuple[int, int]], on_done: Callable[[Dict[str, Any]], None],
            should_stop: Optional[Callable[[], None]] = None) -> None:
        """# host: run every (seed, index) in ``queue``; ``on_done(record)`` per finished episode.
        ``should_stop()`` is called between chunks and may raise (KeyboardInterrupt) to stop there."""
        queue = list(queue)
        if not queue:
            return
        self.B = B = SH.round_up(min(self.B, len(queue)), self.n_dev)
        tm = self.timing = RunTiming(B)
        aplanner = _AsyncPlanner(self.planner)
        self.slots = self._init_slots(B, queue[0], pad=len(queue) < B)
        host: List[Optional[_Episode]] = [None] * B
        qi = self._fill(host, queue, 0, list(range(B)))
        try:
            while any(h is not None for h in host):
                if should_stop is not None:
                    should_stop()
                self._apply_ready(host)
                st = jax.device_get((self.slots.active, self.slots.waiting, self.slots.s.task.status))
                finished = [i for i in range(B) if host[i] is not None and
                            (st[2][i] != TB.RUNNING or host[i].end_reason is not None)]
                if finished:
                    self._finish(host, finished, on_done)
                    qi = self._fill(host, queue, qi, finished)
                    continue
                started = self._request_decisions(host, aplanner, st)
                if started and getattr(self.planner, "answers_at_once", False):
                    # A local planner's plans are ready within milliseconds: apply them now, so the
                    # episodes that just reached a boundary step in this chunk instead of the next.
                    self._wait_any(host, concurrent.futures.ALL_COMPLETED, timeout=60.0)
                    continue
                runnable = st[0] & ~st[1] & (st[2] == TB.RUNNING)
                if not runnable.any():
                    if not started:
                        self._wait_any(host)
                    continue
                t_chunk = time.time()
                self._before_chunk(host)
                n_pending = sum(1 for i in range(B) if host[i] is not None and host[i].pending is not None)
                n_run = int(runnable.sum())
                c0, t1 = tm.compile_s, time.time()
                self.slots, rec, n = self._jit_chunk(self.slots, self._stop_after(n_run))
                n = int(n)                      # waits for the device: this times the chunk
                self.env.physics.raise_pending_errors()   # C MuJoCo failed inside the chunk (cpu)
                tm.chunk(n_run, n, time.time() - t1 - (tm.compile_s - c0))
                tm.plan_wait_slot_steps += n * n_pending
                self._collect_demo(host, rec)
                if self.record_video:
                    self._collect_video(host, rec["video"])
                if DEBUG:
                    tt = jax.device_get(self.slots.s.task.t)
                    print(f"[harness] {self.task.name} chunk of {n} steps, {n_run} running, "
                          f"{time.time() - t_chunk:.2f}s t={tt.tolist()} "
                          f"status={st[2].tolist()} waiting={st[1].astype(int).tolist()}", file=sys.stderr)
        finally:
            aplanner.close()
            tm.close()

    # -- slots
    def _init_slots(self, B, first, pad=False):
        """Empty slots (zeros of the right shapes; ``_fill`` puts the episodes in), so ``_fresh``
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
            shapes = jax.eval_shape(jax.vmap(self._fresh), eps, cands, keys)
        slots = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
        if pad:
            every = jnp.ones((B,), bool)
            slots = self._jit_stop(self._refill(slots, every, eps, cands, keys), every)
        return slots

    def _fill(self, host, queue, qi, free) -> int:
        """# host: put the next queued episodes into the ``free`` slots; returns the new queue position."""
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
        keys = jax.vmap(lambda s, i: jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(s), 7919), i))(
            jnp.asarray(seeds), jnp.asarray(idx))
        self.slots = self._refill(self.slots, jnp.asarray(mask), eps, jnp.asarray(cands), keys)
        track_obj = np.asarray(jax.device_get(self.slots.trk.obj))
        for i in take:
            ep_i, desc = infos[i]
            ts = [int(o) for o in track_obj[i] if o >= 0]
            host[i] = _Episode(seed=int(seeds[i]), index=int(idx[i]), instruction=self.task.instruction(ep_i),
                               letters=TR.SimTracker.letters(len(ts)), descriptions=[desc[o] for o in ts],
                               track_slots=ts, demo_rows={} if self.task.has_demo else None,
                               accounting=Accounting(), started=time.time(), desc_by_slot=desc)
        for i in take:
            if self.videos_left > 0:
                self.videos_left -= 1
                host[i].video = []
        self._on_fill(take, host)
        return qi + len(take)

    def _collect_demo(self, host, rec):
        """# host: keep the demonstration's per-step observations (for the transcript)."""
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
                h.transcript = self._transcript(h)

    def _collect_video(self, host, vrec):
        """# host: keep the stepped frames' poses and tracks of the episodes being filmed (--videos)."""
        rows = [i for i in range(self.B) if host[i] is not None and host[i].video is not None]
        if not rows:
            return
        v = jax.device_get(vrec)
        for i in rows:
            for k in np.nonzero(np.asarray(v["stepped"])[:, i])[0]:
                host[i].video.append(tuple(np.asarray(v[f])[k, i] for f in ("xpos", "xquat", "rgba", "pos", "vis", "cov")))

    def _write_video(self, h: _Episode, every: int = 2) -> str:
        """# host: MP4 of one episode: the annotated front frame and the ledger's objects beside it."""
        import os

        import cv2

        from envs.render.video import annotate, write_mp4
        n = len(h.letters)
        frames = []
        for t, (xpos, xquat, rgba, pos, vis, cov) in enumerate(h.video[::every]):
            rgb = annotate(self._front_rgb(xpos, xquat, rgba), h.letters, pos[:n], valid=vis[:n])
            panel = np.full((rgb.shape[0], 320, 3), 24, np.uint8)
            lines = [f"{self.task.name} seed {h.seed} ep {h.index}", f"tick {t * every + 1}"]
            for k in range(n):
                state = "covered" if cov[k] >= 0 else ("seen" if vis[k] else "lost")
                lines.append(f"{h.letters[k]} {h.descriptions[k].split(' (')[0]}: [{pos[k][0]:.0f}, {pos[k][1]:.0f}] {state}")
            for j, line in enumerate(lines[:20]):
                cv2.putText(panel, line, (6, 16 + 12 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (230, 230, 230), 1,
                            cv2.LINE_AA)
            frames.append(np.concatenate([rgb, panel], 1))
        path = os.path.join(self.cfg.out, "videos", f"{self.task.name}_seed{h.seed}_ep{h.index}.mp4")
        return write_mp4(np.stack(frames), path, fps=20.0 / every)

    def _transcript(self, h: _Episode) -> str:
        from envs.tasks.demo import DemoRecord, demo_events
        from ledger_jax.ledger.transcript import Demonstration, transcribe
        rows = {k: np.concatenate(v, 0) for k, v in h.demo_rows.items()}
        T = len(rows.get("grip", []))
        ep = self._episode_np(h)
        rec = DemoRecord(valid=np.ones(T, bool), length=np.int32(T), front=np.zeros((0,), np.uint8),
                         wrist=np.zeros((0,), np.uint8), front_seg=np.zeros((0,), np.int32), **rows)
        events = demo_events(self.task, ep, rec)
        letter = {s: l for s, l in zip(h.track_slots, h.letters)}
        ev = []
        for e in events:
            if e.get("obj") not in letter:
                continue
            onto = e.get("onto")
            ev.append({**e, "t": int(e["t"]) + 1, "obj": letter[e["obj"]],
                       "onto": letter.get(onto) if onto is not None else None})
        h.demo_rows = None
        return transcribe(Demonstration(objects=dict(zip(h.letters, h.descriptions)), events=ev))

    def _episode_np(self, h: _Episode):
        return jax.device_get(jax.tree.map(lambda x: x[0], self._jit_episodes(
            jnp.asarray([h.seed], jnp.int32), jnp.asarray([h.index], jnp.int32))))

    # -- decisions
    def _request_decisions(self, host, aplanner, st) -> bool:
        """# host: start a decision for every waiting episode that has none in flight. True if any started."""
        from ledger_jax.planner import Decision, Step, build_prompt
        waiting = [i for i in range(self.B) if host[i] is not None and st[0][i] and st[1][i]
                   and st[2][i] == TB.RUNNING and host[i].pending is None and host[i].end_reason is None]
        if not waiting:
            return False
        slots = self.slots
        view = jax.device_get((slots.trk, slots.s.obs.grasped, slots.boundary_t, slots.bnd.dropped))
        for i in waiting:
            self._refresh_tracks(host[i], np.asarray(view[0].obj[i]))
        # A completed step is recorded once per boundary; a release step whose held object slipped
        # out before the release (boundaries: ``dropped``) did not complete and is not recorded.
        for i in waiting:
            h = host[i]
            if h.current is not None:
                from ledger_jax.planner import Completed
                if bool(view[3][i]):
                    h.dropped_steps += 1
                else:
                    h.completed.append(Completed(h.current, int(view[2][i])))
                h.current = None
        # Steps that need no planner call: a carried 'once' plan, or a deferral.
        decide = []
        for i in waiting:
            h = host[i]
            if h.deferred or (self.mode == "once" and h.decisions):
                h.pending = _done_future(None)
            else:
                decide.append(i)
        if not decide:
            return True
        rests_events = jax.device_get(self.tracker.view_batch(slots.trk))   # every slot's, in one call
        oracle = None
        if self.cfg.planner == "oracle":
            subs, objs = jax.device_get(self._jit_oracle(slots.ep, slots.s))
            oracle = (subs, objs)
        decisions = []
        for i in decide:
            h = host[i]
            trk_i = jax.tree.map(lambda x: x[i], view[0])
            memory = self.tracker.memory(trk_i, h.descriptions, h.transcript,
                                         view=jax.tree.map(lambda x: x[i], rests_events))
            gripper = self._gripper(h, np.nonzero(view[1][i])[0])
            letter = {s: l for s, l in zip(h.track_slots, h.letters)}
            remaining = h.plan if self.mode == "carry" else None
            if not h.decisions:
                remaining = None
            prompt = build_prompt(memory, h.completed, remaining, gripper, h.instruction)
            oracle_steps = None
            if oracle is not None:
                sub_i = jax.tree.map(lambda x: x[i], oracle[0])
                text = sg.sentence(sub_i)
                tid = int(sub_i.tid)
                if tid >= 0:
                    from envs import vocab
                    t = vocab.TEMPLATES[tid]
                    objs = [letter.get(int(o)) for o in oracle[1][i] if int(o) >= 0]
                    oracle_steps = [Step(t.action, ",".join(o for o in objs if o) or None, text, t.event)]
                else:
                    oracle_steps = []
            d = Decision(episode_id=i, prompt=prompt, tracked_ids=h.letters, gripper=gripper,
                         oracle_steps=oracle_steps, accounting=h.accounting,
                         image=self._annotated_frame(i, h, trk_i) if self.wants_image else None)
            h.decisions.append({"tick": int(view[2][i]) if h.completed else int(trk_i.t),
                                "prompt_sha": hashlib.sha256(prompt.encode()).hexdigest()[:16]})
            decisions.append(d)
        fut = aplanner.submit(decisions)
        for j, i in enumerate(decide):
            host[i].pending = _index_future(fut, j)
        return True

    def _refresh_tracks(self, h: _Episode, track_obj) -> None:
        """# host: objects discovered after the first frame extend the letters (A, B, ... in track order)."""
        ts = [int(o) for o in track_obj if o >= 0]
        if ts != h.track_slots:
            h.track_slots = ts
            h.letters = TR.SimTracker.letters(len(ts))
            h.descriptions = [h.desc_by_slot[o] for o in ts]

    @property
    def wants_image(self) -> bool:
        """Multimodal backends get the annotated front frame with every decision."""
        return self.cfg.planner in ("openai", "anthropic")

    def _front_rgb(self, xpos, xquat, rgba) -> np.ndarray:
        """# host: one world's front RGB frame (the render is jitted once per runner)."""
        if not hasattr(self, "_jit_render"):
            r = self.env.renderer
            self._jit_render = _jit(lambda xpos, xquat, rgba: r.render(xpos, xquat, rgba, "front")[0])
        return np.asarray(jax.device_get(self._jit_render(xpos, xquat, rgba)))

    def _annotated_frame(self, i: int, h: _Episode, trk_i) -> np.ndarray:
        """# host: slot ``i``'s front frame, rendered now, each tracked object's letter at its track."""
        from envs.render.video import annotate
        s = self.slots.s
        rgb = self._front_rgb(s.phys.xpos[i], s.phys.xquat[i], s.rgba[i])
        n = len(h.letters)
        return annotate(rgb, h.letters, np.asarray(trk_i.position)[:n], valid=np.asarray(trk_i.visible)[:n])

    @staticmethod
    def _gripper(h: _Episode, held_slots) -> Optional[str]:
        """What GRIPPER NOW names: the held object's letter; for an untracked held object (a container
        lifted off a tracked cube), the object of the last completed pick."""
        if not len(held_slots):
            return None
        letter = {s: l for s, l in zip(h.track_slots, h.letters)}
        if int(held_slots[0]) in letter:
            return letter[int(held_slots[0])]
        for c in reversed(h.completed):
            if c.step.action == "pick":
                return c.step.objs[0] if c.step.objs else None
        return None

    def _wait_any(self, host, when=concurrent.futures.FIRST_COMPLETED, timeout: float = 1.0):
        """# host: wait for a pending plan (``when=ALL_COMPLETED``: for all of them)."""
        futs = [h.pending for h in host if h is not None and h.pending is not None]
        if futs:
            concurrent.futures.wait(futs, return_when=when, timeout=timeout)

    def _apply_ready(self, host):
        """# host: apply every plan that has arrived: fill the first step from the live tracks."""
        from ledger_jax.planner import fill_step
        ready = [i for i in range(self.B) if host[i] is not None and host[i].pending is not None
                 and host[i].pending.done()]
        if not ready:
            return
        pos = np.asarray(jax.device_get(self.slots.trk.position))
        mask = np.zeros(self.B, bool)
        subs = {}                                    # slot -> its first step's SubgoalArray (numpy)
        events = np.full(self.B, EVENTS.index("none"), np.int32)
        stop = np.zeros(self.B, bool)
        for i in ready:
            h = host[i]
            fut, h.pending = h.pending, None
            try:
                res = fut.result()
            except Exception as e:  # noqa: BLE001 - a planner crash ends this episode, not the sweep
                h.end_reason = "planner_error"
                h.decisions[-1].update({"status": "planner_error", "errors": [f"{type(e).__name__}: {e}"]})
                stop[i] = True
                continue
            if res is not None:                       # a planner call (None: carried 'once' plan / deferral)
                h.decisions[-1].update({"status": res.status, "reply": res.replies[-1] if res.replies else "",
                                        "replies": len(res.replies), "errors": res.errors,
                                        "plan": [s.to_json() for s in res.steps]})
                if not res.ok:
                    h.end_reason = res.status
                    stop[i] = True
                    continue
                h.plan = list(res.steps)
                if not res.steps:
                    h.deferred = True
            step = h.plan.pop(0) if (h.plan and not h.deferred) else None
            if step is None:
                h.deferred = True
                sentence = ""
                event = "none"
            else:
                positions = {l: pos[i, k] for k, l in enumerate(h.letters)}
                try:
                    sentence = fill_step(step, positions)
                    sub = sg.encode(sentence)
                except Exception as e:  # noqa: BLE001 - an unfillable step is an invalid plan
                    h.end_reason = "invalid_plan"
                    h.decisions[-1].setdefault("errors", []).append(f"fill: {e}")
                    stop[i] = True
                    continue
                subs[i] = sub
                event = step.event
                h.current = step
            if res is not None or step is not None:
                h.decisions[-1].setdefault("subgoal", sentence)
            mask[i] = True
            events[i] = EVENTS.index(event)
            self._on_subgoal(i, sentence, host)
        if stop.any():
            self.slots = self._jit_stop(self.slots, jnp.asarray(stop))
        if mask.any():
            batch = sg.empty_np(self.B)              # empty subgoals, then the filled steps' rows
            leaves = jax.tree.leaves(batch)
            for i, sub in subs.items():
                for dst, src in zip(leaves, jax.tree.leaves(sub)):
                    dst[i] = src
            sub_b = jax.tree.map(jnp.asarray, batch)
            self.slots = self._jit_begin(self.slots, jnp.asarray(mask), sub_b, jnp.asarray(events))

    # -- results
    def _finish(self, host, idx, on_done):
        """# host: record finished episodes and free their slots."""
        slots = self.slots
        st = jax.device_get((slots.s.task.status, slots.s.task.reason, slots.s.task.t, slots.s.task.demo_t,
                             slots.est.n_privileged, slots.n_fallback, slots.ep.difficulty))
        reasons = self.task.reasons
        for i in idx:
            h = host[i]
            status = int(st[0][i])
            if h.end_reason is not None:
                status_name, reason = "fail", h.end_reason
            else:
                status_name = TB.STATUS_NAMES[status]
                reason = reasons[int(st[1][i])] if int(st[1][i]) < len(reasons) else str(int(st[1][i]))
            acc = h.accounting
            on_done({
                "task": self.task.name, "suite": self.task.suite, "split": self.cfg.split, "seed": h.seed,
                "index": h.index, "difficulty": TB.DIFFICULTIES[int(st[6][i])], "status": status_name,
                "reason": reason, "steps": int(st[2][i]), "demo_steps": int(st[3][i]),
                "instruction": h.instruction, "planner": self.cfg.planner, "policy": self.cfg.policy,
                "decision_loop": self.mode, "decisions": h.decisions, "planner_calls": acc.decisions,
                "llm_requests": acc.calls,
                "cache_hits": acc.cache_hits, "tokens_in": acc.tokens_in, "tokens_out": acc.tokens_out,
                "planner_latency_s": round(acc.latency_s, 4), "invalid_replies": acc.invalid,
                "privileged_steps": int(st[4][i]), "fallback_boundaries": int(st[5][i]),
                "dropped_steps": h.dropped_steps,
                "completed": [{"subgoal": c.step.subgoal, "obj": c.step.obj, "t": c.t} for c in h.completed],
                "wall_s": round(time.time() - h.started, 3),
            })
            if h.video:
                self._write_video(h)
            host[i] = None
        mask = np.zeros(self.B, bool)
        mask[idx] = True
        self.slots = self._jit_stop(slots, jnp.asarray(mask))


class RunTiming:
    """# host: where one ``TaskRunner.run`` spent its wall time (reported per task in results.json).

    ``compile_s``: JAX tracing, lowering and XLA compilation (or persistent-cache loads) seen by
    ``jax.monitoring`` while the run was active; ``steady_s`` = wall - compile. ``chunks``: device
    chunks launched; ``slot_steps``: control steps of slots that were runnable when their chunk
    started (the rest of the batch was waiting for a plan, finished or empty). ``device_s``: time
    from launching each chunk until its outputs were ready, compile time taken out (the device's
    share of the steady state); ``host_s`` = steady - device (planner, refills, bookkeeping).
    ``plan_wait_slot_steps``: control steps that episodes sat out, frozen, because their plan had
    not arrived when a chunk started (0 with a local planner: ``Planner.answers_at_once``)."""
    _lock = threading.Lock()
    _active: List["RunTiming"] = []
    _registered = False

    def __init__(self, batch: int):
        self.batch, self.t0 = batch, time.time()
        self.compile_s, self.chunks, self.control_steps, self.slot_steps, self.wall_s = 0.0, 0, 0, 0, 0.0
        self.device_s, self.plan_wait_slot_steps = 0.0, 0
        self.compile_parts: Dict[str, float] = {}
        with RunTiming._lock:
            if not RunTiming._registered:
                jax.monitoring.register_event_duration_secs_listener(RunTiming._listen)
                RunTiming._registered = True
            RunTiming._active.append(self)

    @staticmethod
    def _listen(event: str, duration: float, **_kw) -> None:
        if event.startswith("/jax/core/compile/"):
            part = _COMPILE_PARTS.get(event.rsplit("/", 1)[-1], "other")
            for t in list(RunTiming._active):
                t.compile_s += duration
                t.compile_parts[part] = t.compile_parts.get(part, 0.0) + duration

    def chunk(self, runnable: int, K: int, waited_s: float = 0.0) -> None:
        """One chunk launched with ``runnable`` slots of K steps; ``waited_s``: from its launch to
        its outputs being ready, the compile time of that launch already taken out."""
        self.device_s += max(0.0, waited_s)
        self.chunks += 1
        self.control_steps += K
        self.slot_steps += runnable * K

    def close(self) -> None:
        self.wall_s = time.time() - self.t0
        with RunTiming._lock:
            if self in RunTiming._active:
                RunTiming._active.remove(self)

    def as_dict(self) -> Dict[str, Any]:
        steady = max(self.wall_s - self.compile_s, 1e-9)
        out = {"batch": self.batch, "wall_s": round(self.wall_s, 3), "compile_s": round(self.compile_s, 3),
               "steady_s": round(steady, 3), "chunks": self.chunks, "control_steps": self.control_steps,
               "slot_steps": self.slot_steps,
               "ms_per_control_step": round(1e3 * steady / max(self.control_steps, 1), 3),
               "slot_steps_per_s": round(self.slot_steps / steady, 1),
               "device_s": round(min(self.device_s, steady), 3),
               "host_s": round(max(steady - self.device_s, 0.0), 3),
               "plan_wait_slot_steps": self.plan_wait_slot_steps,
               "compile_parts_s": {k: round(v, 3) for k, v in sorted(self.compile_parts.items())}}
        peak = device_peak_bytes()
        if peak is not None:     # accelerators only: how close this batch came to the memory limit
            out["device_peak_bytes"], out["device_bytes_limit"] = peak
        return out


# JAX's compile events -> the parts of ``compile_s``: Python tracing, lowering to StableHLO, XLA
# (a persistent-cache hit is counted here too: loading the compiled program), and reading traced
# programs from ledger_jax.export_cache.
_COMPILE_PARTS = {"jaxpr_trace_duration": "trace", "jaxpr_to_mlir_module_duration": "lower",
                  "backend_compile_duration": "xla", "ledger_export_load_duration": "export_load"}


def device_peak_bytes():
    """# host: (peak bytes in use, bytes limit) of the first device since the process started, or None
    where the backend keeps no such statistics (CPU)."""
    try:
        st = jax.devices()[0].memory_stats() or {}
    except Exception:          # backends without memory statistics
        return None
    if "peak_bytes_in_use" not in st:
        return None
    return int(st["peak_bytes_in_use"]), int(st.get("bytes_limit", 0))


def _discover(trk: TR.TrackState, cand, frac, found_above) -> TR.TrackState:
    """Objects seen for the first time after the first frame (a cube revealed by a button press)
    get the next free tracks, in slot order; their letters follow the first frame's."""
    nobj = cand.shape[0]
    used = trk.obj >= 0
    tracked = jnp.zeros(nobj + 1, bool).at[jnp.where(used, trk.obj, nobj)].set(True)[:nobj]
    new = cand & ~tracked & (frac >= found_above)
    new_rank = jnp.cumsum(new) - 1
    free_rank = jnp.cumsum(~used) - 1
    slots = jnp.arange(nobj, dtype=jnp.int32)
    hit = (~used)[:, None] & new[None, :] & (new_rank[None, :] == free_rank[:, None])
    take = hit.any(1)
    # Fill free tracks only in order (a track after an unused one never gets an object first).
    take = take & (jnp.cumsum(~take & ~used) == 0)
    obj = jnp.where(take, jnp.sum(jnp.where(hit, slots[None, :], 0), 1), trk.obj).astype(jnp.int32)
    return trk.replace(obj=obj)


def _jit_kw() -> Dict[str, Any]:
    """Cheaper XLA code generation on CPU: compile time dominates CPU sweeps (tens of seconds per
    task), while the step itself barely changes speed (measured on the PickXtimes chunk: 35% less
    compile time, same run time)."""
    if jax.default_backend() == "cpu":
        return {"compiler_options": {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}}
    return {}


def _jit(fn, **kw):
    """``jax.jit`` with ``_jit_kw``'s options."""
    return jax.jit(fn, **kw, **_jit_kw())


def _bcast(mask, leaf):
    return mask.reshape(mask.shape + (1,) * (leaf.ndim - 1))


def _done_future(value) -> concurrent.futures.Future:
    f = concurrent.futures.Future()
    f.set_result(value)
    return f


def _index_future(fut: concurrent.futures.Future, j: int) -> concurrent.futures.Future:
    out = concurrent.futures.Future()

    def cb(f):
        try:
            out.set_result(f.result()[j])
        except Exception as e:  # noqa: BLE001
            out.set_exception(e)
    fut.add_done_callback(cb)
    return out


_RUNNERS: Dict[tuple, TaskRunner] = {}


def runner_class(policy_name: str):
    """The TaskRunner subclass that drives ``policy_name`` (learned policies live in their own module)."""
    if policy_name == "pi05":
        from ledger_jax.harness_pi05 import Pi05Runner
        return Pi05Runner
    return TaskRunner


def run_task(task, cfg, planner, policy, queue, on_done, env=None, should_stop=None,
             timings: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """# host: run the (seed, index) episodes of ``queue`` for one task; returns its timing
    (``RunTiming.as_dict``: wall, compile and steady-state seconds, chunks, slot steps).
    ``timings``: also stored there under the task's name, even when the run is interrupted
    (then with ``"interrupted": True``), so a stopped sweep still reports where its time went.

    Runners (and so their compiled chunks) are cached per task, backend, batch, chunk length,
    split and decision loop, so further seeds or a resumed sweep in the same process reuse them."""
    queue = list(queue)
    n_dev = SH.resolve(getattr(cfg, "devices", 1), cfg.batch)
    B = SH.round_up(min(cfg.batch, len(queue)), n_dev) if queue else cfg.batch
    key = (task.name, cfg.backend, B, n_dev, cfg.chunk, cfg.split, cfg.decision_loop, cfg.planner)
    key = key + (cfg.policy, cfg.checkpoint, cfg.videos > 0, runner_class(cfg.policy).early_exit)
    runner = _RUNNERS.get(key) if env is None else None
    if runner is None:
        runner = runner_class(cfg.policy)(task, dataclasses.replace(cfg, batch=B, devices=n_dev), planner, policy,
                                          env=env)
        if env is None:
            _RUNNERS[key] = runner
    runner.planner, runner.policy, runner.B = planner, policy, B
    runner.cfg = dataclasses.replace(runner.cfg, out=cfg.out, videos=cfg.videos)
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
