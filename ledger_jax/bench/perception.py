"""Pixel perception's cost and what its settings change: ``python -m ledger_jax.bench perception ...``.

Speed (always): per frame size in ``--res`` (``128ns``: without shadow rays) and observation period in
``--every``, one jitted program
of ``--steps`` control steps over ``--worlds`` episodes of ``--task`` (poses from C MuJoCo
kinematics at each episode's start, nudged every step so nothing is hoisted out of the loop): the
front render plus relabelling (``Perception.frame``) and the pixel tracker's step, run only on every
k-th step (``lax.cond`` on the loop counter, so skipped steps cost nothing but ``PixelTracker.skip``).
Reports frames/s (world-steps per second, compile excluded, the fastest of ``REPEATS`` runs) and the
compile seconds, of the render alone, the tracker alone (on rendered frames) and both.

Accuracy (``--accuracy TASK:INDEX,...``): each episode runs its demonstration and the oracle's
subgoals (scripted executor) for ``--accuracy-steps`` control steps, rendering the front frame at
every size of ``--res``; the tracker then runs on those frames at each (size, period). Per track:
the share of frames where its ledger position lies within near_px of where the truth says it should
be (the object's own image position, or its cover's while a container sits over it), and whether it
is right over the last 20 frames. ``--json``: one JSON object as the last line.
"""
from __future__ import annotations

import argparse
import json
import time
from typing import Dict, List, Sequence

import numpy as np

NEAR_PX = 12.8
REPEATS = 3


def _ints(text: str) -> List[int]:
    return [int(v) for v in text.replace(",", " ").split()]


def _frames(text: str) -> List[tuple]:
    """'256,128,128ns' -> [(256, True), (128, True), (128, False)]: a size, 'ns' for no shadow rays."""
    out = []
    for v in text.replace(",", " ").split():
        shadows = not v.endswith("ns")
        out.append((int(v[:-2] if not shadows else v), shadows))
    return out


def _name(size: int, shadows: bool) -> str:
    return f"{size}" + ("" if shadows else "ns")


def speed(task_name: str, worlds: int, steps: int, res: int, every: int, shadows: bool = True) -> Dict[str, float]:  # host
    import jax
    import jax.numpy as jnp

    import envs
    from ledger_jax.ledger import pixel_tracker as PT
    from ledger_jax.ledger.perception import Perception, frame_key, kinematic_poses
    task = envs.TASKS[task_name]
    scene = task.scene
    eps = jax.device_get(jax.jit(jax.vmap(lambda i: task.episode("test", 7, i)))(jnp.arange(worlds)))
    xp, xq = zip(*(kinematic_poses(scene, eps.obj_pos[w][None], eps.obj_quat[w][None], eps.obj_active[w])
                   for w in range(worlds)))
    xp, xq = jnp.asarray(np.concatenate(xp)), jnp.asarray(np.concatenate(xq))
    rgba = jnp.asarray(eps.geom_rgba)
    per = Perception.from_scene(scene, res=res, shadows=shadows)
    trk = PT.PixelTracker.from_perception(per, PT.PixelTrackerConfig(every=every), n_tracks=min(26, scene.nobj))
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(worlds))
    nudge = jnp.zeros_like(xp).at[:, :, 2].set(1e-7)

    def frames(i):
        return jax.vmap(per.frame)(xp + i * nudge, xq, rgba, jax.vmap(lambda k: frame_key(k, i))(keys))
    f0 = jax.jit(frames)(0)
    st0 = jax.jit(jax.vmap(trk.init))(f0, keys)

    def render_only(st):
        def body(i, acc):
            f = frames(i)
            return acc + jnp.sum(f.inst[:, ::17, ::17]) + jnp.sum(f.rgb[:, ::19, ::19, 0])
        return jax.lax.fori_loop(0, steps, body, jnp.int32(0))

    fr = [jax.device_get(jax.jit(frames)(i)) for i in range(2)]      # the tracker alone alternates two frames

    def track_only(st):
        def body(i, st):
            f = jax.tree.map(lambda a, b: jnp.where(i % 2 == 0, a, b), *[jax.tree.map(jnp.asarray, x) for x in fr])
            return jax.lax.cond(i % every == 0, lambda: jax.vmap(trk.step)(st, f), lambda: jax.vmap(trk.skip)(st))
        return jax.lax.fori_loop(0, steps, body, st)

    def both(st):
        def body(i, st):
            return jax.lax.cond(i % every == 0, lambda: jax.vmap(trk.step)(st, frames(i)), lambda: jax.vmap(trk.skip)(st))
        return jax.lax.fori_loop(0, steps, body, st)
    out = {}
    for name, fn in (("render", render_only), ("tracker", track_only), ("render_and_tracker", both)):
        if name == "render" and every != 1:
            continue
        jf = jax.jit(fn)
        t0 = time.time()
        comp = jf.lower(st0).compile()
        out[f"{name}_compile_s"] = round(time.time() - t0, 2)
        jax.block_until_ready(comp(st0))
        best = np.inf
        for _ in range(REPEATS):                 # the fastest of a few: the machine may be shared
            t0 = time.time()
            jax.block_until_ready(comp(st0))
            best = min(best, time.time() - t0)
        out[f"{name}_frames_per_s"] = round(worlds * steps / best, 1)
    return out


