"""One fused ray-casting kernel per image tile (Pallas): ``Renderer(impl="fused")``.

Why: the XLA path (``Renderer._render_pairs``) is a chain of full-image passes. Its work-list
scatters, the surface, shadow and compose steps each read and write per-pixel arrays in device
memory. On an H100 its 2048-world frame is 133 kernels, none above 2 ms, but most of them touch
every pixel (its profile: BENCHMARKS.md, Rendering). Here one program per (world, tile) keeps a tile's
pixels in registers from the first ray test to the last store: the nearest hit and its normal,
colour and entity, then the shadow ray, then Lambert shading. Device memory sees only the small
per-world tables and the outputs.

Same scene, cameras and culling as the XLA path, so the pictures agree with it (tests/test_render.py):
- Per world (XLA, ``_world_tables``): geoms in the camera frame, the screen overlap [tiles, geoms]
  of ``Renderer._frame_setup``, and per culled geom type a work list in (tile, geom) order with the
  per-world capacity ``Renderer.pair_caps`` (the same ``worklists.compact``). The list is sorted by tile, so
  each tile reads its own range [start, end) of it (CSR); items past the capacity are dropped and
  counted, as in the XLA path.
- Per tile (the kernel): unculled geoms (the table) at every pixel, then the tile's range of
  each culled type's list, keeping the nearest hit. Shadow rays test each culled geom whose
  extent across the light overlaps the bounds of the tile's lit points in light space (the
  test of ``Renderer._light_overlap``), so shadow work needs no list and drops nothing. The test
  runs on vectors: per culled type, the light-space extents of all its geoms (one row each of
  ``_light_rows``, padded to a power of two) give one overlap mask per tile, and a loop visits only
  its set entries (the next one is a min-reduction over the mask). An earlier version of the kernel
  looped over every culled geom with a scalar test each (on VideoUnmask's 109 culled geoms, ~2 of
  them overlap a tile's lit points on average).
- Differences from the XLA path: the XLA path keeps the nearest hit as a packed (depth, geom) key
  (depth to ``32 - geom bits`` bits) and rounds colours half to even; here depth keeps all its bits,
  ties go to the geom tested first, and colours round half up. So a few pixels on exact ties or
  edges can differ (the tests bound how many).

On a GPU the kernel lowers through Pallas' Triton backend (``num_warps``); on a CPU it runs in
Pallas' interpreter (slow: for tests and small images). The tile side must be a power of two.
"""
from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.experimental import pallas as pl

from envs.render import geometry as G
from envs.render.worklists import compact, light_basis

# Fields of one geom in the per-world table (float32): centre c (camera frame), rotation r
# (row-major, local -> camera), size, colour, visible, entity.
F_C, F_R, F_S, F_RGB, F_VIS, F_ENT = 0, 3, 12, 15, 18, 19
NF = 20
# Rows of the per-world light-space extents of one culled type (``_light_rows``): top / bottom across
# the light (u, v) and the top towards it; an invisible geom or a padding slot never overlaps.
L_TOP_U, L_BOT_U, L_TOP_V, L_BOT_V, L_TOP_L = range(5)
NL = 5
FAR_OFF = 1e30

# Per-world parameters: the light direction and the two axes across it, camera frame.
W_LIGHT, W_U, W_V = 0, 3, 6
NW = 16


def _pad(n: int) -> int:
    """Vector length of a culled type's extents in the kernel: a power of two >= n (Triton's
    blocks), at least 16."""
    return max(16, 1 << max(0, int(n - 1).bit_length()))


def _world_tables(rend, cam, caps, xpos, xquat, geom_rgba):
    """One world -> (world params [NW], geom table [G*NF], light-space rows [sum of NL * _pad(Gg)],
    per culled group (list [cap] of compact geom ids, ranges [T*2] (start, end)), dropped int32,
    items per type)."""
    _, rgba, vis, crot, c, r, overlap, _ = rend._frame_setup(xpos, xquat, geom_rgba, cam)
    light = crot.T @ jnp.asarray(rend.to_light)
    basis = light_basis(light)                       # the shadow culling's frame, as _light_overlap's
    top, bot = rend._light_extent(c, r, basis)
    ng = len(rend.geom_ids)
    table = jnp.concatenate([
        c, r.reshape(ng, 9), jnp.asarray(rend.g_size), rgba[rend.geom_ids, :3], vis[:, None].astype(jnp.float32),
        jnp.asarray(rend.g_entity, jnp.float32)[:, None]], -1)
    assert table.shape[-1] == NF
    wp = jnp.concatenate([light, basis[:, 0], basis[:, 1], jnp.zeros(NW - 9, jnp.float32)])
    lists, dropped, items = [], jnp.int32(0), {}
    for grp in rend.groups:
        if not grp.culled:
            continue
        k = G.TYPE_NAMES[grp.gtype]
        ov = overlap[:, grp.gids]                                                     # [T, Gg]
        ntiles, ngg = ov.shape
        item, _, n = compact(ov, caps[k], 0)
        per_tile = jnp.sum(ov, -1, dtype=jnp.int32)
        start = jnp.cumsum(per_tile) - per_tile
        rng = jnp.stack([jnp.minimum(start, caps[k]), jnp.minimum(start + per_tile, caps[k])], -1)
        lists.append((jnp.asarray(grp.gids)[item % ngg], rng.reshape(-1)))
        items[k] = n
        dropped = dropped + jnp.maximum(n - caps[k], 0)
    return wp, table.reshape(-1), _light_rows(rend, top, bot, vis), lists, dropped, items


