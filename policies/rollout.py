"""Run B episodes of a task with the scripted executor: demonstration, then oracle subgoals.

One jitted, vmapped chunk function per task serves the whole episode: the scan body takes
its subgoals from the task's demonstration plan while ``in_demo`` (the demo robot: the plan's
items from ``envs.tasks.demo.next_item``, as in every demonstration), leaves
the demonstration when ``task.demo_steps`` ticks have passed (``Env.end_demo``), and from
then on hands the executor the task's next ground-truth subgoal (``mode="oracle"``: ``env.expert``,
the oracle's subgoal with the pixels filled from the front camera, what the harness's oracle
planner hands over; for a task whose oracle defers to keep a timing, StopCube's press, the
subgoal that timing sets, so recorded data names it) or the empty
subgoal (``mode="privileged"``: the executor's own privileged-expert fallback, counted in
``n_privileged``) whenever the previous step completed. Finished episodes are frozen.
The host loops over chunks of ``chunk`` steps until every episode is decided.

Per-step record for datasets (``Runner(env, states=True)``): each step's record then also holds
what re-renders the frame the episode saw before the step and what the robot did
(``STATE_FIELDS``): ``live`` (the step is a frame of the episode: demonstration or running),
``xpos``/``xquat`` of the bodies the renderer reads (``render_bodies``), the colours ``rgba`` and
``rgba_own`` (they differ from the episode's own ``geom_rgba``), the joints ``q`` and aperture
``grip``, the joint action sent (``joint_action``), the subgoal being executed (``sub_tid``,
``sub_slots``, ``sub_yx``: the oracle's pixels, or for a demonstration step the live pixels of the
objects it names) and ``flags`` (``FLAG_BITS``). ``live_poses=True`` adds every body's pose (``live_xpos``,
``live_xquat``): what a policy's renderer is given (checks of the re-render). ``run(...,
on_chunk=f)`` hands each chunk's record to ``f`` instead of keeping it, while the next chunk runs.

    res = run_episodes("VideoUnmask", indices=range(50), backend="cpu")
    res["status"], res["reason"], res["steps"], res["episodes_per_s"]
"""
from __future__ import annotations

import time
from typing import Dict, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.programs import ProgramCache
from envs.tasks import base
from envs.tasks import subgoal as sg
from envs.tasks.demo import demo_over, next_item
from policies.scripted import Executor

MODES = ("oracle", "privileged")
# bits of the record's ``flags``: a new subgoal began at this step, the executor reported the step
# complete after it, the step came from the privileged expert, an object is held
FLAG_BITS = ("subgoal_start", "step_done", "privileged", "grasping")
STATE_FIELDS = ("live", "xpos", "xquat", "rgba", "rgba_own", "q", "grip", "joint_action", "sub_tid",
                "sub_slots", "sub_yx", "flags")


def render_bodies(renderer) -> np.ndarray:
    """Bodies whose poses ``renderer.render`` reads (its drawn geoms' and its cameras' bodies),
    sorted: the rest of ``xpos``/``xquat`` never reaches a picture."""
    cams = [c.body for c in renderer.cameras.values()]
    return np.unique(np.concatenate([renderer.g_body, np.asarray(cams, np.int32)])).astype(np.int32)


@struct.dataclass
class Carry:
    s: object            # EnvState
    est: object          # ExecState
    plan_i: jax.Array
    demo_len: jax.Array
    mode: jax.Array      # 0 oracle, 1 privileged (after the demonstration)
    fixed: object        # SubgoalArray handed instead of the oracle's when use_fixed (tests, probes)
    use_fixed: jax.Array


