"""Scenes the renderer's tools draw (host code): the object library laid out on the table, the
renderer's demo MJCF, a task's scene; world poses from C MuJoCo forward kinematics.

Used by the sample frames (``envs.render.samples``) and the render benchmark
(``python -m ledger_jax.bench render``).
"""
from __future__ import annotations

import numpy as np

# The object library scene (capacities like the larger tasks).
LIBRARY = dict(cube=6, container=3, button=1, target=2, bin=1, peg=1, box_hole=1)


def scene_by_name(name: str):  # host
    """The scene ``library`` (the object library, ``LIBRARY``), ``demo`` (the renderer's own MJCF) or a
    task's (``envs.TASKS``: an unknown name raises there, naming the valid ones)."""
    if name == "demo":
        from envs.render.demo_scene import demo_scene
        return demo_scene()
    from envs.scene import SceneSpec, build_scene
    if name == "library":
        return build_scene(SceneSpec(**LIBRARY))
    from envs import TASKS
    return TASKS[name].scene


def library_states(scene, worlds: int, seed: int = 0):  # host
    """Per world (qpos, mocap_pos, mocap_quat): every object slot placed in a jittered grid on the
    table (random yaw), arm at home. Scenes without object slots keep their model defaults."""
    m = scene.mj_model
    rng = np.random.default_rng(seed)
    if not hasattr(scene, "obj_qpos_adr"):
        return [(m.qpos0.copy(), m.body_pos[m.body_mocapid >= 0].copy(),
                 m.body_quat[m.body_mocapid >= 0].copy())] * worlds
    from envs.scene import default_state, place_objects
    qpos0, mp0, mq0 = default_state(scene)
    n = scene.nobj
    cols = int(np.ceil(np.sqrt(n)))
    grid = np.array([[-0.25 + 0.5 * (i // cols) / max(cols - 1, 1), -0.3 + 0.6 * (i % cols) / max(cols - 1, 1)]
                     for i in range(n)], np.float32)
    out = []
    for _ in range(worlds):
        xy = grid + rng.uniform(-0.02, 0.02, grid.shape)
        pos = np.concatenate([xy, scene.obj_rest_z[:, None]], -1).astype(np.float32)
        yaw = rng.uniform(-np.pi, np.pi, n)
        quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1).astype(np.float32)
        out.append(tuple(map(np.asarray, place_objects(scene, qpos0, mp0, mq0, pos, quat, np.ones(n, bool)))))
    return out


def forward(scene, qpos, mocap_pos, mocap_quat):  # host
    """C MuJoCo forward kinematics -> MjData (xpos, xquat, cameras) of one world."""
    import mujoco
    d = mujoco.MjData(scene.mj_model)
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = qpos, mocap_pos, mocap_quat
    mujoco.mj_forward(scene.mj_model, d)
    return d


def world_poses(scene, worlds: int, seed: int = 0):  # host
    """xpos [N,nbody,3], xquat [N,nbody,4] of ``library_states``."""
    ds = [forward(scene, *st) for st in library_states(scene, worlds, seed)]
    return (np.stack([d.xpos for d in ds]).astype(np.float32), np.stack([d.xquat for d in ds]).astype(np.float32))
