"""The closed loop's device part: the slot state and the pure functions the runner jits.

Every function below is written for ONE episode slot, or vmaps that over the B slots at one
named edge (``chunk``, ``begin``); the runner binds the static ``Loop`` (functools.partial) and
jits each as one program (``ledger_jax.harness.scheduler``):

  ``fresh(loop, ep, cand, key) -> Slot``   a new episode: reset, the policy's state, first-frame
                                            enumeration of the tracked objects, boundary detector
  ``step(loop, sl, i) -> (Slot, record)``   one 20 Hz control step (``i``: the chunk's step index,
                                            not batched): the demonstration robot
                                            (Video* tasks; ``envs.tasks.demo.demo_next``) or the policy acts -> physics substeps +
                                            live events + checks -> perception (tracks, ledger) ->
                                            step-boundary detection. A slot that waits for a decision,
                                            or is finished, is frozen (its state is not advanced), so
                                            what the planner takes in wall time never changes an
                                            episode's outcome. A perception that sees every k-th
                                            step observes on chunk steps ``i % k == 0``; a slot steps
                                            only on the chunk steps in phase with its own tick
                                            (``(i - trk.t) % k == 0``, else frozen), so every
                                            episode is observed at ticks 0, k, 2k, ... whatever
                                            chunk it runs in and whatever its neighbours do.
  ``chunk(loop, slots, stop_after)``        ``step`` for all slots, up to K control steps (``while_loop``)
  ``begin(loop, slots, mask, subgoals, events)``  hand the masked slots their step's subgoal and the
                                            event that ends it; ``stop``, ``select``: slot masks.

A step boundary is confirmed when the detector reports the awaited event and the policy's step is
over (``done``); with a policy that ``reports_done``, also ``EXEC_DONE_FALLBACK`` steps after it
finished when no event came (counted per episode: ``n_fallback``).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Dict

import jax
import jax.numpy as jnp
from flax import struct

from envs.tasks import base as TB
from envs.tasks.demo import demo_next, demo_over
from ledger_jax import sharding as SH
from ledger_jax.ledger import boundaries as BD
from ledger_jax.ledger import tracker as TR

EXEC_DONE_FALLBACK = 20      # control steps after the policy finished its step with no boundary event
EXIT_DIV = 8                 # early exit: a chunk ends once 1 / EXIT_DIV of its running slots stopped
RENDER_OPT_MIN_BATCH = 8     # CPU: rendering programs of at least this batch compile at XLA level 1 (``jit_options``)


@struct.dataclass
class Slot:
    """One episode slot (batched over B at the edge)."""
    ep: Any                  # envs.tasks.base.Episode
    s: Any                   # envs.tasks.env.EnvState
    pol: Any                 # the policy's state (policies.base); the scripted executor's ExecState
    demo: Any                # the demonstration robot's ExecState (None: the policy plays it, ``Loop.shared``)
    trk: TR.TrackState       # the ledger's tracks (perception)
    seen: Any                # perception's own per-episode state (``SimPerception``: reference colours, candidates)
    bnd: BD.BoundaryState
    active: jax.Array        # bool: holds a live episode
    waiting: jax.Array       # bool: frozen until a decision is applied
    boundary_t: jax.Array    # int32: ledger tick of the last confirmed boundary
    demo_i: jax.Array        # int32: next item of the demonstration plan
    since_done: jax.Array    # int32: steps since the policy finished without a boundary event
    n_fallback: jax.Array    # int32: boundaries confirmed by the fallback


@dataclasses.dataclass(frozen=True, eq=False)
class Loop:
    """The static parts of one task's closed loop (the device functions' first argument)."""
    env: Any                 # envs.tasks.env.Env
    policy: Any              # a bound policy (policies.base)
    perception: Any          # ledger_jax.harness.perception: SimPerception or PixelPerception
    demo_ex: Any             # the scripted Executor that plays demonstrations
    K: int                   # control steps per chunk
    record_video: bool
    demo_frames: bool = False  # the demonstration's world poses are recorded (a video captioner's frames)
    bcfg: BD.BoundaryConfig = BD.BoundaryConfig()
    track_after: bool = False  # the tracker runs after the chunk (``track``), over the poses the chunk records

    @property
    def task(self):
        return self.env.task

    @property
    def shared(self) -> bool:
        """The policy is the scripted executor and plays the demonstration with its own state."""
        return self.policy.executor is not None

    @property
    def early_exit(self) -> bool:
        return bool(self.policy.early_exit)


def _where(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def _bcast(mask, leaf):
    return mask.reshape(mask.shape + (1,) * (leaf.ndim - 1))


# ----------------------------------------------------------------------------- single slot
def fresh(loop: Loop, ep, cand, key) -> Slot:
    s = loop.env.reset(ep)
    trk, seen = loop.perception.init(ep, s, cand, key)
    bnd = BD.boundary_init(loop.bcfg, s.obs.grip, s.obs.tcp_pos)
    demo = loop.demo_ex.init(s) if (loop.task.has_demo and not loop.shared) else None
    z = jnp.int32(0)
    return Slot(ep=ep, s=s, pol=loop.policy.init(ep, s), demo=demo, trk=trk, seen=seen, bnd=bnd,
                active=jnp.bool_(True), waiting=~s.task.in_demo, boundary_t=z, demo_i=z, since_done=z, n_fallback=z)


def step(loop: Loop, sl: Slot, i=0):
    env, task, policy = loop.env, loop.task, loop.policy
    every = int(loop.perception.every)
    s, ep = sl.s, sl.ep
    in_demo = s.task.in_demo
    pol, demo, demo_i = sl.pol, sl.demo, sl.demo_i
    if task.has_demo and loop.shared:          # one executor step serves the demonstration and the rollout
        pol, demo_i, count = demo_next(env, loop.demo_ex, pol, demo_i, s, ep, active=in_demo)
        action, pol, done = policy.act(pol, s, ep)
        robot = pol
    elif task.has_demo:
        demo, demo_i, count = demo_next(env, loop.demo_ex, demo, demo_i, s, ep, active=in_demo)
        demo_action, demo = loop.demo_ex.act(demo, s, ep)
        action, pol, done = policy.act(pol, s, ep)
        action = jnp.where(in_demo, demo_action, action)
        robot = demo
    else:
        action, pol, done = policy.act(pol, s, ep)
    s2 = env.step(ep, s, action)
    if task.has_demo:
        over = in_demo & (demo_over(env, ep, robot, demo_i, count, s2) | (s2.task.demo_t >= task.demo_steps))
        s2 = _where(over, env.end_demo(ep, s2), s2)
    else:
        over = jnp.bool_(False)
    if loop.track_after:     # only the clock inside the chunk; ``track`` runs the tracker afterwards
        trk = sl.trk.replace(t=sl.trk.t + 1)
    else:
        trk = loop.perception.step(sl.trk, sl.seen, ep, s2, (i % every) == 0)
    bnd, _ = BD.boundary_step(loop.bcfg, sl.bnd, s2.obs.grip, s2.obs.tcp_pos)
    rollout = ~in_demo
    since = jnp.where(rollout & done & ~bnd.done, sl.since_done + 1, 0)
    by_event = rollout & bnd.done & done
    by_fallback = rollout & (since >= EXEC_DONE_FALLBACK) & bool(policy.reports_done)
    boundary = by_event | by_fallback
    new = sl.replace(s=s2, pol=pol, demo=demo, trk=trk, bnd=bnd, demo_i=demo_i, since_done=since,
                     waiting=over | boundary,
                     boundary_t=jnp.where(boundary, trk.t, sl.boundary_t),
                     n_fallback=sl.n_fallback + (by_fallback & ~by_event))
    frozen = ~sl.active | sl.waiting | (s.task.status != TB.RUNNING)
    if every > 1:
        frozen = frozen | ((i - sl.trk.t) % every != 0)
    out = _where(frozen, sl, new)
    return out, record(loop, sl, out, frozen)


def record(loop: Loop, sl: Slot, out: Slot, frozen) -> Dict[str, Any]:
    """The chunk's per-step record of one slot: the observation before the step (kept for
    demonstration transcripts) and, with videos, the frame state after it. A perception whose
    tracks are not object slots adds the tracks and the objects' image positions (the transcript
    names objects by the track drawn nearest); ``demo_frames`` adds the world poses."""
    o = sl.s.obs
    rec = dict(in_demo=sl.s.task.in_demo & ~frozen, q=o.q, grip=o.grip, tcp_pos=o.tcp_pos, obj_pos=o.obj_pos,
               obj_quat=o.obj_quat, grasped=o.grasped, button_depth=o.button_depth)
    if not loop.perception.by_slot:
        centre = o.obj_pos + jnp.array([0.0, 0.0, 1.0]) * jnp.asarray(loop.env.vis_z)[:, None]
        rec["obj_xy"] = loop.env.renderer.project(centre, "front", sl.s.phys.xpos, sl.s.phys.xquat)
    if loop.demo_frames or not loop.perception.by_slot:
        rec.update(trk_xy=sl.trk.position, trk_ok=sl.trk.visible)
    if loop.demo_frames:
        rec.update(xpos=sl.s.phys.xpos, xquat=sl.s.phys.xquat, rgba=sl.s.rgba)
    if loop.track_after:     # what ``track`` needs: the poses after the step, where the slot stepped
        rec["obs"] = dict(stepped=~frozen, xpos=out.s.phys.xpos, xquat=out.s.phys.xquat, rgba=out.s.rgba)
    if loop.record_video:
        rec["video"] = dict(stepped=~frozen, xpos=out.s.phys.xpos, xquat=out.s.phys.xquat, rgba=out.s.rgba,
                            pos=out.trk.position, vis=out.trk.visible, cov=out.trk.covered_since)
    return rec


def running(sl: Slot):
    return sl.active & ~sl.waiting & (sl.s.task.status == TB.RUNNING)


# ----------------------------------------------------------------------------- batched units
def chunk(loop: Loop, slots: Slot, stop_after):
    """Up to K control steps of every slot (``while_loop``); returns (slots, record [K, B, ...],
    steps taken). With ``early_exit`` the chunk ends as soon as ``stop_after`` of the slots that
    were running at its start have stopped (a step boundary or the episode's end), or none is
    running, so the host serves them at once instead of leaving them frozen for the rest of
    the chunk. Record rows past the steps taken are zeros (``in_demo`` / ``stepped`` False).
    Waiting slots are frozen either way, so where a chunk ends never changes an episode."""
    def one(sl, i):
        return jax.vmap(lambda x: step(loop, x, i))(sl)
    # The record's shapes without tracing the step twice (a frozen record of the input slots).
    rec_shape = jax.eval_shape(jax.vmap(lambda sl: record(loop, sl, sl, jnp.bool_(True))), slots)
    rec0 = jax.tree.map(lambda x: jnp.zeros((loop.K,) + x.shape, x.dtype), rec_shape)
    r0 = running(slots)

    def body(c):
        i, sl, rec, _ = c
        sl, r = one(sl, i)
        rec = jax.tree.map(lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x, i, 0), rec, r)
        now = running(sl)
        # Over every device's block (shard_map): all devices stop at the same step.
        stopped = jax.lax.psum(jnp.sum(r0 & ~now, dtype=jnp.int32), SH.AXIS)
        left = jax.lax.psum(jnp.sum(now, dtype=jnp.int32), SH.AXIS)
        go = ((stopped < stop_after) & (left > 0)) if loop.early_exit else jnp.bool_(True)
        return i + 1, sl, rec, go

    n, slots, rec, _ = jax.lax.while_loop(lambda c: (c[0] < loop.K) & c[3], body,
                                          (jnp.int32(0), slots, rec0, jnp.bool_(True)))
    return slots, rec, n


def track(loop: Loop, slots: Slot, rec, n):
    """The tracker over a chunk that ran with ``track_after``: per chunk step k < n, every slot's
    ``perception.step`` on the frame of the poses the chunk recorded (observation steps, ``k % every
    == 0``) or its ``skip``, kept where the slot stepped, as the chunk would have done. Returns the
    slots with their tracks and the record with its track columns filled in."""
    per = loop.perception
    every = int(per.every)
    obs = rec.pop("obs")
    trk0 = slots.trk.replace(t=slots.trk.t - jnp.sum(obs["stepped"] & (jnp.arange(loop.K) < n)[:, None], 0,
                                                      dtype=slots.trk.t.dtype))

    def body(trk, k):
        o = jax.tree.map(lambda x: x[k], obs)
        frames = lambda: jax.vmap(lambda t, p, q, c: per.tracker.step(t, per.frame(p, q, c, t.key, t.t)))(
            trk, o["xpos"], o["xquat"], o["rgba"])
        new = jax.lax.cond(k % every == 0, frames, lambda: jax.vmap(per.tracker.skip)(trk))
        keep = o["stepped"] & (k < n)
        out = jax.tree.map(lambda a, b: jnp.where(_bcast(keep, a), a, b), new, trk)
        return out, (trk.position, trk.visible, out.position, out.visible, out.covered_since)
    trk, (pre_p, pre_v, pos, vis, cov) = jax.lax.scan(body, trk0, jnp.arange(loop.K))
    if "trk_xy" in rec:
        rec.update(trk_xy=pre_p, trk_ok=pre_v)
    if loop.record_video:
        rec["video"].update(pos=pos, vis=vis, cov=cov)
    return slots.replace(trk=trk), rec


def select(mask, new: Slot, slots: Slot) -> Slot:
    """Slots where ``mask`` from ``new`` (fresh episodes), the rest unchanged."""
    return jax.tree.map(lambda a, b: jnp.where(_bcast(mask, a), a, b), new, slots)


def begin(loop: Loop, slots: Slot, mask, subgoals, events) -> Slot:
    def one(sl, sub, ev):
        pol = loop.policy.begin(sl.pol, sub, sl.s, sl.ep)
        bnd = BD.begin_step(sl.bnd, ev)
        return sl.replace(pol=pol, bnd=bnd, waiting=jnp.bool_(False), since_done=jnp.int32(0))
    return select(mask, jax.vmap(one)(slots, subgoals, events), slots)


def stop(slots: Slot, mask) -> Slot:
    return slots.replace(active=slots.active & ~mask)


def privileged_steps(loop: Loop, slots: Slot):
    """int32[B]: the policy's privileged steps per slot (the episode record's ``privileged_steps``)."""
    return jax.vmap(loop.policy.privileged_steps)(slots.pol)


def jit_options(renders: bool = False) -> Dict[str, Any]:
    """Cheaper XLA code generation on CPU: compile time dominates CPU sweeps (tens of seconds per
    task), while the step itself barely changes speed (measured on the PickXtimes chunk: 35% less
    compile time, same run time); neither changes a result. XLA's classic fusion emitters
    (``xla_cpu_use_fusion_emitters=False``) would halve the XLA time again but change episodes
    (docs/STARTUP.md), so they are not used. ``renders``: the program renders frames (pixel
    perception) for enough worlds that level 1 pays: the renderer runs about 3x faster at level 1,
    but a whole closed-loop chunk compiles about 50 s longer (measured on the 2-core CPU: RouteStick
    and VideoUnmask, 2 episodes each: 110-135 s against 59-63 s compiling, the renders of 2 x 1300
    steps 21 s against 58 s; docs/PERCEPTION.md), so the runner asks for it from a batch of
    ``RENDER_OPT_MIN_BATCH``."""
    if jax.default_backend() == "cpu":
        return {"compiler_options": {"xla_backend_optimization_level": 1 if renders else 0,
                                     "xla_llvm_disable_expensive_passes": True}}
    return {}


def jit(fn, renders: bool = False, **kw):
    """``jax.jit`` with ``jit_options``."""
    return jax.jit(fn, **kw, **jit_options(renders))

