"""``cpu`` backend: C MuJoCo stepped from an XLA custom call on a persistent thread pool.

MJX-JAX runs a few steps/s on a CPU; C MuJoCo runs tens of thousands. The jitted program calls
the custom-call target ``ledger_jax_mujoco_step`` (registered once per process, a C function
pointer made by ``ctypes`` around ``_trampoline``). The call receives the whole vmapped batch at
once (``custom_vmap`` folds every vmap level into one leading axis), splits it into one contiguous
chunk per thread, and each thread steps its worlds with its own ``MjData`` (``mj_step`` releases
the GIL, so the C work runs in parallel, on threads with 64 MiB stacks: XLA's own threads overflowed
in ``mj_step`` on the larger task scenes).

Why a custom call and not ``jax.pure_callback``: JAX never caches a program holding a host
callback (its pointer lives in the program), so every process compiled every chunk again. The
custom call names its model by a content hash in the call's ``backend_config``
(``<model hash>.<threads>;<worlds>;<substeps>``), which ``_STEPPERS`` maps to a live stepper, so the
program is the same in every process: JAX's persistent compilation cache keeps it, and
``ledger_jax.export_cache`` can store its trace.

After the substeps every world runs ``mj_kinematics`` so body poses describe the final
state; finger contacts are those found in the last substep (5 ms earlier), which is what
``mjx`` has without a second collision pass (the most expensive part of an MJX step).

Errors: the legacy custom-call API cannot return an error status through ``ctypes``, so an
exception while stepping marks every world of that call diverged (NaN state, ``bad`` set), is
printed once, and is kept: ``raise_pending_errors()`` (the harness calls it after every chunk)
raises it on the host.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import sys
import threading
import traceback
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.physics.state import MAX_QVEL, finger_contact_np, geom_tables
from envs.scene import Scene

_BADQACC = int(mujoco.mjtWarning.mjWARN_BADQACC)
TARGET = "ledger_jax_mujoco_step"
STACK_BYTES = 64 << 20


def default_threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS
        return max(1, os.cpu_count() or 1)


_STACK_LOCK = threading.Lock()


def _big_stack_pool(n: int, prefix: str) -> ThreadPoolExecutor:  # host
    """``n`` worker threads with 64 MiB C stacks, started now (the stack size applies at start)."""
    with _STACK_LOCK:
        old = threading.stack_size()
        threading.stack_size(STACK_BYTES)
        try:
            pool = ThreadPoolExecutor(n, thread_name_prefix=prefix)
            barrier = threading.Barrier(n)
            for f in [pool.submit(barrier.wait) for _ in range(n)]:
                f.result()
        finally:
            threading.stack_size(old)
    return pool


def model_key(scene: Scene) -> str:
    """Content hash of the compiled model and the object tables the stepper reads (same scene
    built in another process: same key)."""
    m = scene.mj_model
    buf = np.zeros(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    h = hashlib.sha256(buf.tobytes())
    for a in geom_tables(scene):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(str(scene.nobj).encode())
    return h.hexdigest()[:24]


class CpuStepper:  # host
    """Host-side stepping engine: one MjData per thread, reused across calls."""

    def __init__(self, scene: Scene, nthread: int | None = None):
        self.scene = scene
        self.m = scene.mj_model
        self.nthread = nthread or default_threads()
        # One MjData per chunk, owned here. (Not threading.local: XLA may run the call on a
        # short-lived thread, and an MjData freed with that thread's state crashed Python.)
        # Calls can overlap: with episodes sharded over N devices (ledger_jax.sharding) every device
        # runs its own call at the same time, so each chunk takes a free MjData from this pool
        # (a new one when all are busy) and gives it back; none is ever shared by two chunks.
        self._datas = [mujoco.MjData(self.m) for _ in range(self.nthread)]
        self._free = list(self._datas)
        self._lock = threading.Lock()
        self._pool = _big_stack_pool(self.nthread, "mujoco")
        self.geom_obj, self.geom_side = geom_tables(scene)
        m = self.m
        self.in_shapes = [((m.nq,), np.float32), ((m.nv,), np.float32), ((m.nv,), np.float32),
                          ((m.nu,), np.float32), ((m.nbody, 6), np.float32), ((m.nmocap, 3), np.float32),
                          ((m.nmocap, 4), np.float32), ((), np.float32), ((), np.int32)]
        f = np.float32
        self._out_shapes = (
            jax.ShapeDtypeStruct((m.nq,), f), jax.ShapeDtypeStruct((m.nv,), f), jax.ShapeDtypeStruct((m.nv,), f),
            jax.ShapeDtypeStruct((), f), jax.ShapeDtypeStruct((m.nbody, 3), f), jax.ShapeDtypeStruct((m.nbody, 4), f),
            jax.ShapeDtypeStruct((scene.nobj, 2), np.int32), jax.ShapeDtypeStruct((), np.int32))
        self.errors: list = []        # exceptions raised while stepping inside a custom call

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

    def step_into(self, nsub, n, inp, out):
        """Step ``n`` worlds: ``inp`` / ``out`` are lists of arrays with a leading axis ``n``."""
        k = min(self.nthread, n)
        bounds = np.linspace(0, n, k + 1).astype(int)
        futs = [self._pool.submit(self._run, i, bounds[i], bounds[i + 1], nsub, inp, out) for i in range(k)]
        for f in futs:
            f.result()

    def __call__(self, nsub, *arrays):
        """NumPy entry point (tests, tools); arrays share leading batch dims (possibly none)."""
        lead = arrays[0].shape[: arrays[0].ndim - 1]
        n = int(np.prod(lead)) if lead else 1
        inp = [np.asarray(a).reshape((n,) + s) for a, (s, _) in zip(arrays, self.in_shapes)]
        out = [np.zeros((n,) + s.shape, s.dtype) for s in self.out_shapes()]
        self.step_into(nsub, n, inp, out)
        return tuple(o.reshape(lead + o.shape[1:]) for o in out)

    def out_shapes(self):
        """One world's outputs (built once: the custom call reads them on every step)."""
        return self._out_shapes

    # ---- the custom call (host side)
    def ffi_call(self, nsub, n, ins, outs):
        """Called from ``_trampoline`` with raw buffer pointers (row-major, shapes known here)."""
        def view(ptr, shape, dtype):
            count = int(np.prod((n,) + shape))
            ct = ctypes.c_float if dtype == np.float32 else ctypes.c_int32
            return np.frombuffer((ct * count).from_address(ptr), dtype).reshape((n,) + shape)
        inp = [view(ins[i], s, d) for i, (s, d) in enumerate(self.in_shapes)]
        out = [view(outs[i], s.shape, s.dtype) for i, s in enumerate(self.out_shapes())]
        try:
            self.step_into(nsub, n, inp, out)
        except BaseException as e:  # noqa: BLE001  (no error status through ctypes: flag, keep, raise later)
            for o in out[:6]:
                o[...] = np.nan
            out[7][...] = 1
            self.errors.append(e)
            if len(self.errors) == 1:
                print(f"ledger_jax cpu physics: stepping failed; every world of the call is flagged "
                      f"diverged and the error is raised after the chunk:\n{traceback.format_exc()}",
                      file=sys.stderr)

    def raise_pending_errors(self):  # host
        if self.errors:
            e, self.errors = self.errors[0], []
            raise RuntimeError(f"cpu physics: C MuJoCo stepping failed inside the jitted program: {e!r}") from e


