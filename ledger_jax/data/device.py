"""Re-rendering recorded frames on the device, from the physics state a states dataset keeps.

A frame is a pure function of the poses of the bodies the renderer reads and the per-geom colours
(``envs.render.Renderer.render(xpos, xquat, rgba, camera)``), so a dataset keeps exactly those
(``policies.rollout.render_bodies``; the other bodies are never read, their rows here are zeros) and
the same renderer draws any (episode, frame) again, bit for bit.

    frames = ds.device_source()                  # DeviceFrames: every episode's state on the device
    batch = next(ds.stratified_sampler(64, seed=0))                 # samples [64, 2], grouped by task
    out = jax.jit(frames.render)(frames.tables, batch[:, 0], batch[:, 1:2])   # {"front", "wrist"}

Each task has its own scene, so ``render`` draws a batch as consecutive per-task groups of fixed
sizes ``frames.counts(B)`` (static: they fix the compiled shapes); ``ds.stratified_sampler``
yields batches in that layout.
"""
from __future__ import annotations

from typing import Dict, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from ledger_jax.data import schema


def render_states(renderer, bodies, nbody: int, xpos, xquat, rgba, cameras: Sequence[str] = schema.CAMERAS):
    """Pictures ``{camera: u8[..., H, W, 3]}`` of frames given the poses of ``bodies`` (xpos
    [..., nb, 3], xquat [..., nb, 4]) and colours rgba [..., ngeom, 4] (jittable)."""
    lead = xpos.shape[:-2]
    xp = jnp.reshape(xpos, (-1,) + xpos.shape[-2:])
    xq = jnp.reshape(xquat, (-1,) + xquat.shape[-2:])
    cl = jnp.reshape(rgba, (-1,) + rgba.shape[-2:])
    full_p = jnp.zeros((xp.shape[0], nbody, 3), xp.dtype).at[:, bodies].set(xp)
    full_q = jnp.zeros((xq.shape[0], nbody, 4), xq.dtype).at[:, bodies].set(xq)
    out = {}
    for cam in cameras:
        rgb = jax.vmap(lambda p, q, c: renderer.render(p, q, c, cam)[0])(full_p, full_q, cl)
        out[cam] = jnp.reshape(rgb, lead + rgb.shape[1:])
    return out


class SceneRender:
    """One task's renderer at the dataset's resolution and the bodies its frames keep (host)."""

    def __init__(self, task: str, res: int):
        import envs
        from envs.render import RenderConfig, Renderer
        from policies.rollout import render_bodies
        scene = envs.TASKS[task].scene
        self.task, self.res = task, int(res)
        # the renderer a policy is shown (Env's, at the dataset's size): same options, same pictures
        self.renderer = Renderer(scene, RenderConfig(width=self.res, height=self.res))
        self.bodies = render_bodies(self.renderer)
        self.nbody = int(scene.mj_model.nbody)
        self.ngeom = int(scene.mj_model.ngeom)
        self._fns = {}

    def render(self, xpos, xquat, rgba, cameras=schema.CAMERAS):
        return render_states(self.renderer, self.bodies, self.nbody, xpos, xquat, rgba, cameras)

    def render_episode(self, xpos, xquat, rgba, batch: int = 64, cameras=schema.CAMERAS) -> Dict[str, np.ndarray]:
        """# host: every frame of one episode (numpy [T, nb, ...]) -> {camera: u8[T, H, W, 3]},
        in jitted batches of ``batch`` frames (one compile per batch size)."""
        fn = self._fns.get((batch, tuple(cameras)))
        if fn is None:
            fn = self._fns[(batch, tuple(cameras))] = jax.jit(lambda p, q, c: self.render(p, q, c, cameras))
        T = len(xpos)
        out = {cam: np.empty((T, self.res, self.res, 3), np.uint8) for cam in cameras}
        for a in range(0, T, batch):
            n = min(batch, T - a)
            sl = lambda x: np.concatenate([x[a:a + n], np.repeat(x[a + n - 1:a + n], batch - n, 0)])
            pics = jax.device_get(fn(sl(xpos), sl(xquat), sl(rgba)))
            for cam in cameras:
                out[cam][a:a + n] = pics[cam][:n]
        return out


