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

import jax.lax as lax
import jax.numpy as jnp
import numpy as np

# MuJoCo mjtGeom values.
PLANE, HFIELD, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH = 0, 1, 2, 3, 4, 5, 6, 7
TYPE_NAMES = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule", ELLIPSOID: "ellipsoid",
              CYLINDER: "cylinder", BOX: "box", HFIELD: "hfield", MESH: "mesh"}
SUPPORTED = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)
CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float32)  # unit box
EDGES = np.array([(i, i | bit) for bit in (1, 2, 4) for i in range(8) if not i & bit], np.int32)   # its 12 edges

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


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _sphere_t(o, d, r):
    a = _dot(d, d)
    b = _dot(o, d)
    c = _dot(o, o) - r * r
    disc = b * b - a * c
    s = jnp.sqrt(jnp.maximum(disc, 0.0))
    t = _first_positive((-b - s) / a, (-b + s) / a)
    return jnp.where(disc >= 0, t, INF)


def _lateral_t(o, d, r, h):
    """Infinite z-cylinder of radius r, clipped to |z| <= h (no caps)."""
    a = d[0] * d[0] + d[1] * d[1]
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] * o[0] + o[1] * o[1] - r * r
    disc = b * b - a * c
    s = jnp.sqrt(jnp.maximum(disc, 0.0))
    ok_a = (disc >= 0) & (a > 1e-20)
    inv_a = 1.0 / jnp.where(a > 1e-20, a, 1.0)
    out = INF
    for t in ((-b + s) * inv_a, (-b - s) * inv_a):
        z = o[2] + t * d[2]
        out = jnp.where(ok_a & (t > T_MIN) & (jnp.abs(z) <= h), t, out)
    return out


def sphere(o, d, size):
    return _sphere_t(o, d, size[0])


def ellipsoid(o, d, size):
    return _sphere_t(tuple(o[i] / size[i] for i in range(3)), tuple(d[i] / size[i] for i in range(3)), 1.0)


def capsule(o, d, size):
    r, h = size[0], size[1]
    t = _lateral_t(o, d, r, h)
    t = jnp.minimum(t, _sphere_t((o[0], o[1], o[2] - h), d, r))
    return jnp.minimum(t, _sphere_t((o[0], o[1], o[2] + h), d, r))


def _safe(x):
    return jnp.where(jnp.abs(x) > 1e-20, x, 1e-20)


def cylinder(o, d, size):
    r, h = size[0], size[1]
    t = _lateral_t(o, d, r, h)
    inv_dz = 1.0 / _safe(d[2])
    for zc in (h, -h):
        tc = (zc - o[2]) * inv_dz
        x = o[0] + tc * d[0]
        y = o[1] + tc * d[1]
        t = jnp.minimum(t, jnp.where((tc > T_MIN) & (x * x + y * y <= r * r), tc, INF))
    return t


def box(o, d, size):
    tnear, tfar = -INF, INF
    for i in range(3):
        inv = 1.0 / _safe(d[i])
        t1 = (-size[i] - o[i]) * inv
        t2 = (size[i] - o[i]) * inv
        tnear = jnp.maximum(tnear, jnp.minimum(t1, t2))
        tfar = jnp.minimum(tfar, jnp.maximum(t1, t2))
    return jnp.where(tnear <= tfar, _first_positive(tnear, tfar), INF)


def plane(o, d, size):
    """One-sided (visible from local +z, like MuJoCo), finite where size > 0."""
    t = -o[2] / _safe(d[2])
    x = o[0] + t * d[0]
    y = o[1] + t * d[1]
    inside_x = (size[0] <= 0) | (jnp.abs(x) <= size[0])
    inside_y = (size[1] <= 0) | (jnp.abs(y) <= size[1])
    return jnp.where((o[2] > 0) & (t > T_MIN) & inside_x & inside_y, t, INF)


_INTERSECT = {PLANE: plane, SPHERE: sphere, CAPSULE: capsule, ELLIPSOID: ellipsoid,
              CYLINDER: cylinder, BOX: box}


def intersect(gtype: int, o, d, size):
    """Ray parameter of the first hit for a static geom type; o, d, size are [..., 3] arrays
    (split into components here so every op stays elementwise and XLA fuses the whole test)."""
    comp = lambda a: tuple(a[..., i] for i in range(3))  # noqa: E731
    return _INTERSECT[gtype](comp(o), comp(d), comp(size))


