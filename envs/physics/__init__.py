"""Physics backends behind one interface: ``make_physics(scene, backend, substeps) -> Physics``.

``Physics.reset`` / ``Physics.step`` are single-world pure functions over ``PhysicsState``;
batch them with ``jax.vmap`` and ``jax.jit`` at the edge. The same jitted ``lax.scan`` runs
on both backends: ``cpu`` (C MuJoCo through an XLA custom call, ``envs.physics.cpu``) and ``mjx`` (MJX-JAX).
"""
from __future__ import annotations

import dataclasses
import difflib
import os

import jax
import jax.numpy as jnp
import numpy as np

from envs.physics.state import PhysicsState, derive, is_bad  # noqa: F401
from envs.scene import CONTROL_DT, TIMESTEP, Scene
from envs.scene import franka

DEFAULT_SUBSTEPS = int(round(CONTROL_DT / TIMESTEP))  # 10 x 5 ms = one 20 Hz control step


def _cpu(scene, **opts):
    from envs.physics.cpu import CpuBackend
    return CpuBackend(scene, **opts)


def _mjx(scene, **opts):
    from envs.physics.mjx_backend import MjxBackend
    return MjxBackend(scene, **opts)


BACKENDS = {"cpu": _cpu, "mjx": _mjx}


def resolve_backend(name: str) -> str:
    """``auto`` -> ``mjx`` on an accelerator, ``cpu`` otherwise; unknown names raise."""
    if name == "auto":
        return "mjx" if any(d.platform != "cpu" for d in jax.devices()) else "cpu"
    if name not in BACKENDS:
        valid = ["auto", *BACKENDS]
        close = difflib.get_close_matches(str(name), valid, n=len(valid), cutoff=0.0)
        raise ValueError(f"backend: unknown physics backend {name!r} (valid, closest first: {', '.join(close)})")
    return name


# What ``mujoco.mjx`` prints when it probes for its optional MuJoCo Warp backend and finds no
# ``warp`` package: expected everywhere this engine runs (it uses MJX-JAX), so not shown.
_WARP_PROBE = ("Failed to import warp:", "Failed to import mujoco_warp:")


def import_mjx():
    """``mujoco.mjx``, imported without the two "Failed to import warp" lines its optional-backend
    probe prints (``_WARP_PROBE``); anything else it prints is passed on."""
    import contextlib
    import io
    import sys
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx
    rest = [line for line in buf.getvalue().splitlines() if not line.startswith(_WARP_PROBE)]
    if rest:
        print("\n".join(rest))
    return mjx


def enable_compilation_cache(path: str | None = None) -> str:
    """Turn on JAX's persistent compilation cache (entry points call this; never at import).

    Directory: ``path``, else ``$LEDGER_JAX_CACHE_DIR``, else ``~/.cache/ledger_jax/jax``.
    Every program is cached, however quick its compile (``$LEDGER_JAX_CACHE_MIN_S``, default 0: a
    task's runner compiles ~100 programs, most under 0.5 s, which JAX's default would recompile on
    every run). Programs with host callbacks are never cached by JAX; the ``cpu`` physics backend
    steps C MuJoCo through a named custom call instead, so its programs are cached too.
    """
    path = path or os.environ.get("LEDGER_JAX_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "ledger_jax", "jax")
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(os.environ.get("LEDGER_JAX_CACHE_MIN_S", "0")))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


