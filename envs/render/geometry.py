"""Ray-primitive intersection and surface normals in a geom's local frame (pure jnp).

Every function takes ray origins ``o[..., 3]`` and directions ``d[..., 3]`` already in the
geom's local frame (MuJoCo conventions: capsule and cylinder along local z with half-length
``size[1]``, box half-sizes ``size[:3]``, plane z = 0 with half-extents ``size[:2]``, 0 meaning
infinite). Directions need not be unit length: the returned ``t`` is in units of ``d``, so a
camera ray ``(x, y, -1)`` yields depth along the optical axis directly. A miss is ``inf``.
Rays that start inside a closed primitive return the exit hit (used only by shadow rays that
start on a surface).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

# MuJoCo mjtGeom values.
PLANE, HFIELD, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH = 0, 1, 2, 3, 4, 5, 6, 7
TYPE_NAMES = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule", ELLIPSOID: "ellipsoid",
              CYLINDER: "cylinder", BOX: "box", HFIELD: "hfield", MESH: "mesh"}
SUPPORTED = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)

T_MIN = 1e-6
INF = jnp.inf


def quat_to_mat(q):
    """MuJoCo quaternion (w, x, y, z) -> rotation matrix, batched over leading axes."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quat_to_mat_np(q):
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _first_positive(t0, t1):
    return jnp.where(t0 > T_MIN, t0, jnp.where(t1 > T_MIN, t1, INF))


def _sphere_t(o, d, r):
    a = jnp.sum(d * d, -1)
    b = jnp.sum(o * d, -1)
    c = jnp.sum(o * o, -1) - r * r
    disc = b * b - a * c
    s = jnp.sqrt(jnp.maximum(disc, 0.0))
    t = _first_positive((-b - s) / a, (-b + s) / a)
    return jnp.where(disc >= 0, t, INF)


def _lateral_t(o, d, r, h):
    """Infinite z-cylinder of radius r, clipped to |z| <= h (no caps)."""
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r * r
    disc = b * b - a * c
    s = jnp.sqrt(jnp.maximum(disc, 0.0))
    a_safe = jnp.where(a > 1e-20, a, 1.0)
    out = INF
    for t in ((-b + s) / a_safe, (-b - s) / a_safe):
        z = o[..., 2] + t * d[..., 2]
        ok = (disc >= 0) & (a > 1e-20) & (t > T_MIN) & (jnp.abs(z) <= h)
        out = jnp.where(ok, t, out)
    return out


def sphere(o, d, size):
    return _sphere_t(o, d, size[..., 0])


def ellipsoid(o, d, size):
    return _sphere_t(o / size, d / size, 1.0)


def capsule(o, d, size):
    r, h = size[..., 0], size[..., 1]
    cap = jnp.stack([jnp.zeros_like(h), jnp.zeros_like(h), h], -1)
    t = _lateral_t(o, d, r, h)
    t = jnp.minimum(t, _sphere_t(o - cap, d, r))
    return jnp.minimum(t, _sphere_t(o + cap, d, r))


def cylinder(o, d, size):
    r, h = size[..., 0], size[..., 1]
    t = _lateral_t(o, d, r, h)
    dz = jnp.where(jnp.abs(d[..., 2]) > 1e-20, d[..., 2], 1e-20)
    for zc in (h, -h):
        tc = (zc - o[..., 2]) / dz
        x = o[..., 0] + tc * d[..., 0]
        y = o[..., 1] + tc * d[..., 1]
        ok = (tc > T_MIN) & (x * x + y * y <= r * r)
        t = jnp.minimum(t, jnp.where(ok, tc, INF))
    return t


def box(o, d, size):
    dd = jnp.where(jnp.abs(d) > 1e-20, d, 1e-20)
    inv = 1.0 / dd
    t1 = (-size - o) * inv
    t2 = (size - o) * inv
    tnear = jnp.max(jnp.minimum(t1, t2), -1)
    tfar = jnp.min(jnp.maximum(t1, t2), -1)
    t = _first_positive(tnear, tfar)
    return jnp.where(tnear <= tfar, t, INF)


def plane(o, d, size):
    """One-sided (visible from local +z, like MuJoCo), finite where size > 0."""
    dz = jnp.where(jnp.abs(d[..., 2]) > 1e-20, d[..., 2], 1e-20)
    t = -o[..., 2] / dz
    x = o[..., 0] + t * d[..., 0]
    y = o[..., 1] + t * d[..., 1]
    inside_x = (size[..., 0] <= 0) | (jnp.abs(x) <= size[..., 0])
    inside_y = (size[..., 1] <= 0) | (jnp.abs(y) <= size[..., 1])
    ok = (o[..., 2] > 0) & (t > T_MIN) & inside_x & inside_y
    return jnp.where(ok, t, INF)


INTERSECT = {PLANE: plane, SPHERE: sphere, CAPSULE: capsule, ELLIPSOID: ellipsoid,
             CYLINDER: cylinder, BOX: box}


def local_normal(gtype, p, size):
    """Outward normal at local hit point ``p`` for per-ray geom types ``gtype`` (not normalised)."""
    r, h = size[..., 0], size[..., 1]
    zero = jnp.zeros_like(r)
    n_plane = jnp.stack([zero, zero, jnp.ones_like(r)], -1)
    n_sphere = p
    n_ell = p / jnp.maximum(size * size, 1e-12)
    n_caps = p - jnp.stack([zero, zero, jnp.clip(p[..., 2], -h, h)], -1)
    rho = jnp.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2)
    on_cap = jnp.abs(h - jnp.abs(p[..., 2])) < jnp.abs(r - rho)
    n_cyl = jnp.where(on_cap[..., None], jnp.stack([zero, zero, jnp.sign(p[..., 2])], -1),
                      jnp.stack([p[..., 0], p[..., 1], zero], -1))
    rel = jnp.abs(p) / jnp.maximum(size, 1e-9)
    axis = jnp.argmax(rel, -1)
    n_box = jnp.where(jnp.arange(3) == axis[..., None], jnp.sign(p), 0.0)
    gtype = gtype[..., None]
    n = jnp.where(gtype == PLANE, n_plane,
        jnp.where(gtype == SPHERE, n_sphere,
        jnp.where(gtype == ELLIPSOID, n_ell,
        jnp.where(gtype == CAPSULE, n_caps,
        jnp.where(gtype == CYLINDER, n_cyl, n_box)))))
    return n


def bound_half_extents(gtype: int, size) -> np.ndarray:
    """Half-extents of the local axis-aligned box that contains the primitive (host, static)."""
    size = np.asarray(size, np.float64)
    if gtype == SPHERE:
        return np.array([size[0]] * 3)
    if gtype == CAPSULE:
        return np.array([size[0], size[0], size[1] + size[0]])
    if gtype == CYLINDER:
        return np.array([size[0], size[0], size[1]])
    if gtype in (BOX, ELLIPSOID):
        return size[:3].copy()
    if gtype == PLANE:
        big = 1e3
        return np.array([size[0] if size[0] > 0 else big, size[1] if size[1] > 0 else big, 0.0])
    raise ValueError(f"unsupported geom type {TYPE_NAMES.get(gtype, gtype)}")
