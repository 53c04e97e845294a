"""Training frames rendered on the device in programs of their own (``images = "device-apart"``).

Rendered inside the step (``images = "device"``), every task's renderer is part of the one training
program: on a dataset of 16 tasks that program holds 16 scenes' renderers for two cameras, and XLA
compiles it on one thread (270 s on one H100's host before the first step). Here each task's group
of rows (``DeviceFrames.groups``) is rendered by its own jitted program, the groups are joined by a
small program that lays the images out as the step's host-image batch, and the step is the
host-image step: the programs are compiled at once in threads (XLA releases the GIL), so start-up is
the slowest program rather than their sum. The frames are the same pixels either way (a test).

    images = ApartImages(source, tcfg.batch, mesh)
    images.compile(tables, first_batch)           # the renderers, in threads
    batch = images(batch, tables)                 # Batch(front, wrist, memory), sharded as the step expects

A source without ``groups`` / ``render_group`` (any object with ``render(tables, episode, frames,
cameras)``) is rendered by one program of its ``render``.
"""
from __future__ import annotations

import concurrent.futures as cf
from typing import Any, Callable, List, Tuple

import jax
import jax.numpy as jnp

from ledger_jax.train import sharding as SH
from ledger_jax.train.step import Batch


def _split(front, wrist):
    """front u8[B, 1 + N, ...] (t then the memory frames), wrist u8[B, 1, ...] -> (front, wrist, memory)."""
    return front[:, 0], wrist[:, 0], front[:, 1:]


class ApartImages:
    """One jitted renderer per task group and a joining program (host object, device programs)."""

    def __init__(self, source, batch: int, mesh):
        self.source, self.mesh = source, mesh
        bsh = SH.batch_sharding(mesh)
        self._pieces: List[Tuple[Callable, Tuple[int, int]]] = []
        if callable(getattr(source, "render_group", None)) and callable(getattr(source, "groups", None)):
            for i, (a, n) in enumerate(source.groups(batch)):
                def one(task_table, ep_local, episode, frames, i=i, a=a, n=n):
                    ep, fr = episode[a:a + n], frames[a:a + n]
                    front = source.render_group(i, task_table, ep_local, ep, fr, ("front",))["front"]
                    wrist = source.render_group(i, task_table, ep_local, ep, fr[:, :1], ("wrist",))["wrist"]
                    return front, wrist
                self._pieces.append((jax.jit(one), (i, n)))
        else:
            def whole(tables, episode, frames):
                front = source.render(tables, episode, frames, cameras=("front",))["front"]
                wrist = source.render(tables, episode, frames[:, :1], cameras=("wrist",))["wrist"]
                return front, wrist
            self._pieces.append((jax.jit(whole), (-1, batch)))

        def join(parts):
            front = jnp.concatenate([f for f, _ in parts], 0) if len(parts) > 1 else parts[0][0]
            wrist = jnp.concatenate([w for _, w in parts], 0) if len(parts) > 1 else parts[0][1]
            return _split(front, wrist)
        self._join = jax.jit(join, out_shardings=(bsh, bsh, bsh))
        self._exe: List[Any] = []
        self._join_exe = None

    def image_batch(self, batch: Batch, tables) -> Batch:
        """The step's batch structure after rendering (``jax.ShapeDtypeStruct`` leaves, the batch
        sharding on the images): what the step is compiled for while the renderers compile."""
        shape = getattr(self.source, "frame_shape", None)
        B, F = batch.frames.shape
        if shape is None:
            fn, (i, _) = self._pieces[0]
            front, _ = jax.eval_shape(fn, *self._args(i, tables, batch))
            shape = tuple(front.shape[2:])
        bsh = SH.batch_sharding(self.mesh)
        u8 = lambda *s: jax.ShapeDtypeStruct(s, jnp.uint8, sharding=bsh)
        spec = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None))
        return batch._replace(tokens=spec(batch.tokens), token_mask=spec(batch.token_mask),
                              actions=spec(batch.actions), action_pad=spec(batch.action_pad),
                              front=u8(B, *shape), wrist=u8(B, *shape), memory=u8(B, F - 1, *shape),
                              episode=None, frames=None)

    def _args(self, i: int, tables, batch: Batch):
        if i < 0:
            return tables, batch.episode, batch.frames
        return tables["tasks"][i], tables["ep_local"], batch.episode, batch.frames

    def compile(self, tables, batch: Batch, threads: int = 0) -> float:
        """# host: compile every renderer (``threads`` at once; 0: one per program) and the join, from
        the shapes of ``tables`` and ``batch``; returns the wall seconds."""
        import time
        t0 = time.perf_counter()
        abstract = lambda tree: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype,
                                                                            sharding=getattr(x, "sharding", None)),
                                             tree)
        jobs = [(fn, abstract(self._args(i, tables, batch))) for fn, (i, _) in self._pieces]
        n = threads or len(jobs)
        def build(job):
            lowered = job[0].lower(*job[1])
            return lowered.out_info, lowered.compile()
        with cf.ThreadPoolExecutor(max_workers=max(1, n)) as pool:
            built = list(pool.map(build, jobs))
        self._exe = [exe for _, exe in built]
        self._join_exe = self._join.lower([out for out, _ in built]).compile()
        return time.perf_counter() - t0

    def __call__(self, batch: Batch, tables) -> Batch:
        """The batch with its images rendered (``front``, ``wrist``, ``memory`` set; ``episode`` and
        ``frames`` dropped), laid out with the batch sharding."""
        if not self._exe:
            self.compile(tables, batch)
        parts = [exe(*self._args(i, tables, batch)) for exe, (_, (i, _)) in zip(self._exe, self._pieces)]
        front, wrist, memory = self._join_exe(parts)
        return batch._replace(front=front, wrist=wrist, memory=memory, episode=None, frames=None)
