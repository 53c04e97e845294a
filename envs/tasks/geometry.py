"""Small pure-jnp quaternion helpers used by tasks and the executor. Cameras, projections and
pixel rays are the renderer's (``envs.render``: one camera model, read from the scene's MJCF)."""
from __future__ import annotations

import jax.numpy as jnp

from envs.render.geometry import quat_to_mat  # noqa: F401  (one definition, shared with the renderer)


def quat_mul(a, b):
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz,
                      aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx,
                      aw * bz + ax * by - ay * bx + az * bw], -1)


def yaw_quat(yaw):
    yaw = jnp.asarray(yaw, jnp.float32)
    z = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), z, z, jnp.sin(yaw / 2)], -1)


def quat_yaw(q):
    """Yaw (rotation about world z) of a (w, x, y, z) quaternion."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