# ---- the custom-call target (one per process) and the live steppers it dispatches to
_STEPPERS: dict = {}          # model hash -> {threads: CpuStepper}
_ORPHAN_ERRORS: list = []     # errors of calls whose stepper could not be found
_TARGET_LOCK = threading.Lock()
_CALLBACK = []                # the ctypes function object, kept alive for the process
_CB_TYPE = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(ctypes.c_void_p), ctypes.c_char_p,
                            ctypes.c_size_t, ctypes.c_void_p)


def _trampoline(out, ins, opaque, opaque_len, status):  # host; runs on an XLA thread, holds the GIL
    try:
        key, n, nsub = ctypes.string_at(opaque, opaque_len).decode().split(";")
        model, nthread = key.split(".")
        live = _STEPPERS.get(model)
        if not live:
            raise KeyError(f"no cpu physics backend for model {model} in this process (build the Env "
                           f"or make_physics(scene, 'cpu') before running its programs)")
        # the thread count the program was made with, else any (a traced program loaded from disk
        # on a machine with other cores; the results do not depend on it)
        stepper = live.get(int(nthread)) or next(iter(live.values()))
        stepper.ffi_call(int(nsub), int(n), ins, ctypes.cast(out, ctypes.POINTER(ctypes.c_void_p)))
    except BaseException as e:  # noqa: BLE001  (outputs unknown here: nothing to fill; never unwind into XLA)
        _ORPHAN_ERRORS.append(e)
        traceback.print_exc()


