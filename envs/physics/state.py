"""``PhysicsState`` (one world) and the quantities both backends derive the same way.

A backend only has to provide ``advance`` (raw MuJoCo state in, raw state + body poses +
finger contacts out); everything tasks read (tool-centre pose, gripper aperture, button
depths, divergence) is computed here from those arrays, identically for ``cpu`` and ``mjx``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.scene import Scene

# A world is flagged diverged when its state is non-finite or a speed exceeds this (m/s or
# rad/s; nothing in the tasks moves faster than ~2). Diverged worlds are frozen, not reset.
MAX_QVEL = 1.0e3


@struct.dataclass
class PhysicsState:
    """State of one world after a control step (all jax arrays; vmap adds a batch axis)."""
    qpos: jax.Array            # [nq]
    qvel: jax.Array            # [nv]
    qacc_warmstart: jax.Array  # [nv] solver warm start carried between control steps
    ctrl: jax.Array            # [nu] actuator targets applied during the last step
    xfrc_applied: jax.Array    # [nbody, 6] external wrench applied during the last step
    mocap_pos: jax.Array       # [nmocap, 3] fixed-object poses (buttons, targets, bins, ...)
    mocap_quat: jax.Array      # [nmocap, 4]
    time: jax.Array            # () s
    xpos: jax.Array            # [nbody, 3] body positions (kinematics of qpos)
    xquat: jax.Array           # [nbody, 4] body orientations (w, x, y, z)
    tcp_pos: jax.Array         # [3] tool-centre point (between the finger pads / stick tip)
    tcp_quat: jax.Array        # [4]
    gripper: jax.Array         # () aperture = left + right finger opening, m (0 for the stick)
    button_depth: jax.Array    # [nbutton] press depth, m (>= 0)
    finger_contact: jax.Array  # bool[nobj, 2] object slot touches (left, right) finger pad
    diverged: jax.Array        # () bool; once set the world is frozen


def geom_tables(scene: Scene):
    """geom -> object slot (-1 none) and geom -> finger side (0 none, 1 left, 2 right)."""
    m = scene.mj_model
    geom_obj = np.full(m.ngeom, -1, np.int32)
    for i, g in enumerate(scene.obj_geoms):
        geom_obj[g] = i
    geom_side = np.zeros(m.ngeom, np.int32)
    geom_side[scene.finger_geoms[0]] = 1
    geom_side[scene.finger_geoms[1]] = 2
    return geom_obj, geom_side


def finger_contact_np(geom_obj, geom_side, nobj, geom_pairs, dist):
    """bool[nobj, 2] from contact geom pairs [ncon, 2] with penetration ``dist < 0``."""
    out = np.zeros((nobj, 2), bool)
    if len(dist) == 0 or nobj == 0:
        return out
    g1, g2 = geom_pairs[:, 0], geom_pairs[:, 1]
    s1, s2, o1, o2 = geom_side[g1], geom_side[g2], geom_obj[g1], geom_obj[g2]
    side = np.where(s1 > 0, s1, s2)
    obj = np.where(s1 > 0, o2, o1)
    ok = (dist < 0) & (side > 0) & (obj >= 0)
    out[obj[ok], side[ok] - 1] = True
    return out


def finger_contact_jnp(geom_obj, geom_side, nobj, geom_pairs, dist):
    """jnp version of ``finger_contact_np`` for fixed-size MJX contact arrays."""
    g1, g2 = geom_pairs[:, 0], geom_pairs[:, 1]
    s1, s2 = jnp.asarray(geom_side)[g1], jnp.asarray(geom_side)[g2]
    o1, o2 = jnp.asarray(geom_obj)[g1], jnp.asarray(geom_obj)[g2]
    side = jnp.where(s1 > 0, s1, s2)
    obj = jnp.where(s1 > 0, o2, o1)
    ok = (dist < 0) & (side > 0) & (obj >= 0)
    onehot = (obj[:, None] == jnp.arange(nobj)[None, :]) & ok[:, None]  # [ncon, nobj]
    left = jnp.any(onehot & (side == 1)[:, None], axis=0)
    right = jnp.any(onehot & (side == 2)[:, None], axis=0)
    return jnp.stack([left, right], axis=-1)


def quat_rotate(q, v):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    u = jnp.stack([x, y, z], -1)
    t = 2.0 * jnp.cross(u, v)
    return v + w[..., None] * t + jnp.cross(u, t)


def derive(scene: Scene, qpos, xpos, xquat):
    """(tcp_pos, tcp_quat, gripper, button_depth) from raw arrays (site has no rotation)."""
    hq = xquat[scene.hand_body]
    tcp_pos = xpos[scene.hand_body] + quat_rotate(hq, jnp.asarray(scene.tcp_in_hand, xpos.dtype))
    gripper = jnp.sum(qpos[scene.finger_qpos_adr]) if scene.has_gripper else jnp.zeros((), qpos.dtype)
    return tcp_pos, hq, gripper, qpos[scene.button_qpos_adr]


def is_bad(qpos, qvel):
    return ~(jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel)) & (jnp.max(jnp.abs(qvel)) < MAX_QVEL))