class Runner:
    """Compiled episode runner of one ``Env`` (single-episode body, vmapped at ``chunk_fn``)."""

    def __init__(self, env, executor=None, chunk: int = 100, states: bool = False, live_poses: bool = False):
        self.env = env
        self.ex = executor if executor is not None else Executor(env)
        self.chunk = int(chunk)
        self.states = bool(states) or bool(live_poses)
        self.live_poses = bool(live_poses)   # the record also holds every body's pose
        self.bodies = render_bodies(env.renderer)
        self._chunk_fn = jax.jit(jax.vmap(self._chunk))
        self._init_fn = jax.jit(jax.vmap(self.init))
        self._init_fixed_fn = jax.jit(jax.vmap(self.init))

    # ---- single episode (device)
    def init(self, ep, mode, fixed=None) -> Carry:
        s = self.env.reset(ep)
        use = fixed is not None
        return Carry(s=s, est=self.ex.init(s), plan_i=jnp.int32(0), demo_len=jnp.int32(-1),
                     mode=jnp.asarray(mode, jnp.int32), fixed=sg.empty() if fixed is None else fixed,
                     use_fixed=jnp.bool_(use))

    def _body(self, ep, c: Carry, _):
        env, ex, task = self.env, self.ex, self.env.task
        s, est = c.s, c.est
        demo = s.task.in_demo
        running = s.task.status == base.RUNNING
        plan_sub, take_plan, plan_i, count = next_item(env, est, c.plan_i, ep, active=demo)
        orc_sub, _ = env.expert(ep, s)       # the oracle's subgoal, timed by the task where it defers
        roll_sub = jax.tree.map(lambda e, o: jnp.where(c.mode == 1, e, o), sg.empty(), orc_sub)
        roll_sub = jax.tree.map(lambda f, r: jnp.where(c.use_fixed, f, r), c.fixed, roll_sub)
        sub = jax.tree.map(lambda p, r: jnp.where(demo, p, r), plan_sub, roll_sub)
        new = jnp.where(demo, take_plan, est.done & running)
        est = jax.tree.map(lambda a, b: jnp.where(new, a, b), ex.begin(est, sub, s, ep), est)
        action, est = ex.act(est, s)
        s2 = env.step(ep, s, action)
        over = demo & demo_over(env, ep, est, plan_i, count, s2)
        demo_len = jnp.where((c.demo_len < 0) & over, s2.task.demo_t, c.demo_len)
        switch = demo & (s2.task.demo_t >= task.demo_steps)
        s2 = jax.tree.map(lambda a, b: jnp.where(switch, a, b), env.end_demo(ep, s2), s2)
        est = est.replace(done=est.done | switch)
        frozen = ~demo & ~running
        s2 = jax.tree.map(lambda a, b: jnp.where(frozen, a, b), s, s2)
        rec = dict(in_demo=demo, status=s2.task.status, stage=s2.task.stage, tcp_pos=s2.obs.tcp_pos,
                   grip=s2.obs.grip, obj_pos=s2.obs.obj_pos, grasped=s2.obs.grasped,
                   button_depth=s2.obs.button_depth, action=est.cur.action, phase=est.phase)
        demo_len = jnp.where(switch & (demo_len < 0), task.demo_steps, demo_len)
        if self.states:
            rec.update(self._state_record(ep, s, est, new, action, demo | running))
        return c.replace(s=s2, est=est, plan_i=plan_i, demo_len=demo_len), rec

    def _state_record(self, ep, s, est, new, action, live):
        """What re-renders the frame before this step and what was done in it (``STATE_FIELDS``)."""
        env, sub = self.env, est.sub
        # a demonstration step names object slots: its pixels are the live ones of those objects
        named = sub.obj >= 0
        yx = jnp.where(named[:, None], env.pixel_of(s, jnp.maximum(sub.obj, 0)), sub.yx)
        bits = (new, est.done, est.privileged, jnp.any(s.obs.grasped))
        flags = sum(b.astype(jnp.uint8) << i for i, b in enumerate(bits))
        rec = dict(live=live, xpos=s.phys.xpos[self.bodies], xquat=s.phys.xquat[self.bodies], rgba=s.rgba,
                   rgba_own=jnp.any(s.rgba != ep.geom_rgba), q=s.obs.q, grip=s.obs.grip, joint_action=action,
                   sub_tid=sub.tid, sub_slots=sub.slots, sub_yx=yx, flags=flags.astype(jnp.uint8))
        if self.live_poses:
            rec.update(live_xpos=s.phys.xpos, live_xquat=s.phys.xquat)
        return rec

    def _chunk(self, ep, c: Carry):
        return jax.lax.scan(lambda cc, x: self._body(ep, cc, x), c, None, length=self.chunk)

    # ---- batch (host loop over compiled chunks)
    def compile(self, eps, mode: str = "oracle") -> Dict[str, float]:
        """Compile ``run``'s programs for this batch without running an episode (host). With JAX's
        persistent cache on, a later ``run`` of the same batch shape (in any process) loads them
        instead of compiling. Returns the seconds spent initialising and compiling."""
        if mode not in MODES:
            raise ValueError(f"mode: unknown mode {mode!r} (valid: {', '.join(MODES)})")
        t0 = time.time()
        modes = jnp.full((int(np.shape(eps.index)[0]),), MODES.index(mode), jnp.int32)
        c = self._init_fn(eps, modes)
        jax.block_until_ready(c)
        t1 = time.time()
        self._chunk_fn.lower(eps, c).compile()
        return dict(init_s=round(t1 - t0, 2), chunk_compile_s=round(time.time() - t1, 2))

    def run(self, eps, mode: str = "oracle", max_steps: int | None = None, record: bool = False, fixed=None,
            on_chunk=None):
        """Run a batch of episodes (``eps`` batched Episode) to the end. Returns a dict of numpy
        arrays: status, reason, steps, stage, demo_len, n_privileged (+ ``trace`` if record).
        ``on_chunk(rec)`` (host) receives each chunk's record (device arrays, [B, chunk, ...]) while
        the next chunk is already dispatched; it is then not kept in ``trace``."""
        if mode not in MODES:
            raise ValueError(f"mode: unknown mode {mode!r} (valid: {', '.join(MODES)})")
        task = self.env.task
        B = int(np.shape(eps.index)[0])
        total = task.demo_steps + (base.EPISODE_LIMIT if max_steps is None else int(max_steps))
        modes = jnp.full((B,), MODES.index(mode), jnp.int32)
        c = self._init_fn(eps, modes) if fixed is None else self._init_fixed_fn(eps, modes, fixed)
        traces = []
        done_steps = 0
        step = self._chunk_fn(eps, c)
        while done_steps < total:
            c, rec = step
            done_steps += self.chunk
            if on_chunk is not None and done_steps < total:
                step = self._chunk_fn(eps, c)      # dispatched: the device runs it while the host reads rec
            if on_chunk is not None:
                on_chunk(rec)
            elif record:
                traces.append(jax.device_get(rec))
            st = np.asarray(c.s.task.status)
            in_demo = np.asarray(c.s.task.in_demo)
            if not in_demo.any() and (st != base.RUNNING).all():
                break
            if on_chunk is None:
                step = self._chunk_fn(eps, c)
        s = jax.device_get(c.s)
        status = np.asarray(s.task.status).copy()
        if max_steps is not None:
            status = np.where(status == base.RUNNING, base.TIMEOUT, status)
        out = dict(status=status, reason=np.asarray(s.task.reason), steps=np.asarray(s.task.t),
                   stage=np.asarray(s.task.stage), n_stages=np.asarray(eps.n_stages),
                   demo_len=np.asarray(c.demo_len), n_privileged=np.asarray(c.est.n_privileged),
                   difficulty=np.asarray(eps.difficulty), index=np.asarray(eps.index))
        if record:
            out["trace"] = {k: np.concatenate([np.asarray(t[k]) for t in traces], axis=1) for k in traces[0]}
        return out


