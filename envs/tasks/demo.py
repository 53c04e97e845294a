"""The demonstration phase of Video* tasks: scripted, physically simulated, recorded at 20 Hz.

The demonstration robot is the scripted executor driven by the task's privileged plan
(``task.demo_plan``: subgoals naming object slots directly; ``demo_next`` hands it the next item,
``demo_over`` says when plan and live events are done: the one driver every demonstration uses,
here, in the closed loop and in the executor's rollouts); the task's live events
(container reveals, swaps) run inside the same env step. ``run_demo`` scans
``task.demo_steps`` control steps and records the state each step (and, when asked, the
front and wrist frames through ``envs.render``). ``length`` is the tick at which the plan
and the live events were both finished; later ticks are the robot at rest (``valid``).

``demo_events`` (host) turns a record into the event log the transcript reads:
``[{"t": tick, "kind": "grasp"|"place"|"drop"|"press"|"swap"|"lift"|"lower", "obj": slot,
"onto": slot or None}]``.
"""
from __future__ import annotations

from typing import Dict, List

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.tasks import base


@struct.dataclass
class DemoRecord:
    q: jax.Array               # f32[T, 7]
    grip: jax.Array            # f32[T]
    tcp_pos: jax.Array         # f32[T, 3]
    obj_pos: jax.Array         # f32[T, nobj, 3]
    obj_quat: jax.Array        # f32[T, nobj, 4]
    grasped: jax.Array         # bool[T, nobj]
    button_depth: jax.Array    # f32[T, nbutton]
    valid: jax.Array           # bool[T]: tick <= length
    length: jax.Array          # int32: ticks until the demonstration was over
    front: jax.Array           # uint8[T, H, W, 3] (shape [0] when frames were not asked for)
    wrist: jax.Array
    front_seg: jax.Array       # int32[T, H, W] (shape [0] without frames)


def next_item(env, est, i, ep, active=True):
    """The demonstration plan's next item for the robot whose executor state is ``est``: item ``i``
    is taken once the previous one is done (``est.done``), while ``active`` and items are left.
    Returns (subgoal, taken, next index, items in the plan). Single episode."""
    plan, count = env.task.demo_plan(ep)
    take = active & est.done & (i < count)
    sub = jax.tree.map(lambda p: p[jnp.minimum(i, plan.tid.shape[0] - 1)], plan)
    return sub, take, i + take.astype(jnp.int32), count


def demo_next(env, executor, est, i, s, ep, active=True):
    """The demonstration driver: ``executor`` (the scripted executor's ``begin(est, subgoal, state)``)
    is handed the plan's next item when ``next_item`` takes one. Returns (executor state, next
    index, items in the plan)."""
    sub, take, i, count = next_item(env, est, i, ep, active)
    est = jax.tree.map(lambda a, b: jnp.where(take, a, b), executor.begin(est, sub, s), est)
    return est, i, count


def demo_over(env, ep, est, i, count, s):
    """The plan is done (every item taken, the last one finished) and so are the task's live events
    (``s``: the state after the step)."""
    return (i >= count) & est.done & env.task.demo_finished(ep, s.task, s.obs)


def run_demo(env, ep, s, executor, frames: bool = False, steps: int | None = None):
    """(EnvState after the demonstration, DemoRecord). Single episode; vmap at the call site.
    ``executor``: the demonstration robot (the scripted executor, ``policies.scripted.Executor``).
    ``steps`` shortens the scan (tests); the state is then left in the demonstration phase."""
    task = env.task
    est = executor.init(s)

    def body(carry, _):
        s, est, i, length = carry
        est, i, count = demo_next(env, executor, est, i, s, ep)
        action, est = executor.act(est, s)
        s = env.step(ep, s, action)
        over = demo_over(env, ep, est, i, count, s)
        length = jnp.where((length < 0) & over, s.task.demo_t, length)
        o = s.obs
        rec = dict(q=o.q, grip=o.grip, tcp_pos=o.tcp_pos, obj_pos=o.obj_pos, obj_quat=o.obj_quat,
                   grasped=o.grasped, button_depth=o.button_depth)
        if frames:
            r = env.renderer
            rgb, _, seg = r.render(s.phys.xpos, s.phys.xquat, s.rgba, "front")
            wrgb, _, _ = r.render(s.phys.xpos, s.phys.xquat, s.rgba, "wrist")
            rec.update(front=rgb, wrist=wrgb, front_seg=seg)
        return (s, est, i, length), rec

    T = task.demo_steps if steps is None else int(steps)
    (s, est, i, length), rec = jax.lax.scan(body, (s, est, jnp.int32(0), jnp.int32(-1)), None, length=T)
    length = jnp.where(length < 0, T, length)
    empty = jnp.zeros((0,), jnp.uint8)
    record = DemoRecord(valid=jnp.arange(1, T + 1) <= length, length=length,
                        front=rec.pop("front", empty), wrist=rec.pop("wrist", empty),
                        front_seg=rec.pop("front_seg", jnp.zeros((0,), jnp.int32)), **rec)
    return (env.end_demo(ep, s) if steps is None else s), record


def demo_events(task, ep, rec: DemoRecord) -> List[Dict]:  # host
    """Event log of one (numpy) demonstration record, in tick order."""
    ep = jax.tree.map(np.asarray, ep)
    rec = jax.tree.map(np.asarray, rec)
    scene = task.scene
    T = int(rec.length)
    out: List[Dict] = []
    g = rec.grasped[:T]
    kinds = scene.obj_kind
    for t in range(1, T):
        for o in np.nonzero(g[t] & ~g[t - 1])[0]:
            out.append({"t": t, "kind": "grasp", "obj": int(o), "onto": None})
        for o in np.nonzero(~g[t] & g[t - 1])[0]:
            onto = _support(task, ep, rec, t, int(o))
            out.append({"t": t, "kind": "place" if onto is not None else "drop", "obj": int(o), "onto": onto})
    d = rec.button_depth[:T]
    for k in range(d.shape[1] if d.ndim == 2 else 0):
        up = (d[1:, k] > base.PRESS_DEPTH) & (d[:-1, k] <= base.PRESS_DEPTH)
        for t in np.nonzero(up)[0] + 1:
            out.append({"t": int(t), "kind": "press", "obj": int(scene.button_obj[k]), "onto": None})
    out += task.scheduled_events(ep, T) if hasattr(task, "scheduled_events") else []
    out.sort(key=lambda e: (e["t"], e["kind"]))
    del kinds
    return out


def _support(task, ep, rec, t, o):
    """Slot the released object ``o`` came to rest on (a target, or a cube below), else None."""
    scene = task.scene
    settle = min(t + 15, int(rec.length) - 1)
    p = rec.obj_pos[settle, o]
    best, best_d = None, base.PLACE_XY
    for j in range(scene.nobj):
        if j == o or not bool(ep.obj_active[j]) or scene.obj_kind[j] not in ("target", "cube", "bin", "container"):
            continue
        dxy = float(np.linalg.norm(rec.obj_pos[settle, j, :2] - p[:2]))
        below = rec.obj_pos[settle, j, 2] <= p[2] + 1e-3
        if dxy < best_d and below and scene.obj_kind[j] != scene.obj_kind[o] or (
                dxy < best_d and scene.obj_kind[j] == "cube" and p[2] > 0.05):
            best, best_d = j, dxy
    return best
