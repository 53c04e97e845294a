"""Per-world initial state arrays: default (all slots parked) and object placement.

``place_objects`` is pure jnp (jittable, vmappable) so tasks can sample layouts on device.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs.scene import franka
from envs.scene.builder import Scene


def default_state(scene: Scene):
    """(qpos[nq], mocap_pos[nmocap,3], mocap_quat[nmocap,4]) numpy: arm at home, fingers
    open, every object slot parked."""
    m = scene.mj_model
    qpos = np.array(m.qpos0, np.float32)
    qpos[scene.arm_qpos_adr] = scene.home_q
    qpos[scene.finger_qpos_adr] = franka.FINGER_MAX
    mocap_pos = np.zeros((m.nmocap, 3), np.float32)
    mocap_quat = np.tile(np.array([1, 0, 0, 0], np.float32), (m.nmocap, 1))
    for i in range(scene.nobj):
        if scene.obj_qpos_adr[i] >= 0:
            a = scene.obj_qpos_adr[i]
            qpos[a:a + 3] = scene.park_pos[i]
            qpos[a + 3:a + 7] = (1, 0, 0, 0)
        if scene.obj_mocap_id[i] >= 0:
            mocap_pos[scene.obj_mocap_id[i]] = scene.park_pos[i]
    return qpos, mocap_pos, mocap_quat


def default_ctrl(scene: Scene, q7=None, gripper_open: bool = True) -> np.ndarray:
    """Actuator targets holding ``q7`` (default home) with the gripper open/closed."""
    ctrl = np.zeros(scene.mj_model.nu, np.float32)
    ctrl[:7] = scene.home_q if q7 is None else q7
    if scene.has_gripper:
        ctrl[7] = franka.FINGER_MAX if gripper_open else 0.0
    return ctrl


def place_objects(scene: Scene, qpos, mocap_pos, mocap_quat, pos, quat, active):
    """Put slot i at (pos[i], quat[i]) where ``active[i]``, else at its parked pose.

    pos: [nobj,3] world position of the object origin (rest height: ``scene.obj_rest_z``),
    quat: [nobj,4] (w, x, y, z), active: bool[nobj]. Returns new (qpos, mocap_pos, mocap_quat).
    """
    nobj = scene.nobj
    pos, quat, active = jnp.asarray(pos), jnp.asarray(quat), jnp.asarray(active, bool)
    if pos.shape != (nobj, 3) or quat.shape != (nobj, 4) or active.shape != (nobj,):
        raise ValueError(f"place_objects: pos/quat/active must be [{nobj},3]/[{nobj},4]/[{nobj}], "
                         f"got {pos.shape}/{quat.shape}/{active.shape}")
    ident = jnp.array([1.0, 0, 0, 0], pos.dtype)
    pos = jnp.where(active[:, None], pos, jnp.asarray(scene.park_pos))
    quat = jnp.where(active[:, None], quat, ident)
    qpos, mocap_pos, mocap_quat = jnp.asarray(qpos), jnp.asarray(mocap_pos), jnp.asarray(mocap_quat)
    free = np.nonzero(scene.obj_qpos_adr >= 0)[0]
    fixed = np.nonzero(scene.obj_mocap_id >= 0)[0]  # mocap objects and button anchors
    if len(free):
        adr = scene.obj_qpos_adr[free][:, None]
        qpos = qpos.at[adr + np.arange(3)].set(pos[free].astype(qpos.dtype))
        qpos = qpos.at[adr + 3 + np.arange(4)].set(quat[free].astype(qpos.dtype))
    if len(fixed):
        mid = scene.obj_mocap_id[fixed]
        mocap_pos = mocap_pos.at[mid].set(pos[fixed].astype(mocap_pos.dtype))
        mocap_quat = mocap_quat.at[mid].set(quat[fixed].astype(mocap_quat.dtype))
    return qpos, mocap_pos, mocap_quat