_SCENES: Dict[Tuple[str, int], SceneRender] = {}


def scene_render(task: str, res: int) -> SceneRender:
    """# host: one SceneRender per (task, resolution) in this process (its compiled batches shared)."""
    key = (task, int(res))
    if key not in _SCENES:
        _SCENES[key] = SceneRender(task, res)
    return _SCENES[key]


def batch_counts(total: int, weights: Sequence[float]) -> Tuple[int, ...]:
    """Split ``total`` rows over groups in proportion to ``weights`` (largest remainder), at least
    one row per group while ``total`` allows it."""
    w = np.asarray(weights, np.float64)
    n = len(w)
    if total < n:
        raise ValueError(f"batch: {total} rows cannot hold one sample of each of the {n} tasks; use batch >= {n}")
    share = (total - n) * w / w.sum()
    base = np.floor(share).astype(int)
    rest = total - n - int(base.sum())
    base[np.argsort(-(share - base), kind="stable")[:rest]] += 1
    return tuple(int(b) + 1 for b in base)


class DeviceFrames:
    """Every episode's per-frame render state on the device, grouped by task (``tables``), and the
    jittable ``render``. Built by ``StatesDataset.device_source``."""

    def __init__(self, scenes: Sequence[SceneRender], tables, sample_counts: Sequence[int]):
        self.scenes = tuple(scenes)
        self.tasks = tuple(s.task for s in scenes)
        self.tables = tables
        self.sample_counts = tuple(int(c) for c in sample_counts)

    @property
    def frame_shape(self) -> Tuple[int, int, int]:
        """(H, W, 3) of every rendered frame."""
        return (self.scenes[0].res, self.scenes[0].res, 3)

    def counts(self, batch: int) -> Tuple[int, ...]:
        """Rows of each task (``self.tasks`` order) in a batch of ``batch`` samples: in proportion to
        the task's training samples. ``render`` expects the rows grouped in this order."""
        return batch_counts(batch, self.sample_counts)

    def groups(self, batch: int) -> Tuple[Tuple[int, int], ...]:
        """(first row, rows) of each task's group in a batch of ``batch`` samples (``self.tasks`` order)."""
        starts = np.concatenate([[0], np.cumsum(self.counts(batch))[:-1]])
        return tuple((int(a), int(n)) for a, n in zip(starts, self.counts(batch)))

    def render_group(self, i: int, task_table, ep_local, episode, frame, cameras: Sequence[str] = schema.CAMERAS):
        """Task ``i``'s rows only: episode i32[n], frame i32[n, F] -> {camera: u8[n, F, H, W, 3]}, from
        that task's table ``tables["tasks"][i]`` and ``tables["ep_local"]`` (pure and jittable: one
        program per task, so the tasks' renderers can be compiled apart and at once)."""
        t = task_table
        row = t["ep_start"][ep_local[episode]][:, None] + frame
        return self.scenes[i].render(t["xpos"][row], t["xquat"][row], t["palette"][t["rgba_index"][row]], cameras)

    def render(self, tables, episode, frame, cameras: Sequence[str] = schema.CAMERAS):
        """episode i32[B] (dataset episode_index), frame i32[B, F] -> {camera: u8[B, F, H, W, 3]};
        rows grouped by task as ``counts(B)`` says. Pure and jittable."""
        out = {cam: [] for cam in cameras}
        for i, (a, n) in enumerate(self.groups(episode.shape[0])):
            pics = self.render_group(i, tables["tasks"][i], tables["ep_local"], episode[a:a + n], frame[a:a + n],
                                     cameras)
            for cam in cameras:
                out[cam].append(pics[cam])
        return {cam: jnp.concatenate(v, 0) if len(v) > 1 else v[0] for cam, v in out.items()}

    def nbytes(self) -> int:
        return int(sum(x.nbytes for x in jax.tree.leaves(self.tables)))