def _light_rows(rend, top, bot, vis):
    """Per culled group, its geoms' light-space extents as NL rows of ``_pad(Gg)`` (invisible geoms
    and padding slots: a top below anything and a bottom above), concatenated -> [sum NL * pad]."""
    rows = []
    for grp in rend.groups:
        if not grp.culled:
            continue
        n, pad = len(grp.gids), _pad(len(grp.gids))
        gt, gb, gv = top[grp.gids], bot[grp.gids], vis[grp.gids]
        up = lambda x, fill: jnp.pad(jnp.where(gv, x, fill), (0, pad - n), constant_values=fill)  # noqa: E731
        rows += [up(gt[:, 0], -FAR_OFF), up(gb[:, 0], FAR_OFF), up(gt[:, 1], -FAR_OFF), up(gb[:, 1], FAR_OFF),
                 up(gt[:, 2], -FAR_OFF)]
    return jnp.concatenate(rows)


def _normal(gtype, p, s):
    """Outward local normal (not normalised) of a static geom type at local point p (tuple), as
    ``G.local_normal``."""
    px, py, pz = p
    zero = jnp.zeros_like(px)
    sign = lambda x: jnp.where(x > 0, 1.0, jnp.where(x < 0, -1.0, 0.0))  # noqa: E731
    if gtype == G.PLANE:
        return zero, zero, zero + 1.0
    if gtype == G.SPHERE:
        return px, py, pz
    if gtype == G.ELLIPSOID:
        return tuple(q / jnp.maximum(si * si, 1e-12) for q, si in zip(p, s))
    r, h = s[0], s[1]
    if gtype == G.CAPSULE:
        return px, py, pz - jnp.minimum(jnp.maximum(pz, -h), h)
    if gtype == G.CYLINDER:
        on_cap = jnp.abs(h - jnp.abs(pz)) < jnp.abs(r - jnp.sqrt(px * px + py * py))
        return jnp.where(on_cap, zero, px), jnp.where(on_cap, zero, py), jnp.where(on_cap, sign(pz), zero)
    ax, ay, az = (jnp.abs(q) / jnp.maximum(si, 1e-9) for q, si in zip(p, s))
    bx = (ax >= ay) & (ax >= az)
    by = ~bx & (ay >= az)
    bz = ~bx & ~by
    return jnp.where(bx, sign(px), zero), jnp.where(by, sign(py), zero), jnp.where(bz, sign(pz), zero)


