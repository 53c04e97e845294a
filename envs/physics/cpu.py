"""``cpu`` backend: C MuJoCo stepped from ``jax.pure_callback`` on a persistent thread pool.

MJX-JAX runs a few steps/s on a CPU; C MuJoCo runs tens of thousands. The callback
receives the whole vmapped batch at once (``vmap_method="broadcast_all"``), splits it
into one contiguous chunk per thread, and each thread steps its worlds with its own
``MjData`` (``mj_step`` releases the GIL, so the C work runs in parallel).
After the substeps every world runs ``mj_kinematics`` so body poses describe the final
state; finger contacts are those found in the last substep (5 ms earlier), which is what
``mjx`` has without a second collision pass (the most expensive part of an MJX step).
"""
from __future__ import annotations

import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.physics.state import MAX_QVEL, finger_contact_np, geom_tables
from envs.scene import Scene

_BADQACC = int(mujoco.mjtWarning.mjWARN_BADQACC)


def default_threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS
        return max(1, os.cpu_count() or 1)


class CpuStepper:  # host
    """Host-side stepping engine: one MjData per thread, reused across calls."""

    def __init__(self, scene: Scene, nthread: int | None = None):
        self.scene = scene
        self.m = scene.mj_model
        self.nthread = nthread or default_threads()
        # One MjData per chunk, owned here. (Not threading.local: XLA may run the callback on a
        # short-lived Eigen thread, and an MjData freed with that thread's state crashed Python.)
        # Calls can overlap: with episodes sharded over N devices (ledger_jax.sharding) every device
        # runs its own callback at the same time, so each chunk takes a free MjData from this pool
        # (a new one when all are busy) and gives it back; none is ever shared by two chunks.
        self._datas = [mujoco.MjData(self.m) for _ in range(self.nthread)]
        self._free = list(self._datas)
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(self.nthread, thread_name_prefix="mujoco") if self.nthread > 1 else None
        self.geom_obj, self.geom_side = geom_tables(scene)

    def _run(self, chunk, lo, hi, nsub, inp, out):
        with self._lock:
            if not self._free:
                self._datas.append(mujoco.MjData(self.m))
                self._free.append(self._datas[-1])
            d = self._free.pop()
        try:
            self._run_worlds(d, lo, hi, nsub, inp, out)
        finally:
            with self._lock:
                self._free.append(d)

    def _run_worlds(self, d, lo, hi, nsub, inp, out):
        m = self.m
        qpos, qvel, warm, ctrl, xfrc, mpos, mquat, time, skip = inp
        nobj = self.scene.nobj
        for w in range(lo, hi):
            d.qpos[:] = qpos[w]
            d.qvel[:] = qvel[w]
            d.qacc_warmstart[:] = warm[w]
            d.ctrl[:] = ctrl[w]
            d.xfrc_applied[:] = xfrc[w]
            d.mocap_pos[:] = mpos[w]
            d.mocap_quat[:] = mquat[w]
            d.time = float(time[w])
            bad = False
            if nsub and not skip[w]:
                d.warning[_BADQACC].number = 0
                mujoco.mj_step(m, d, nsub)
                bad = d.warning[_BADQACC].number > 0
            mujoco.mj_kinematics(m, d)  # body poses of the final state
            if not nsub or skip[w]:
                mujoco.mj_collision(m, d)  # else: contacts of the last substep, as in mjx
            out[0][w] = d.qpos
            out[1][w] = d.qvel
            out[2][w] = d.qacc_warmstart
            out[3][w] = d.time
            out[4][w] = d.xpos
            out[5][w] = d.xquat
            c = d.contact
            out[6][w] = finger_contact_np(self.geom_obj, self.geom_side, nobj, c.geom, c.dist)
            out[7][w] = bad or not (np.all(np.isfinite(d.qpos)) and np.all(np.abs(d.qvel) < MAX_QVEL))

    def __call__(self, nsub, *arrays):
        """Host callback; arrays share leading batch dims (possibly none)."""
        m = self.m
        per_world = [(m.nq,), (m.nv,), (m.nv,), (m.nu,), (m.nbody, 6), (m.nmocap, 3), (m.nmocap, 4), (), ()]
        lead = arrays[0].shape[: arrays[0].ndim - 1]
        n = int(np.prod(lead)) if lead else 1
        inp = [np.asarray(a).reshape((n,) + s) for a, s in zip(arrays, per_world)]
        out_shapes = self.out_shapes()
        out = [np.zeros((n,) + s.shape, s.dtype) for s in out_shapes]
        if self._pool is None or n == 1:
            self._run(0, 0, n, nsub, inp, out)
        else:
            k = min(self.nthread, n)
            bounds = np.linspace(0, n, k + 1).astype(int)
            futs = [self._pool.submit(self._run, i, bounds[i], bounds[i + 1], nsub, inp, out) for i in range(k)]
            for f in futs:
                f.result()
        return tuple(o.reshape(lead + o.shape[1:]) for o in out)

    def out_shapes(self):
        m, f = self.m, np.float32
        return (jax.ShapeDtypeStruct((m.nq,), f), jax.ShapeDtypeStruct((m.nv,), f),
                jax.ShapeDtypeStruct((m.nv,), f), jax.ShapeDtypeStruct((), f),
                jax.ShapeDtypeStruct((m.nbody, 3), f), jax.ShapeDtypeStruct((m.nbody, 4), f),
                jax.ShapeDtypeStruct((self.scene.nobj, 2), np.int32), jax.ShapeDtypeStruct((), np.int32))


class CpuBackend:
    """``advance`` for the ``cpu`` backend (single world, vmappable, jittable)."""
    name = "cpu"

    def __init__(self, scene: Scene, nthread: int | None = None):
        self.stepper = CpuStepper(scene, nthread)

    def advance(self, nsub, qpos, qvel, warm, ctrl, xfrc, mocap_pos, mocap_quat, time, skip):
        args = [jnp.asarray(a, jnp.float32) for a in (qpos, qvel, warm, ctrl, xfrc, mocap_pos, mocap_quat, time)]
        args.append(jnp.asarray(skip, jnp.int32))
        shapes = self.stepper.out_shapes()
        out = jax.pure_callback(functools.partial(self.stepper, nsub), shapes, *args, vmap_method="broadcast_all")
        return out[:6] + (out[6] > 0, out[7] > 0)