_RUNNERS = ProgramCache(4)


def cached_runner(task: str, backend: str = "auto", chunk: int = 100, states: bool = False) -> Runner:  # host
    """One compiled Runner per (task, backend, chunk, states), the 4 most recently used kept in this
    process (``envs.programs``: a recording of all 16 tasks would otherwise keep 16)."""
    key = (task, backend, chunk, states)
    runner = _RUNNERS.get(key)
    if runner is None:
        import envs
        runner = _RUNNERS.put(key, Runner(envs.make(task, backend=backend), chunk=chunk, states=states))
    return runner


def run_episodes(task: str, indices: Sequence[int] = range(50), split: str = "test", seed: int = 0,
                 backend: str = "auto", mode: str = "oracle", chunk: int = 100, runner: Runner | None = None,
                 record: bool = False) -> Dict:
    """Host entry point: B episodes of ``task`` with the scripted executor. Adds timing."""
    import envs
    if runner is None:
        runner = Runner(envs.make(task, backend=backend), chunk=chunk)
    env = runner.env
    eps = env.episodes(split, seed, np.asarray(list(indices), np.int32))
    t0 = time.time()
    out = runner.run(eps, mode=mode, record=record)
    out["wall_s"] = time.time() - t0
    out["episodes_per_s"] = len(out["status"]) / out["wall_s"]
    out["success_rate"] = float(np.mean(out["status"] == base.SUCCESS))
    out["reasons"] = [env.task.reasons[int(r)] for r in out["reason"]]
    return out