def _kernel_fn(rend, cam, caps):
    """The per-tile kernel for ``rend`` and ``cam`` (statics closed over)."""
    tile, W, H = rend.tile, rend.width, rend.height
    ntx, ntiles = rend.ntx, rend.nty * rend.ntx
    ng = len(rend.geom_ids)
    f = float(rend.focal(cam))
    culled = [grp for grp in rend.groups if grp.culled]
    dense = [grp for grp in rend.groups if not grp.culled]
    cap = [caps[G.TYPE_NAMES[grp.gtype]] for grp in culled]
    offs = np.cumsum([0] + [len(grp.gids) for grp in culled]).tolist()
    pads = [_pad(len(grp.gids)) for grp in culled]
    loffs = np.cumsum([0] + [NL * p for p in pads]).tolist()   # group k's rows in a world's light rows
    nlrow = loffs[-1]
    bg = [float(x) for x in rend.background]
    amb, dif, head_k, far = rend.ambient, rend.diffuse, rend.headlight, rend.far
    shadows = rend.shadows

    def kernel(wp_ref, tab_ref, cgid_ref, lrow_ref, *refs):
        nl = len(culled)
        lists, ranges = refs[:nl], refs[nl:2 * nl]
        r_ref, g_ref, b_ref, depth_ref, seg_ref = refs[2 * nl:]
        b, ty, tx = pl.program_id(0), pl.program_id(1), pl.program_id(2)
        tid = ty * ntx + tx
        v = (ty * tile + lax.broadcasted_iota(jnp.int32, (tile, tile), 0)).astype(jnp.float32)
        u = (tx * tile + lax.broadcasted_iota(jnp.int32, (tile, tile), 1)).astype(jnp.float32)
        dx = (u - (W - 1) / 2) / f
        dy = -(v - (H - 1) / 2) / f
        dz = jnp.full_like(dx, -1.0)

        def load(g):
            base = (b * ng + g) * NF
            val = lambda k: tab_ref[base + k]  # noqa: E731
            c = tuple(val(F_C + i) for i in range(3))
            rot = tuple(tuple(val(F_R + 3 * i + j) for j in range(3)) for i in range(3))
            s = tuple(val(F_S + i) for i in range(3))
            return c, rot, s, val

        def primary(gtype, g, carry):
            best, nx, ny, nz, cr, cg, cb, ent = carry
            c, rot, s, val = load(g)
            ol = tuple(-(rot[0][i] * c[0] + rot[1][i] * c[1] + rot[2][i] * c[2]) for i in range(3))
            dl = tuple(rot[0][i] * dx + rot[1][i] * dy + rot[2][i] * dz for i in range(3))
            t = G._INTERSECT[gtype](ol, dl, s)
            better = (t < best) & (val(F_VIS) > 0.5)
            tt = jnp.where(better, t, 0.0)
            nloc = _normal(gtype, tuple(o + tt * q for o, q in zip(ol, dl)), s)
            n = tuple(rot[i][0] * nloc[0] + rot[i][1] * nloc[1] + rot[i][2] * nloc[2] for i in range(3))
            pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
            return (pick(t, best), pick(n[0], nx), pick(n[1], ny), pick(n[2], nz), pick(val(F_RGB), cr),
                    pick(val(F_RGB + 1), cg), pick(val(F_RGB + 2), cb), pick(val(F_ENT), ent))

        zero = jnp.zeros_like(dx)
        carry = (jnp.full_like(dx, jnp.inf), zero, zero, zero, zero, zero, zero, zero)
        for grp in dense:
            for g in grp.gids:
                carry = primary(grp.gtype, int(g), carry)
        for k, grp in enumerate(culled):
            lo = ranges[k][(b * ntiles + tid) * 2]
            hi = ranges[k][(b * ntiles + tid) * 2 + 1]
            carry = lax.fori_loop(lo, hi, lambda i, cr_, k=k, grp=grp: primary(
                grp.gtype, lists[k][b * cap[k] + i], cr_), carry)
        best, nx, ny, nz, cr, cg, cb, ent = carry

        hit = best < jnp.inf
        t0 = jnp.where(hit, best, 0.0)
        norm = jnp.maximum(jnp.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
        nx, ny, nz = nx / norm, ny / norm, nz / norm
        flip = (nx * dx + ny * dy + nz * dz) > 0
        nx, ny, nz = jnp.where(flip, -nx, nx), jnp.where(flip, -ny, ny), jnp.where(flip, -nz, nz)
        wl = lambda i: wp_ref[b * NW + i]  # noqa: E731
        light = (wl(W_LIGHT), wl(W_LIGHT + 1), wl(W_LIGHT + 2))
        lam = jnp.maximum(nx * light[0] + ny * light[1] + nz * light[2], 0.0)
        if shadows:
            q = (t0 * dx + 1e-4 * nx, t0 * dy + 1e-4 * ny, t0 * dz + 1e-4 * nz)
            active = hit & (lam > 0)
            axes = [tuple(wl(base + i) for i in range(3)) for base in (W_U, W_V, W_LIGHT)]
            big = 1e9
            proj = [q[0] * a[0] + q[1] * a[1] + q[2] * a[2] for a in axes]
            lo = [jnp.min(jnp.where(active, x, big)) for x in proj]
            hi = [jnp.max(jnp.where(active, x, -big)) for x in proj]
            shadow = jnp.zeros(dx.shape, jnp.int32)
            for k, grp in enumerate(culled):
                pad = pads[k]
                row = lambda i, k=k, pad=pad: lrow_ref[pl.ds(b * nlrow + loffs[k] + i * pad, pad)]  # noqa: E731
                ov = ((row(L_TOP_U) >= lo[0]) & (row(L_BOT_U) <= hi[0]) & (row(L_TOP_V) >= lo[1])
                      & (row(L_BOT_V) <= hi[1]) & (row(L_TOP_L) >= lo[2]))
                slot = lax.broadcasted_iota(jnp.int32, (pad,), 0)
                after = lambda j, ov=ov, slot=slot, pad=pad: jnp.min(  # noqa: E731
                    jnp.where(ov & (slot > j), slot, pad))          # the next overlapping slot after j

                def body(state, grp=grp, k=k, after=after):
                    j, sh = state
                    c, rot, s, _ = load(cgid_ref[offs[k] + j])
                    ol = tuple(rot[0][i] * (q[0] - c[0]) + rot[1][i] * (q[1] - c[1]) + rot[2][i] * (q[2] - c[2])
                               for i in range(3))
                    dl = tuple(rot[0][i] * light[0] + rot[1][i] * light[1] + rot[2][i] * light[2]
                               for i in range(3))
                    t = G._INTERSECT[grp.gtype](ol, dl, s)
                    return after(j), jnp.maximum(sh, (t < jnp.inf).astype(jnp.int32))

                _, shadow = lax.while_loop(lambda state, pad=pad: state[0] < pad, body, (after(-1), shadow))
            lam = lam * jnp.where(active & (shadow > 0), 0.0, 1.0)
        head = -(nx * dx + ny * dy + nz * dz) * lax.rsqrt(dx * dx + dy * dy + dz * dz)
        shade = amb + dif * lam + head_k * head
        for ref, col, back in ((r_ref, cr, bg[0]), (g_ref, cg, bg[1]), (b_ref, cb, bg[2])):
            x = jnp.where(hit, col * shade, back)
            ref[...] = jnp.minimum(jnp.maximum(jnp.floor(x * 255.0 + 0.5), 0.0), 255.0).astype(jnp.uint8)
        depth_ref[...] = jnp.where(hit, best, far).astype(jnp.float32)
        seg_ref[...] = jnp.where(hit, ent, 0.0).astype(jnp.int32)

    return kernel, culled


def render_batch(rend, xpos, xquat, geom_rgba, camera, *, interpret: Optional[bool] = None,
                 num_warps: int = 4):
    """``rend``'s pictures for B worlds through the fused kernel: (rgb uint8 [B,H,W,3], depth f32
    [B,H,W], seg int32 [B,H,W], dropped int32 [B], items per culled type int32 [B]).
    ``interpret``: run Pallas' interpreter (default: on a CPU backend)."""
    cam = rend.camera(camera)
    caps = rend.pair_caps(cam)
    xpos, xquat, geom_rgba = (jnp.asarray(a, jnp.float32) for a in (xpos, xquat, geom_rgba))
    nb = xpos.shape[0]
    wp, tab, lrow, lists, dropped, items = jax.vmap(lambda p, q, g: _world_tables(rend, cam, caps, p, q, g))(
        xpos, xquat, geom_rgba)
    kernel, culled = _kernel_fn(rend, cam, caps)
    cgid = np.concatenate([grp.gids for grp in culled] + [np.zeros(1, np.int32)]).astype(np.int32)
    flat = [wp.reshape(-1), tab.reshape(-1), jnp.asarray(cgid), lrow.reshape(-1)]
    flat += [lst.reshape(-1) for lst, _ in lists] + [rng.reshape(-1) for _, rng in lists]
    tile, hp, wpx = rend.tile, rend.nty * rend.tile, rend.ntx * rend.tile
    if interpret is None:
        interpret = jax.default_backend() == "cpu"
    out_block = pl.BlockSpec((None, tile, tile), lambda b, i, j: (b, i, j))
    full = lambda a: pl.BlockSpec(a.shape, lambda b, i, j: (0,) * a.ndim)  # noqa: E731
    params = {}
    if not interpret:
        from jax.experimental.pallas import triton as plt
        params = {"compiler_params": plt.CompilerParams(num_warps=num_warps, num_stages=1)}
    shapes = [jax.ShapeDtypeStruct((nb, hp, wpx), jnp.uint8)] * 3 + [
        jax.ShapeDtypeStruct((nb, hp, wpx), jnp.float32), jax.ShapeDtypeStruct((nb, hp, wpx), jnp.int32)]
    r8, g8, b8, depth, seg = pl.pallas_call(
        kernel, out_shape=shapes, grid=(nb, rend.nty, rend.ntx), in_specs=[full(a) for a in flat],
        out_specs=[out_block] * 5, interpret=interpret, name="fused_raycast", **params)(*flat)
    H, W = rend.height, rend.width
    rgb = jnp.stack([r8, g8, b8], -1)[:, :H, :W]
    return rgb, depth[:, :H, :W], seg[:, :H, :W], dropped, items


def check_tile(tile: int) -> None:
    """``Renderer(impl="fused")``'s checks: a power-of-two tile, and on a GPU Pallas' Triton backend
    (deprecated in JAX 0.11; a JAX without it gets this error instead of a failed compile)."""
    if tile & (tile - 1):
        raise ValueError(f"Renderer(impl='fused', tile={tile}): the fused kernel needs a power-of-two tile side")
    if jax.default_backend() == "gpu":
        try:
            from jax.experimental.pallas import triton  # noqa: F401
        except ImportError as e:
            raise ValueError(f"Renderer(impl='fused'): this JAX ({jax.__version__}) has no Pallas Triton backend "
                             f"({e}); use impl='xla'") from None


__all__ = ["render_batch", "check_tile"]