def local_normal(gtype, p, size):
    """Outward normal at local hit point ``p`` for per-ray geom types ``gtype`` (not normalised)."""
    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    r, h = size[..., 0], size[..., 1]
    zero, one = jnp.zeros_like(px), jnp.ones_like(px)
    rho2 = px * px + py * py
    # cylinder: cap if the point is closer to a cap plane than to the side wall
    on_cap = jnp.abs(h - jnp.abs(pz)) < jnp.abs(r - jnp.sqrt(rho2))
    ax, ay, az = (jnp.abs(p[..., i]) / jnp.maximum(size[..., i], 1e-9) for i in range(3))
    bx = (ax >= ay) & (ax >= az)
    by = ~bx & (ay >= az)
    bz = ~bx & ~by
    s2 = jnp.maximum(size * size, 1e-12)
    cz = pz - jnp.clip(pz, -h, h)
    sel = lambda plane_, sph, ell, cap, cyl, bx_: jnp.where(  # noqa: E731
        gtype == PLANE, plane_, jnp.where(gtype == SPHERE, sph, jnp.where(gtype == ELLIPSOID, ell, jnp.where(
            gtype == CAPSULE, cap, jnp.where(gtype == CYLINDER, cyl, bx_)))))
    nx = sel(zero, px, px / s2[..., 0], px, jnp.where(on_cap, zero, px), jnp.where(bx, jnp.sign(px), zero))
    ny = sel(zero, py, py / s2[..., 1], py, jnp.where(on_cap, zero, py), jnp.where(by, jnp.sign(py), zero))
    nz = sel(one, pz, pz / s2[..., 2], cz, jnp.where(on_cap, jnp.sign(pz), zero), jnp.where(bz, jnp.sign(pz), zero))
    return jnp.stack([nx, ny, nz], -1)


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


def half_extent_along(gtype: np.ndarray, size, half, a):
    """Half-extent of each geom along unit axes: ``gtype`` int[G] (static), ``size`` [G,3], ``half``
    [G,3] (``bound_half_extents``), ``a`` [G,K,3] the K axes' components in each geom's local frame
    -> [G,K]. Exact for every closed primitive (a box's projected half-width, a capsule's segment
    plus radius, a cylinder's axis plus its disc, an ellipsoid's support), the local box's for a plane."""
    gtype = np.asarray(gtype)[:, None]
    size, half, a = jnp.asarray(size)[:, None], jnp.asarray(half)[:, None], jnp.asarray(a)
    az = jnp.abs(a[..., 2])
    box = jnp.sum(jnp.abs(a) * half, -1)
    ellipsoid = jnp.sqrt(jnp.sum((a * size) ** 2, -1))
    capsule = az * size[..., 1] + size[..., 0]
    cylinder = az * size[..., 1] + size[..., 0] * jnp.sqrt(jnp.maximum(1.0 - az * az, 0.0))
    return jnp.where(gtype == SPHERE, size[..., 0], jnp.where(gtype == ELLIPSOID, ellipsoid, jnp.where(
        gtype == CAPSULE, capsule, jnp.where(gtype == CYLINDER, cylinder, box))))


def mv(rot, v):
    """``rot @ v`` for [..., 3, 3] x [..., 3], written elementwise so XLA fuses it into the
    surrounding per-pixel kernel (a dot_general with batch dims would be materialised)."""
    return rot[..., :, 0] * v[..., 0:1] + rot[..., :, 1] * v[..., 1:2] + rot[..., :, 2] * v[..., 2:3]


def mtv(rot, v):
    """``rot.T @ v`` (world/camera -> local), elementwise like ``mv``."""
    return rot[..., 0, :] * v[..., 0:1] + rot[..., 1, :] * v[..., 1:2] + rot[..., 2, :] * v[..., 2:3]


def min_and_argmin(t):
    """(min, argmin) over the last axis in one variadic reduce (fusable with its producer)."""
    idx = lax.broadcasted_iota(jnp.int32, t.shape, t.ndim - 1)

    def pick(a, b):
        (ta, ia), (tb, ib) = a, b
        take_b = (tb < ta) | ((tb == ta) & (ib < ia))
        return jnp.where(take_b, tb, ta), jnp.where(take_b, ib, ia)

    return lax.reduce((t, idx), (jnp.array(jnp.inf, t.dtype), jnp.int32(2 ** 30)), pick, (t.ndim - 1,))
