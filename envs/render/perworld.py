"""The renderer's per-world path: one world's picture (``render``, ``render_debug``).

Both culling schemes start from ``_frame_setup`` (geoms in the camera frame, the tile-geom screen
overlap: bounding rectangle and swept sphere). ``cull="pairs"`` (the default): per world, the
(tile, geom) overlaps of each culled geom type are compacted into a fixed-capacity work list
(``worklists.compact``, capacities ``Renderer.pair_caps``); each item intersects its tile's pixels
with its geom and a scatter-min of packed (depth, geom) keys keeps the nearest hit; shadow rays use
the same scheme in light space. ``cull="tiles"``: each tile keeps its ``k_cull`` nearest overlapping
geoms per type (``lax.top_k``). Batch worlds with ``jax.vmap`` at the call site.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.render import geometry as G
from envs.render.worklists import compact, light_basis


class PerWorldPath:
    """Mixin of ``Renderer`` (it reads the renderer's static tables): one world's picture."""

    def render(self, xpos, xquat, geom_rgba, camera):
        rgb, depth, seg, _, _ = self._render(xpos, xquat, geom_rgba, camera)
        return rgb, depth, seg

    def render_debug(self, xpos, xquat, geom_rgba, camera):
        """As ``render`` plus (dropped int32, info). ``dropped``: ``cull="pairs"``, the work items its
        lists had no room for (those geoms are missing from the picture, or their shadows);
        ``cull="tiles"``, the (tile, type) pairs whose candidates overflowed ``k_cull``. ``info``:
        ``overflow`` (bool, dropped > 0) and, for ``cull="pairs"``, per key of ``pair_caps(camera)``
        the items that list was asked to hold (int32; over the capacity = dropped)."""
        return self._render(xpos, xquat, geom_rgba, camera)

    def _frame_setup(self, xpos, xquat, geom_rgba, camera):
        """What both culling schemes start from: (focal, rgba, visible[G], camera rotation, geoms in
        the camera frame (c [G,3], r [G,3,3]), tile-geom screen overlap [T,G], nearest depth [G])."""
        cam = self.camera(camera)
        f = self.focal(cam)
        xpos, xquat = jnp.asarray(xpos, jnp.float32), jnp.asarray(xquat, jnp.float32)
        geom_rgba = jnp.asarray(geom_rgba, jnp.float32)
        vis = self._visible(geom_rgba)
        cpos, crot = self.camera_pose(cam, xpos, xquat)
        c, r = self._geoms_in(cpos, crot, xpos, xquat)
        bounds, on_screen, near_z = self._screen_bounds(c, r, vis, f)
        rect = jnp.asarray(self._tile_rect)
        overlap = ((bounds[None, :, 1] >= rect[:, None, 0] - 0.5) & (bounds[None, :, 0] <= rect[:, None, 1] + 0.5)
                   & (bounds[None, :, 3] >= rect[:, None, 2] - 0.5) & (bounds[None, :, 2] <= rect[:, None, 3] + 0.5)
                   & on_screen[None] & self._swept_overlap(c, r, f))                   # [T, G]
        return f, geom_rgba, vis, crot, c, r, overlap, near_z

    def _screen_bounds(self, c, r, vis, f):
        """Per geom: pixel rect [G,4] (x_lo, x_hi, y_lo, y_hi) of its local bounding box clipped to
        the near plane (corners in front plus edge/near-plane crossings), on-screen flag, nearest depth."""
        corners = c[:, None] + G.mv(r[:, None], G.CORNERS[None] * self.g_half[:, None])     # [G,8,3]
        near = 1e-3
        z = -corners[..., 2]
        a, b = corners[:, G.EDGES[:, 0]], corners[:, G.EDGES[:, 1]]                           # [G,12,3]
        za, zb = z[:, G.EDGES[:, 0]], z[:, G.EDGES[:, 1]]
        cross = (za - near) * (zb - near) < 0
        s = jnp.clip((za - near) / jnp.where(cross, za - zb, 1.0), 0.0, 1.0)
        pts = jnp.concatenate([corners, a + s[..., None] * (b - a)], 1)                   # [G,20,3]
        ok = jnp.concatenate([z >= near, cross], 1)
        zp = jnp.maximum(-pts[..., 2], near)
        x = (self.width - 1) / 2 + f * pts[..., 0] / zp
        y = (self.height - 1) / 2 - f * pts[..., 1] / zp
        big = 1e9
        lo_x, hi_x = jnp.min(jnp.where(ok, x, big), -1), jnp.max(jnp.where(ok, x, -big), -1)
        lo_y, hi_y = jnp.min(jnp.where(ok, y, big), -1), jnp.max(jnp.where(ok, y, -big), -1)
        return jnp.stack([lo_x, hi_x, lo_y, hi_y], -1), vis & ok.any(-1), z.min(-1)

    def _swept_overlap(self, c, r, f):
        """Second screen-space cull, ANDed with the bounding rectangle's: each geom lies within
        ``g_seg_radius`` of a segment along its local axis ``g_axis`` (half-length ``g_seg_half``), so
        its image lies within rho of the projected segment, rho = f r sqrt(1 + t^2) / (z_min - r)
        (t: the segment's largest off-axis slope |xy| / z, z_min its nearest depth). A tile overlaps
        if its centre is within rho plus its half-diagonal (to its outer pixel centres). Much tighter
        than the rectangle for long geoms across the view (arm links, walls seen at an angle);
        geoms reaching within 1 mm of the camera plane pass. -> bool [T, G]."""
        axis = r[np.arange(len(self.geom_ids)), :, self.g_axis]                        # [G,3] camera frame
        h, rad = jnp.asarray(self.g_seg_half)[:, None], jnp.asarray(self.g_seg_radius)
        ends = jnp.stack([c + h * axis, c - h * axis], 1)                               # [G,2,3]
        z = -ends[..., 2]
        zmin = jnp.min(z, 1)
        near = zmin - rad > 1e-3
        zs = jnp.where(near[:, None], z, 1.0)
        xy = ends[..., :2] / zs[..., None]                                              # slopes [G,2,2]
        slope = jnp.sqrt(jnp.max(jnp.sum(xy * xy, -1), 1))
        rho = f * rad * jnp.sqrt(1.0 + slope * slope) / jnp.where(near, zmin - rad, 1.0)
        a = jnp.stack([(self.width - 1) / 2 + f * xy[:, 0, 0], (self.height - 1) / 2 - f * xy[:, 0, 1]], -1)
        b = jnp.stack([(self.width - 1) / 2 + f * xy[:, 1, 0], (self.height - 1) / 2 - f * xy[:, 1, 1]], -1)
        rect = jnp.asarray(self._tile_rect)
        q = jnp.stack([(rect[:, 0] + rect[:, 1]) / 2, (rect[:, 2] + rect[:, 3]) / 2], -1)   # tile centres [T,2]
        ab = b - a
        s = jnp.clip(jnp.sum((q[:, None] - a[None]) * ab[None], -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12),
                     0.0, 1.0)                                                         # [T,G]
        dist = jnp.linalg.norm(q[:, None] - (a[None] + s[..., None] * ab[None]), axis=-1)
        reach = rho + np.sqrt(2.0) * (self.tile - 1) / 2 + 0.5
        return ~near[None] | (dist <= reach[None])

    def _candidates(self, grp, overlap, score, k):
        """Per tile up to k candidate geoms of a group: (compact ids [T,k], valid [T,k])."""
        gids = jnp.asarray(grp.gids)
        if len(grp.gids) <= k:
            return jnp.broadcast_to(gids, overlap.shape), overlap
        vals, loc = jax.lax.top_k(jnp.where(overlap, score, -jnp.inf), k)
        return gids[loc], vals > -jnp.inf

    def _render(self, xpos, xquat, geom_rgba, camera):
        if self.impl == "fused":   # a batch of one world (under a caller's vmap, Pallas adds a grid axis)
            rgb, depth, seg, dropped, info = self._render_fused(*(jnp.asarray(a)[None] for a in (
                xpos, xquat, geom_rgba)), camera)
            return rgb[0], depth[0], seg[0], dropped[0], {k: v[0] if jnp.ndim(v) else v for k, v in info.items()
                                                           if k != "path"}
        if self.cull == "pairs":
            return self._render_pairs(xpos, xquat, geom_rgba, camera)
        f, geom_rgba, vis, crot, c, r, overlap, near_z = self._frame_setup(xpos, xquat, geom_rgba, camera)
        ntiles = overlap.shape[0]
        cand, overflow = [], jnp.int32(0)
        for grp in self.groups:
            if grp.culled:
                ov = overlap[:, grp.gids]
                k = self.k_cull[G.TYPE_NAMES[grp.gtype]]
                overflow = overflow + jnp.sum(ov.sum(-1) > k)
                cand.append(self._candidates(grp, ov, -near_z[grp.gids][None], k))
            else:
                cand.append((jnp.broadcast_to(jnp.asarray(grp.gids), (ntiles, len(grp.gids))),
                             jnp.broadcast_to(vis[grp.gids], (ntiles, len(grp.gids)))))
        light = crot.T @ jnp.asarray(self.to_light)                      # camera frame, towards light
        size = jnp.asarray(self.g_size)
        rgba = geom_rgba[self.geom_ids]

        def tiles_fn(xs):
            pu, pv, cands = xs
            d = jnp.stack([(pu - (self.width - 1) / 2) / f, -(pv - (self.height - 1) / 2) / f,
                           -jnp.ones_like(pu)], -1)                      # [C,P,3]
            t, g = self._closest(jnp.zeros(3), d, c, r, size, cands, primary=True)
            hit = jnp.isfinite(t)
            gi = jnp.maximum(g, 0)
            p = jnp.where(hit, t, 0.0)[..., None] * d
            rg = r[gi]
            n = G.mv(rg, G.local_normal(jnp.asarray(self.g_type)[gi], G.mtv(rg, p - c[gi]), size[gi]))
            n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
            n = jnp.where(jnp.sum(n * d, -1, keepdims=True) > 0, -n, n)
            lam = jnp.maximum(jnp.sum(n * light, -1), 0.0)
            if self.shadows:
                lam = lam * (1.0 - self._shadowed(p + 1e-4 * n, hit & (lam > 0), light, c, r, size, vis))
            head = -jnp.sum(n * d, -1) * jax.lax.rsqrt(jnp.sum(d * d, -1))      # camera-attached light
            col = rgba[gi, :3] * (self.ambient + self.diffuse * lam + self.headlight * head)[..., None]
            col = jnp.where(hit[..., None], col, self.background)
            seg = jnp.where(hit, jnp.asarray(self.g_entity)[gi], 0)
            return (jnp.clip(jnp.round(col * 255), 0, 255).astype(jnp.uint8),
                    jnp.where(hit, t, self.far).astype(jnp.float32), seg.astype(jnp.int32))

        xs = (jnp.asarray(self._pix_u), jnp.asarray(self._pix_v), tuple(cand))
        chunk = max(cs for cs in range(1, min(self.tile_chunk, ntiles) + 1) if ntiles % cs == 0)
        if chunk == ntiles:
            rgb, depth, seg = tiles_fn(xs)
        else:   # sequential over chunks of tiles: bounded live memory
            xs = jax.tree.map(lambda a: a.reshape((ntiles // chunk, chunk) + a.shape[1:]), xs)
            rgb, depth, seg = jax.tree.map(lambda a: a.reshape((ntiles,) + a.shape[2:]),
                                           jax.lax.map(tiles_fn, xs))
        return self._untile(rgb), self._untile(depth), self._untile(seg), overflow, {"overflow": overflow > 0}

    def _closest(self, origin, d, c, r, size, cands, primary):
        """Nearest hit over per-tile candidates: d [C,P,3] -> (t [C,P], compact geom id [C,P])."""
        best_t = jnp.full(d.shape[:2], jnp.inf)
        best_g = jnp.full(d.shape[:2], -1, jnp.int32)
        for grp, (idx, valid) in zip(self.groups, cands):
            rk = r[idx]                                                   # [C,K,3,3]
            ol = G.mtv(rk, origin - c[idx])[:, None]                     # [C,1,K,3]
            dl = G.mtv(rk[:, None], d[:, :, None])                        # [C,P,K,3], fused
            t = G.intersect(grp.gtype, ol, dl, size[idx][:, None])
            t = jnp.where(valid[:, None], t, jnp.inf)
            tk, k = G.min_and_argmin(t)
            better = tk < best_t
            best_t = jnp.where(better, tk, best_t)
            best_g = jnp.where(better, jnp.take_along_axis(idx, k, -1), best_g)
        return best_t, best_g

    def _light_overlap(self, p, active, light, c, r, vis):
        """Shadow-ray culling in light space: per tile (row of p [T,P,3]) the bounds of its active
        hit points across the light, against every geom's exact extent across the light (its
        projected half-widths, ``G.half_extent_along``) -> overlap bool [T, G] (a geom also counts
        only if it is not wholly below the lowest point, towards the light)."""
        basis = light_basis(light)                                        # [3,3]
        # [T,P,3]; elementwise, not p @ basis: a batched matmul with K = 3 was a GEMM kernel of its own
        # on the GPU (reading and writing every hit point; TF32 there, too) instead of fusing into the
        # min / max below
        pp = G.mtv(basis, p)
        big = 1e9
        lo = jnp.min(jnp.where(active[..., None], pp, big), 1)             # [T,3]
        hi = jnp.max(jnp.where(active[..., None], pp, -big), 1)
        top, bot = self._light_extent(c, r, basis)
        return ((top[None, :, 0] >= lo[:, None, 0]) & (bot[None, :, 0] <= hi[:, None, 0])
                & (top[None, :, 1] >= lo[:, None, 1]) & (bot[None, :, 1] <= hi[:, None, 1])
                & (top[None, :, 2] >= lo[:, None, 2]) & vis[None])

    def _light_extent(self, c, r, basis):
        """Each geom's extent in the light frame ``basis`` (``light_basis``): (top [G,3], bottom [G,3]),
        across (u, v) and along the light; + 10 um for rounding (points are projected with ``basis``,
        the ray hit is in the geom's frame in ``_item_blocked``). Also the fused kernel's tables."""
        gc = c @ basis
        ext = G.half_extent_along(self.g_type, self.g_size, self.g_half, jnp.einsum("ik,gij->gkj", basis, r)) + 1e-5
        return gc + ext, gc - ext

    def _shadowed(self, p, active, light, c, r, size, vis):
        """1.0 where the ray from p [C,P,3] towards the light hits a culled (small) geom."""
        overlap = self._light_overlap(p, active, light, c, r, vis)
        shadow = jnp.zeros(p.shape[:2], bool)
        for grp in self.groups:
            if not grp.culled:
                continue
            ov = overlap[:, grp.gids]
            rad = jnp.asarray(self.g_radius[grp.gids])
            idx, valid = self._candidates(grp, ov, rad[None], self.k_shadow)
            rk = r[idx]
            ol = G.mtv(rk[:, None], p[:, :, None] - c[idx][:, None])      # [C,P,K,3], fused
            dl = G.mtv(rk, jnp.broadcast_to(light, rk.shape[:-1]))[:, None]
            t = G.intersect(grp.gtype, ol, dl, size[idx][:, None])
            shadow = shadow | jnp.any(valid[:, None] & jnp.isfinite(t), -1)
        return jnp.where(active, shadow, False).astype(jnp.float32)

    def _pairs(self, overlap, cap):
        """Compact the True entries of ``overlap`` [T, Gg] into at most ``cap`` (tile, geom) work
        items, in (tile, geom) order: (tile [cap], local geom [cap], valid [cap], entries n; the
        ``max(n - cap, 0)`` past the capacity are dropped). Unused slots get tile ``T``, one past the
        last: the scatters into [T, P] skip them (out of bounds), on the GPU without evaluating their
        ray tests (see ``worklists.compact``)."""
        ntiles, ng = overlap.shape
        item, valid, n = compact(overlap, cap, ntiles * ng)
        return item // ng, item % ng, valid, n

    def _pack(self, t, g):
        """(t >= 0 float32, compact geom id) -> uint32 key whose min is the nearest hit (t keeps its
        top ``32 - gbits`` bits: relative depth error < 2**-(23 - gbits)); misses -> 0xFFFFFFFF."""
        bits = jax.lax.bitcast_convert_type(jnp.where(jnp.isfinite(t), t, 0.0).astype(jnp.float32), jnp.uint32)
        key = (bits & jnp.uint32(~self._gmask & 0xFFFFFFFF)) | g.astype(jnp.uint32)
        return jnp.where(jnp.isfinite(t), key, jnp.uint32(0xFFFFFFFF))

    def _unpack(self, key):
        hit = key != jnp.uint32(0xFFFFFFFF)
        g = (key & jnp.uint32(self._gmask)).astype(jnp.int32)
        t = jax.lax.bitcast_convert_type(key & jnp.uint32(~self._gmask & 0xFFFFFFFF), jnp.float32)
        return hit, jnp.where(hit, g, 0), jnp.where(hit, t, jnp.inf)

    def _pixel_dirs(self, f):
        """Camera-frame primary ray directions ``(x, y, -1)`` [T, P, 3] of the tiled pixels (the same
        for every world of one camera: ``f`` is static)."""
        pu, pv = jnp.asarray(self._pix_u), jnp.asarray(self._pix_v)                     # [T, P]
        return jnp.stack([(pu - (self.width - 1) / 2) / f, -(pv - (self.height - 1) / 2) / f, -jnp.ones_like(pu)], -1)

    def _dense_keys(self, d, c, r, vis):
        """Packed nearest-hit keys [T, P] of one world over its unculled geoms (planes and large
        geoms, tested at every pixel)."""
        size = jnp.asarray(self.g_size)
        keys = jnp.full(d.shape[:2], 0xFFFFFFFF, jnp.uint32)
        for grp in self.groups:
            if grp.culled:
                continue
            for g in grp.gids:
                t = G.intersect(grp.gtype, G.mtv(r[g], -c[g]), G.mtv(r[g], d), size[g])
                keys = jnp.minimum(keys, self._pack(jnp.where(vis[g], t, jnp.inf), jnp.int32(g)))
        return keys

    @staticmethod
    def _item_hits(gtype, rg, cg, sg, dt, valid):
        """Primary rays of work items: geom (rotation rg [N,3,3], centre cg [N,3], size sg [N,3]) against
        its tile's camera rays dt [N,P,3] from the origin -> t [N,P] (inf on a miss or an invalid item)."""
        t = G.intersect(gtype, G.mtv(rg, -cg)[:, None], G.mtv(rg[:, None], dt), sg[:, None])
        return jnp.where(valid[:, None], t, jnp.inf)

    @staticmethod
    def _item_blocked(gtype, rg, cg, sg, pt, light, valid):
        """Shadow rays of work items: from the tile's points pt [N,P,3] towards ``light`` [N,3] against the
        item's geom -> bool [N,P] (False for an invalid item)."""
        t = G.intersect(gtype, G.mtv(rg[:, None], pt - cg[:, None]), G.mtv(rg, light)[:, None], sg[:, None])
        return valid[:, None] & jnp.isfinite(t)

    def _surface(self, keys, d, c, r, crot):
        """One world's nearest-hit keys [T,P] -> (hit, compact geom, depth t, point p [T,P,3], normal n
        facing the camera, light direction in the camera frame [3], Lambert factor before shadows)."""
        size = jnp.asarray(self.g_size)
        hit, gi, t = self._unpack(keys)                                                  # [T, P]
        p = jnp.where(hit, t, 0.0)[..., None] * d
        rg = r[gi]
        n = G.mv(rg, G.local_normal(jnp.asarray(self.g_type)[gi], G.mtv(rg, p - c[gi]), size[gi]))
        n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        n = jnp.where(jnp.sum(n * d, -1, keepdims=True) > 0, -n, n)
        light = crot.T @ jnp.asarray(self.to_light)
        lam = jnp.maximum(jnp.sum(n * light, -1), 0.0)
        return hit, gi, t, p, n, light, lam

    def _compose(self, hit, gi, t, n, d, lam, geom_rgba):
        """One world's shaded tiles -> (rgb uint8 [H,W,3], depth f32 [H,W], seg int32 [H,W])."""
        head = -jnp.sum(n * d, -1) * jax.lax.rsqrt(jnp.sum(d * d, -1))
        rgba = geom_rgba[self.geom_ids]
        col = rgba[gi, :3] * (self.ambient + self.diffuse * lam + self.headlight * head)[..., None]
        col = jnp.where(hit[..., None], col, self.background)
        rgb = jnp.clip(jnp.round(col * 255), 0, 255).astype(jnp.uint8)
        depth = jnp.where(hit, t, self.far).astype(jnp.float32)
        seg = jnp.where(hit, jnp.asarray(self.g_entity)[gi], 0).astype(jnp.int32)
        return self._untile(rgb), self._untile(depth), self._untile(seg)

    def _render_pairs(self, xpos, xquat, geom_rgba, camera):
        """``cull="pairs"``: per world, the (tile, geom) overlaps of each culled geom type are
        compacted into a fixed-capacity work list (``pair_caps(camera)``); each item intersects its
        tile's pixels with its geom and a scatter-min of packed (depth, geom) keys keeps the nearest
        hit. Work is proportional to what the tiles actually overlap (about one geom per tile on the
        task scenes) instead of to a per-tile worst case. Shadow rays use the same scheme in light
        space. Overflowing items are dropped and counted (``render_debug``)."""
        f, geom_rgba, vis, crot, c, r, overlap, _ = self._frame_setup(xpos, xquat, geom_rgba, camera)
        return self._render_pairs_from(f, self.pair_caps(camera), geom_rgba, vis, crot, c, r, overlap)

    def _render_pairs_from(self, f, caps, geom_rgba, vis, crot, c, r, overlap):
        """``_render_pairs`` after ``_frame_setup`` (one world; ``caps``: the camera's ``pair_caps``)
        -> (rgb, depth, seg, dropped, info as ``render_debug``'s)."""
        size = jnp.asarray(self.g_size)
        d = self._pixel_dirs(f)
        keys = self._dense_keys(d, c, r, vis)
        dropped, items = jnp.int32(0), {}
        for grp in self.groups:
            if not grp.culled:
                continue
            k = G.TYPE_NAMES[grp.gtype]
            ti, gl, valid, items[k] = self._pairs(overlap[:, grp.gids], caps[k])
            dropped = dropped + jnp.maximum(items[k] - caps[k], 0)
            g = jnp.asarray(grp.gids)[gl]                                                # [cap]
            t = self._item_hits(grp.gtype, r[g], c[g], size[g], d[ti], valid)            # [cap, P]
            keys = keys.at[ti].min(self._pack(t, g[:, None]), mode="drop")    # unused slots: tile T, skipped
        hit, gi, t, p, n, light, lam = self._surface(keys, d, c, r, crot)
        if self.shadows:
            sh, drop, shadow_items = self._shadowed_pairs(p + 1e-4 * n, hit & (lam > 0), light, c, r, size, vis, caps)
            lam, dropped = lam * (1.0 - sh), dropped + drop
            items.update(shadow_items)
        return (*self._compose(hit, gi, t, n, d, lam, geom_rgba), dropped, {**items, "overflow": dropped > 0})

    def _shadowed_pairs(self, p, active, light, c, r, size, vis, caps, overlap=None):
        """Shadow rays of ``_render_pairs``: (1.0 where p [T,P,3] sees a culled geom towards the
        light, dropped work items, items per ``shadow_<type>``). ``overlap``: ``_light_overlap``'s
        [T, G], if already computed."""
        if overlap is None:
            overlap = self._light_overlap(p, active, light, c, r, vis)                  # [T, G]
        shadow = jnp.zeros(p.shape[:2], jnp.int32)
        dropped, items = jnp.int32(0), {}
        for grp in self.groups:
            if not grp.culled:
                continue
            k = "shadow_" + G.TYPE_NAMES[grp.gtype]
            ti, gl, valid, items[k] = self._pairs(overlap[:, grp.gids], caps[k])
            dropped = dropped + jnp.maximum(items[k] - caps[k], 0)
            g = jnp.asarray(grp.gids)[gl]
            blocked = self._item_blocked(grp.gtype, r[g], c[g], size[g], p[ti],
                                         jnp.broadcast_to(light, (g.shape[0], 3)), valid)
            shadow = shadow.at[ti].max(blocked.astype(jnp.int32), mode="drop")
        return jnp.where(active, shadow > 0, False).astype(jnp.float32), dropped, items

    def _untile(self, a):
        tile = self.tile
        a = a.reshape((self.nty, self.ntx, tile, tile) + a.shape[2:])
        a = jnp.swapaxes(a, 1, 2).reshape((self.nty * tile, self.ntx * tile) + a.shape[4:])
        return a[: self.height, : self.width]
