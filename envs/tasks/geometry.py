"""Small pure-jnp geometry used by tasks and the executor: quaternions, the front camera.

The front camera (docs/ROBOMME_TASKS.md): 256x256, vertical fov 90 degrees, eye (0.3, 0, 0.4) looking at
(0, 0, -0.2), MuJoCo pinhole convention (x right, y down in the image). ``project`` gives
continuous [x, y] pixels (pixel i covers [i, i+1)); ``pixel_ray`` inverts it for a
``<y, x>`` subgoal pixel. The same numbers as ``envs.render`` (one camera, one model).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs.render.geometry import quat_to_mat  # noqa: F401  (one definition, shared with the renderer)

FRONT_EYE = np.array([0.3, 0.0, 0.4], np.float32)
FRONT_TARGET = np.array([0.0, 0.0, -0.2], np.float32)
FRONT_FOVY = 90.0
IMAGE_HW = (256, 256)


def _front_frame():
    f = FRONT_TARGET - FRONT_EYE
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r = r / np.linalg.norm(r)
    u = np.cross(r, f)
    return f.astype(np.float32), r.astype(np.float32), u.astype(np.float32)


_F, _R, _U = _front_frame()
_FOCAL = (IMAGE_HW[0] / 2) / np.tan(np.deg2rad(FRONT_FOVY) / 2)


def project_front(p) -> jnp.ndarray:
    """World points [..., 3] -> front-image [x, y] pixels (continuous)."""
    d = jnp.asarray(p) - FRONT_EYE
    z = jnp.maximum(d @ _F, 1e-6)
    x = IMAGE_HW[1] / 2 + _FOCAL * (d @ _R) / z
    y = IMAGE_HW[0] / 2 - _FOCAL * (d @ _U) / z
    return jnp.stack([x, y], -1)


def pixel_ray_front(yx):
    """``<y, x>`` pixel -> (origin[3], unit direction[3]) of the front-camera ray."""
    yx = jnp.asarray(yx, jnp.float32)
    dx = (yx[..., 1] - IMAGE_HW[1] / 2) / _FOCAL
    dy = (yx[..., 0] - IMAGE_HW[0] / 2) / _FOCAL
    d = _F + dx[..., None] * _R - dy[..., None] * _U
    return jnp.broadcast_to(FRONT_EYE, d.shape), d / jnp.linalg.norm(d, axis=-1, keepdims=True)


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


def tilt_vector(q):
    """Small-angle roll/pitch error (world x, y) of a body whose upright quat has no tilt."""
    m = quat_to_mat(q)
    zb = m[..., :, 2]                 # body z axis in world
    return jnp.stack([-zb[..., 1], zb[..., 0]], -1)   # (z_body x z_world) components -> torque sign


def ray_boxes(origin, direction, centers, half, mask):
    """Nearest hit of one ray against axis-aligned boxes.

    centers/half: [n, 3]; mask: bool[n] (boxes that may be hit). Returns (t, index) with
    index -1 and t = inf on a miss."""
    inv = 1.0 / jnp.where(jnp.abs(direction) < 1e-9, 1e-9, direction)
    t0 = (centers - half - origin) * inv
    t1 = (centers + half - origin) * inv
    tmin = jnp.max(jnp.minimum(t0, t1), -1)
    tmax = jnp.min(jnp.maximum(t0, t1), -1)
    hit = mask & (tmax >= jnp.maximum(tmin, 0.0))
    t = jnp.where(hit, jnp.maximum(tmin, 0.0), jnp.inf)
    i = jnp.argmin(t)
    return t[i], jnp.where(jnp.isfinite(t[i]), i, -1).astype(jnp.int32)


def ray_table(origin, direction, z=0.0):
    """Hit point of a ray with the horizontal plane at height z."""
    t = (z - origin[2]) / jnp.where(jnp.abs(direction[2]) < 1e-9, -1e-9, direction[2])
    return origin + jnp.maximum(t, 0.0) * direction