@dataclasses.dataclass(frozen=True, eq=False)
class Physics:
    """A scene on one backend. ``step`` advances one control step of ``substeps`` physics steps."""
    scene: Scene
    backend: str
    substeps: int
    impl: object

    def _check(self, name, x, shape):
        if tuple(x.shape) != tuple(shape):
            raise ValueError(f"{name}: expected shape {tuple(shape)} for one world, got {tuple(x.shape)} "
                             f"(batch worlds with jax.vmap)")
        if not isinstance(x, jax.core.Tracer) and not bool(np.all(np.isfinite(np.asarray(x)))):
            raise ValueError(f"{name}: contains NaN or inf")
        return x

    def raise_pending_errors(self) -> None:  # host
        """Raise an error the backend hit inside a jitted program and could only flag there (``cpu``:
        C MuJoCo failed in its custom call; the worlds of that call were flagged diverged)."""
        f = getattr(self.impl, "raise_pending_errors", None)
        if f is not None:
            f()

    def reset(self, qpos, mocap_pos=None, mocap_quat=None, ctrl=None, qvel=None) -> PhysicsState:
        """State at rest at ``qpos`` (kinematics + contacts computed, no time step).

        ``ctrl`` defaults to holding the arm joints of ``qpos`` with the gripper open.
        """
        m = self.scene.mj_model
        f = jnp.float32
        qpos = self._check("qpos", jnp.asarray(qpos, f), (m.nq,))
        if mocap_pos is None or mocap_quat is None:
            from envs.scene import default_state
            _, mp, mq = default_state(self.scene)
            mocap_pos = mp if mocap_pos is None else mocap_pos
            mocap_quat = mq if mocap_quat is None else mocap_quat
        mocap_pos = self._check("mocap_pos", jnp.asarray(mocap_pos, f), (m.nmocap, 3))
        mocap_quat = self._check("mocap_quat", jnp.asarray(mocap_quat, f), (m.nmocap, 4))
        if ctrl is None:
            ctrl = jnp.zeros(m.nu, f).at[:7].set(qpos[self.scene.arm_qpos_adr])
            if self.scene.has_gripper:
                ctrl = ctrl.at[7].set(franka.FINGER_MAX)
        ctrl = self._check("ctrl", jnp.asarray(ctrl, f), (m.nu,))
        qvel = jnp.zeros(m.nv, f) if qvel is None else self._check("qvel", jnp.asarray(qvel, f), (m.nv,))
        zero = jnp.zeros((), f)
        return self._advance(0, qpos, qvel, jnp.zeros(m.nv, f), ctrl, jnp.zeros((m.nbody, 6), f),
                             mocap_pos, mocap_quat, zero, jnp.zeros((), bool))

    def step(self, state: PhysicsState, ctrl, xfrc_applied=None) -> PhysicsState:
        """One 20 Hz control step: hold ``ctrl`` (and the external wrench) for ``substeps``."""
        m = self.scene.mj_model
        ctrl = self._check("ctrl", jnp.asarray(ctrl, jnp.float32), (m.nu,))
        xfrc = (jnp.zeros((m.nbody, 6), jnp.float32) if xfrc_applied is None else
                self._check("xfrc_applied", jnp.asarray(xfrc_applied, jnp.float32), (m.nbody, 6)))
        new = self._advance(self.substeps, state.qpos, state.qvel, state.qacc_warmstart, ctrl, xfrc,
                            state.mocap_pos, state.mocap_quat, state.time, state.diverged)
        # A world that blows up keeps its last good state and is flagged (never silently reset).
        bad = new.diverged & ~state.diverged
        keep = lambda a, b: jnp.where(bad, a, b)  # noqa: E731
        return jax.tree.map(keep, state.replace(ctrl=ctrl, xfrc_applied=xfrc, diverged=True), new)

    def _advance(self, nsub, qpos, qvel, warm, ctrl, xfrc, mocap_pos, mocap_quat, time, skip):
        qpos_n, qvel_n, warm_n, time_n, xpos, xquat, contact, bad = self.impl.advance(
            nsub, qpos, qvel, warm, ctrl, xfrc, mocap_pos, mocap_quat, time, skip)
        bad = skip | bad | is_bad(qpos_n, qvel_n)
        tcp_pos, tcp_quat, gripper, depth = derive(self.scene, qpos_n, xpos, xquat)
        return PhysicsState(qpos=qpos_n, qvel=qvel_n, qacc_warmstart=warm_n, ctrl=ctrl, xfrc_applied=xfrc,
                            mocap_pos=mocap_pos, mocap_quat=mocap_quat, time=time_n, xpos=xpos, xquat=xquat,
                            tcp_pos=tcp_pos, tcp_quat=tcp_quat, gripper=gripper, button_depth=depth,
                            finger_contact=contact, diverged=bad)


def make_physics(scene: Scene, backend: str = "auto", substeps: int = DEFAULT_SUBSTEPS, **opts) -> Physics:
    """``opts`` go to the backend (``cpu``: ``nthread``; ``mjx``: ``implicit``, "blocks" or "full")."""
    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected envs.scene.Scene, got {type(scene).__name__}")
    if not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise ValueError(f"substeps: must be an int >= 1, got {substeps!r}")
    name = resolve_backend(backend)
    return Physics(scene=scene, backend=name, substeps=int(substeps), impl=BACKENDS[name](scene, **opts))


def check_state(state: PhysicsState) -> None:  # host
    """Raise ValueError naming the first field of a (concrete) state holding NaN/inf."""
    for f in dataclasses.fields(state):
        v = np.asarray(getattr(state, f.name))
        if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
            raise ValueError(f"PhysicsState.{f.name}: contains NaN or inf")