# --------------------------------------------------------------------------- accuracy
def rollout_frames(task_name: str, index: int, steps: int, frames: Sequence[tuple], seed: int = 7):  # host
    """The demonstration then the oracle's subgoals for ``steps`` control steps: per step (after it)
    the front frame and segmentation of each (size, shadows), the objects' image positions and poses."""
    import jax
    import jax.numpy as jnp

    import envs
    from envs.render import RenderConfig, Renderer
    from policies.scripted import Executor
    env = envs.make(task_name, backend="cpu")
    task, ex = env.task, Executor(env)
    rends = {_name(s, sh): (env.renderer if (s, sh) == (env.renderer.width, True) else
                            Renderer(env.scene, RenderConfig(width=s, height=s, tile=16, shadows=sh)))
             for s, sh in frames}
    ep = env.episode("test", seed, index)

    def shoot(s):
        out = {}
        for size, r in rends.items():
            rgb, _, seg = r.render(s.phys.xpos, s.phys.xquat, s.rgba, "front")
            out[f"rgb{size}"], out[f"seg{size}"] = rgb, seg
        centre = s.obs.obj_pos + jnp.array([0.0, 0.0, 1.0]) * jnp.asarray(env.vis_z)[:, None]
        out["xy"] = env.renderer.project(centre, "front", s.phys.xpos, s.phys.xquat)
        out["obj_pos"] = s.obs.obj_pos
        return out

    def body(c, _):
        s, est, i = c
        in_demo = s.task.in_demo
        orc, _ = env.oracle(ep, s)
        if task.has_demo:
            plan, count = task.demo_plan(ep)
            take = in_demo & est.done & (i < count)
            nxt = jax.tree.map(lambda p: p[jnp.minimum(i, p.shape[0] - 1)], plan)
            sub = jax.tree.map(lambda a, b: jnp.where(in_demo, a, b), nxt, orc)
        else:
            take, sub = jnp.bool_(False), orc
        new = jnp.where(in_demo, take, est.done)
        est = jax.tree.map(lambda a, b: jnp.where(new, a, b), ex.begin(est, sub, s, ep), est)
        a, est = ex.act(est, s)
        s2 = env.step(ep, s, a)
        if task.has_demo:
            over = in_demo & (s2.task.demo_t >= task.demo_steps)
            s2 = jax.tree.map(lambda x, y: jnp.where(over, x, y), env.end_demo(ep, s2), s2)
            est = est.replace(done=est.done | over)
        return (s2, est, i + take.astype(jnp.int32)), shoot(s2)

    @jax.jit
    def run(ep):
        s = env.reset(ep)
        first = shoot(s)
        _, rec = jax.lax.scan(body, (s, ex.init(s), jnp.int32(0)), None, length=steps)
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rec)
    rec = jax.device_get(run(ep))
    ep = jax.device_get(ep)
    return env, ep, rec


def truth_positions(scene, ep, rec) -> np.ndarray:  # host
    """[T, nobj, 2]: where each object's ledger position should be: its own image position, or its
    cover's while a container stands over it (within 3 cm, not below it)."""
    xy, op, kinds = rec["xy"], rec["obj_pos"], list(scene.obj_kind)
    act = np.asarray(ep.obj_active)
    out = xy.copy()
    conts = [j for j, k in enumerate(kinds) if k == "container" and act[j]]
    for i, k in enumerate(kinds):
        if k != "cube" or not act[i]:
            continue
        for j in conts:
            under = (np.linalg.norm(op[:, i, :2] - op[:, j, :2], axis=-1) < 0.03) & (op[:, j, 2] < op[:, i, 2] + 0.02)
            out[under, i] = xy[under, j]
    return out