def _register_target():  # host
    with _TARGET_LOCK:
        if _CALLBACK:
            return
        cb = _CB_TYPE(_trampoline)
        new = ctypes.pythonapi.PyCapsule_New
        new.restype = ctypes.py_object
        new.argtypes = (ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p)
        capsule = new(ctypes.cast(cb, ctypes.c_void_p).value, b"xla._CUSTOM_CALL_TARGET", None)
        # api_version 0: XLA's original custom-call ABI; the call below uses its "status returning
        # unified" form: void(void* out, const void** in, const char* opaque, size_t len, status*).
        jax.ffi.register_ffi_target(TARGET, capsule, platform="cpu", api_version=0)
        _CALLBACK.append(cb)


def _call(key, nsub, n, stepper):
    """The custom call on ``n`` worlds (a leading axis; ``n is None``: one world, no axis), as a
    ``custom_vmap`` whose batching rule folds the new axis into the leading one."""
    lead = () if n is None else (n,)
    res = tuple(jax.ShapeDtypeStruct(lead + s.shape, s.dtype) for s in stepper.out_shapes())
    cfg = f"{key};{1 if n is None else n};{nsub}"

    @jax.custom_batching.custom_vmap
    def f(*args):
        return jax.ffi.ffi_call(TARGET, res, custom_call_api_version=3, legacy_backend_config=cfg)(*args)

    @f.def_vmap
    def rule(axis_size, in_batched, *args):
        args = [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip(args, in_batched)]
        m = axis_size * (1 if n is None else n)
        flat = [a.reshape((m,) + a.shape[1 + len(lead):]) for a in args]
        outs = _call(key, nsub, m, stepper)(*flat)
        outs = tuple(o.reshape((axis_size,) + lead + o.shape[1:]) for o in outs)
        return outs, tuple(True for _ in outs)

    return f


def default_platform() -> str:
    """The platform new JAX programs run on here: ``jax.default_device``'s if one is set (context
    manager or ``jax_default_device``), else the default backend's."""
    d = jax.config.jax_default_device
    if d is None:
        return jax.default_backend()
    return d if isinstance(d, str) else d.platform


class CpuBackend:
    """``advance`` for the ``cpu`` backend (single world, vmappable, jittable)."""
    name = "cpu"

    def __init__(self, scene: Scene, nthread: int | None = None):
        plat = default_platform()
        if plat != "cpu":   # the custom call exists for the CPU platform only (XLA: NOT_FOUND at run time)
            raise RuntimeError(
                f"backend 'cpu': C MuJoCo runs as a CPU custom call, but JAX's default device here is "
                f"{plat!r}; use backend 'mjx' (or 'auto') on an accelerator, or run the process with "
                f"JAX_PLATFORMS=cpu, or build and run its programs under "
                f"`with jax.default_device(jax.devices('cpu')[0]):`")
        _register_target()
        nthread = nthread or default_threads()
        model = model_key(scene)
        self.key = f"{model}.{nthread}"
        with _TARGET_LOCK:     # one stepper per model and thread count, shared by every backend of it
            live = _STEPPERS.setdefault(model, {})
            if nthread not in live:
                live[nthread] = CpuStepper(scene, nthread)
            self.stepper = live[nthread]

    def raise_pending_errors(self):  # host
        if _ORPHAN_ERRORS:
            e = _ORPHAN_ERRORS.pop(0)
            _ORPHAN_ERRORS.clear()
            raise RuntimeError(f"cpu physics: the custom call failed: {e!r}") from e
        self.stepper.raise_pending_errors()

    def advance(self, nsub, qpos, qvel, warm, ctrl, xfrc, mocap_pos, mocap_quat, time, skip):
        args = [jnp.asarray(a, jnp.float32) for a in (qpos, qvel, warm, ctrl, xfrc, mocap_pos, mocap_quat, time)]
        args.append(jnp.asarray(skip, jnp.int32))
        out = _call(self.key, int(nsub), None, self.stepper)(*args)
        return out[:6] + (out[6] > 0, out[7] > 0)
