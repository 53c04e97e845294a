"""Shared, cached fixtures of the sim tests (one MJX compile per pytest process)."""
import functools

import jax
import numpy as np

from envs.physics import make_physics
from envs.scene import SceneSpec, build_scene, default_state, place_objects

PARITY_STEPS = 12  # control steps (0.6 s) per parity rollout


@functools.lru_cache(maxsize=None)
def small_scene():
    return build_scene(SceneSpec(cube=1, target=1))


def small_initial(scene):
    """Cube resting on the table next to the gripper's workspace; arm at home."""
    q, mp, mq = default_state(scene)
    pos = np.array([[-0.1, 0.1, 0.02], [0.1, 0.1, 0.0]], np.float32)
    quat = np.array([[1.0, 0, 0, 0]] * 2, np.float32)
    q, mp, mq = place_objects(scene, q, mp, mq, pos, quat, np.ones(2, bool))
    return np.asarray(q), np.asarray(mp), np.asarray(mq)


@functools.lru_cache(maxsize=None)
def physics(backend, substeps=10):
    return make_physics(small_scene(), backend, substeps=substeps)


@functools.lru_cache(maxsize=None)
def rollout_fn(backend):
    """jit(scan) of PARITY_STEPS control steps holding one ctrl; returns (final, tcp trajectory)."""
    ph = physics(backend)

    def run(state, ctrl):
        def body(st, _):
            st = ph.step(st, ctrl)
            return st, st.tcp_pos
        return jax.lax.scan(body, state, None, length=PARITY_STEPS)
    return jax.jit(run)