def track_accuracy(env, ep, rec, size: int, every: int, shadows: bool = True) -> Dict[str, float]:  # host
    import jax
    import jax.numpy as jnp

    from ledger_jax.ledger import pixel_tracker as PT
    from ledger_jax.ledger.perception import Perception, frame_key
    per = Perception.from_scene(env.scene, res=size, renderer=env.renderer, shadows=shadows)
    trk = PT.PixelTracker.from_perception(per, PT.PixelTrackerConfig(every=every), n_tracks=min(26, env.scene.nobj))
    key = jax.random.PRNGKey(int(ep.index))
    name = _name(size, shadows)
    rgb, seg = jnp.asarray(rec[f"rgb{name}"]), jnp.asarray(rec[f"seg{name}"])

    @jax.jit
    def go(rgb, seg):
        st = trk.init(per.from_seg(rgb[0], seg[0], frame_key(key, 0)), key)

        def body(st, x):
            t, r, s = x
            st = jax.lax.cond(t % every == 0, lambda: trk.step(st, per.from_seg(r, s, frame_key(key, t))),
                              lambda: trk.skip(st))
            return st, (st.position, st.visible)
        return jax.lax.scan(body, st, (jnp.arange(1, rgb.shape[0]), rgb[1:], seg[1:]))
    t0 = time.time()
    st, (pos, vis) = jax.device_get(go(rgb, seg))
    wall = time.time() - t0
    truth = truth_positions(env.scene, ep, rec)[1:]
    act = np.asarray(ep.obj_active)
    n = int(np.sum(np.asarray(st.obj) >= 0))
    right, end = [], []
    for k in range(n):
        v = np.flatnonzero(vis[:, k])
        t0_ = v[0] if len(v) else 0
        d = np.linalg.norm(truth[t0_] - pos[t0_, k], axis=-1)
        d[~act] = np.inf
        o = int(np.argmin(d))                      # the object the track began on
        ok = (np.linalg.norm(pos[:, k] - truth[:, o], axis=-1) < NEAR_PX) | ~vis[:, k]
        right.append(float(ok.mean()))
        end.append(bool(ok[-20:].all()))
    return {"tracks": n, "frames_right": float(np.mean(right)) if right else float("nan"),
            "tracks_right_at_end": int(sum(end)), "wall_s": round(wall, 2)}


def main(argv=None) -> int:  # host
    p = argparse.ArgumentParser(prog="python -m ledger_jax.bench perception", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="VideoUnmaskSwap")
    p.add_argument("--worlds", type=int, default=16)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--res", default="256,128", help="frame sizes (square); 'ns' after one: no shadow rays (128ns)")
    p.add_argument("--every", default="1,2,4", help="observation periods (control steps)")
    p.add_argument("--accuracy", default="", help="TASK:INDEX,... episodes for the accuracy comparison")
    p.add_argument("--accuracy-steps", type=int, default=450)
    p.add_argument("--no-speed", action="store_true")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    import envs
    frames, periods = _frames(a.res), _ints(a.every)
    for name in [a.task] + [e.split(":")[0] for e in a.accuracy.split(",") if e]:
        if name not in envs.TASKS:
            import difflib
            close = difflib.get_close_matches(name, list(envs.TASKS), n=1)
            raise SystemExit(f"error: unknown task {name!r}" + (f"; did you mean {close[0]!r}?" if close else ""))
    result: Dict[str, object] = {"task": a.task, "worlds": a.worlds, "steps": a.steps, "speed": [], "accuracy": []}
    if not a.no_speed:
        for size, sh in frames:
            for k in periods:
                row = {"res": _name(size, sh), "every": k, **speed(a.task, a.worlds, a.steps, size, k, sh)}
                result["speed"].append(row)
                print(f"speed res {row['res']} every {k}: " + ", ".join(f"{x} {y}" for x, y in row.items()
                                                                      if x not in ("res", "every")), flush=True)
    for item in (e for e in a.accuracy.split(",") if e):
        name, idx = item.split(":")
        env, ep, rec = rollout_frames(name, int(idx), a.accuracy_steps, frames)
        for size, sh in frames:
            for k in periods:
                row = {"episode": item, "res": _name(size, sh), "every": k, **track_accuracy(env, ep, rec, size, k, sh)}
                result["accuracy"].append(row)
                print(f"accuracy {item} res {row['res']} every {k}: {row['tracks']} tracks, frames right "
                      f"{row['frames_right']:.3f}, right at the end {row['tracks_right_at_end']}/{row['tracks']}",
                      flush=True)
    if a.json:
        print(json.dumps(result))
    return 0
