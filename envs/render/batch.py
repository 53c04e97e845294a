"""The renderer's batch path: ``render_batch`` (``cull="pairs"``), work lists sized to the batch.

The (world, tile, geom) overlaps of each culled type are compacted over the whole batch into one
work list (``batch_caps``: a fraction ``batch_frac`` of B per-world lists); a batch-level
``lax.cond`` falls back to the per-world lists when the batch lists do not hold every item, so the
pictures equal ``jax.vmap(render)``'s exactly. ``impl="fused"``: one Pallas kernel per image tile
(``envs.render.fused``) instead.
"""
from __future__ import annotations

from typing import Dict

import jax
import jax.numpy as jnp
import numpy as np

from envs.render import geometry as G

BATCH_PATHS = ("batch", "per_world", "batch_primary", "fused")   # render_batch_debug's info["path"]


class BatchPath:
    """Mixin of ``Renderer`` (it reads the renderer's static tables and its per-world path)."""

    def _batch_pairs(self, overlap, cap):
        """Compact the True entries of ``overlap`` [R, Gg] (rows: world-major (world, tile)) into
        exactly ``cap`` work items: (row [cap], local geom [cap], valid [cap]). As ``_pairs`` (the
        caller checked that the count fits ``cap``); unused slots get row ``R``, out of bounds of the
        [R, P] scatters, which skip them."""
        return self._pairs(overlap, cap)[:3]

    def batch_caps(self, batch: int, camera) -> Dict[str, int]:
        """Static work-list capacities of ``render_batch`` for ``batch`` worlds seen by ``camera``
        (host): per key of ``caps = pair_caps(camera)``, ``ceil(batch * batch_frac[key] * caps[key])``,
        at most ``batch * caps[key]``."""
        if int(batch) != batch or batch <= 0:
            raise ValueError(f"batch_caps(batch={batch!r}): must be a positive integer")
        return {k: int(min(batch * v, max(1, np.ceil(batch * self.batch_frac[k] * v))))
                for k, v in self.pair_caps(camera).items()}

    def render_batch(self, xpos, xquat, geom_rgba, camera):
        """``jax.vmap(render)`` over a leading batch axis B, with work lists sized to the batch
        (``cull="pairs"`` only; see ``render_batch_debug``): ``xpos [B,nbody,3]``, ``xquat [B,nbody,4]``,
        ``geom_rgba [B,ngeom,4]`` -> rgb uint8 [B,H,W,3], depth f32 [B,H,W], seg int32 [B,H,W].
        Call it outside ``vmap`` (its fallback is a batch-level ``lax.cond``)."""
        rgb, depth, seg, _, _ = self.render_batch_debug(xpos, xquat, geom_rgba, camera)
        return rgb, depth, seg

    def render_batch_debug(self, xpos, xquat, geom_rgba, camera):
        """As ``render_batch`` plus (dropped int32[B], info).

        Runs on device, in one jitted program. The (world, tile, geom) overlaps of each culled type
        are compacted over the whole batch into one work list of static capacity
        ``batch_caps(B, camera)[type]`` (a fraction ``batch_frac`` of B per-world lists); each item gathers
        its world's geom pose and intersects its tile's pixels (camera-frame directions are shared by
        all worlds); a scatter-min into keys [B, T, P] keeps the nearest hit. Shadow rays likewise,
        once the primary hits are known. The batch lists are used only if they hold every item and
        every world fits its per-world ``pair_caps(camera)`` (so the pictures equal ``vmap(render)``
        exactly);
        otherwise a batch-level ``lax.cond`` runs the per-world vmapped path instead (for the primary
        rays: the whole per-world render; for the shadow rays: the per-world shadow lists), which
        also reproduces its dropped counts. Nothing is dropped on the batch lists.

        ``dropped``: per world, the work items the per-world lists dropped (0 on the batch lists).
        ``info``: ``path`` int32 (index into ``BATCH_PATHS``: 0 batch lists throughout, 1 per-world
        render, 2 batch primary lists with per-world shadow lists), ``overflow`` (bool: some world
        dropped items) and, per key of ``pair_caps(camera)``, the batch's total overlap items int32
        (shadow keys -1 on path 1, where they are not counted)."""
        if self.cull != "pairs":
            raise ValueError(f"render_batch needs cull='pairs' (this renderer has cull={self.cull!r}); "
                             f"use jax.vmap(render)")
        cam = self.camera(camera)
        xpos, xquat, geom_rgba = (jnp.asarray(a, jnp.float32) for a in (xpos, xquat, geom_rgba))
        self._check_batch(xpos, xquat, geom_rgba)
        if self.impl == "fused":
            return self._render_fused(xpos, xquat, geom_rgba, cam)
        nb = xpos.shape[0]
        world_caps, caps = self.pair_caps(cam), self.batch_caps(nb, cam)
        nitems = nb * len(self._tile_rect) * max([len(g.gids) for g in self.groups if g.culled], default=0)
        if nitems >= 2 ** 31:
            raise ValueError(f"render_batch: batch of {nb} worlds x {len(self._tile_rect)} tiles x geoms of one type "
                             f"= {nitems} overlap entries overflows int32 indices; split the batch")
        f = self.focal(cam)
        rgba, vis, crot, c, r, overlap = jax.vmap(lambda p, q, g: self._frame_setup(p, q, g, cam)[1:7])(
            xpos, xquat, geom_rgba)                                                      # [B, ...]
        totals, fits = self._batch_fit(overlap, world_caps, caps, "")
        shadow_keys = ["shadow_" + k for k in totals]

        def per_world_path(_):
            rgb, depth, seg, dropped, _ = jax.vmap(lambda *a: self._render_pairs_from(f, world_caps, *a))(
                rgba, vis, crot, c, r, overlap)
            return rgb, depth, seg, dropped, jnp.int32(1), {k: jnp.int32(-1) for k in shadow_keys}

        def batch_path(_):
            return self._render_batch_lists(f, rgba, vis, crot, c, r, overlap, world_caps, caps)

        rgb, depth, seg, dropped, path, shadow_totals = jax.lax.cond(fits, batch_path, per_world_path, None)
        return rgb, depth, seg, dropped, {"path": path, "overflow": jnp.any(dropped > 0), **totals, **shadow_totals}

    def _check_batch(self, xpos, xquat, geom_rgba):
        nbody, ngeom = self.mj_model.nbody, self.mj_model.ngeom
        for field, a, tail in (("xpos", xpos, (nbody, 3)), ("xquat", xquat, (nbody, 4)),
                               ("geom_rgba", geom_rgba, (ngeom, 4))):
            if a.ndim != 3 or a.shape[1:] != tail:
                raise ValueError(f"render_batch({field}): expected shape (B, {tail[0]}, {tail[1]}), got {a.shape}")
        nb = xpos.shape[0]
        if xquat.shape[0] != nb or geom_rgba.shape[0] != nb:
            raise ValueError(f"render_batch: batch sizes differ: xpos {nb}, xquat {xquat.shape[0]}, "
                             f"geom_rgba {geom_rgba.shape[0]}")

    def _render_fused(self, xpos, xquat, geom_rgba, camera):
        """``impl="fused"``: (rgb, depth, seg, dropped [B], info) as ``render_batch_debug``'s; info has
        ``path`` 3 (``BATCH_PATHS``: "fused"), ``overflow`` and the items per culled type [B] (shadow
        rays need no lists here, so there are no ``shadow_`` keys)."""
        from envs.render import fused
        rgb, depth, seg, dropped, items = fused.render_batch(self, xpos, xquat, geom_rgba, camera,
                                                            num_warps=self.num_warps)
        return rgb, depth, seg, dropped, {"path": jnp.int32(3), "overflow": jnp.any(dropped > 0), **items}

    def _batch_fit(self, overlap, world_caps, caps, prefix: str):
        """Batch overlap [B, T, G] -> (items per culled type keyed ``prefix + type``, whether the batch
        lists (``caps``) hold them all and every world fits its own lists (``world_caps``))."""
        totals, fits = {}, jnp.bool_(True)
        for grp in self.groups:
            if not grp.culled:
                continue
            k = prefix + G.TYPE_NAMES[grp.gtype]
            per_world = overlap[:, :, grp.gids].sum((1, 2), dtype=jnp.int32)              # [B]
            totals[k] = jnp.sum(per_world)
            fits = fits & (totals[k] <= caps[k]) & (jnp.max(per_world) <= world_caps[k])
        return totals, fits

    def _render_batch_lists(self, f, rgba, vis, crot, c, r, overlap, world_caps, caps):
        """The batch-list branch of ``render_batch_debug`` (its inputs batched [B, ...]; ``world_caps``
        and ``caps``: the per-world and batch capacities, static)."""
        nb, ntiles = overlap.shape[:2]
        size = jnp.asarray(self.g_size)
        d = self._pixel_dirs(f)                                                          # [T, P, 3]
        keys = jax.vmap(lambda c_, r_, v_: self._dense_keys(d, c_, r_, v_))(c, r, vis)   # [B, T, P]
        keys = keys.reshape((nb * ntiles,) + keys.shape[2:])
        for grp in self.groups:
            if not grp.culled:
                continue
            row, gl, valid = self._batch_pairs(overlap[:, :, grp.gids].reshape(nb * ntiles, -1),
                                               caps[G.TYPE_NAMES[grp.gtype]])
            b, ti = row // ntiles, row % ntiles
            g = jnp.asarray(grp.gids)[gl]
            t = self._item_hits(grp.gtype, r[b, g], c[b, g], size[g], d[ti], valid)
            keys = keys.at[row].min(self._pack(t, g[:, None]), mode="drop")   # unused slots: row B * T, skipped
        keys = keys.reshape((nb, ntiles) + keys.shape[1:])
        hit, gi, t, p, n, light, lam = jax.vmap(self._surface, in_axes=(0, None, 0, 0, 0))(keys, d, c, r, crot)
        dropped = jnp.zeros(nb, jnp.int32)
        path = jnp.int32(0)
        shadow_totals = {"shadow_" + G.TYPE_NAMES[grp.gtype]: jnp.int32(-1) for grp in self.groups if grp.culled}
        if self.shadows:
            sh, dropped, path, shadow_totals = self._shadowed_batch(p + 1e-4 * n, hit & (lam > 0), light, c, r, vis,
                                                                    world_caps, caps)
            lam = lam * (1.0 - sh)
        rgb, depth, seg = jax.vmap(self._compose, in_axes=(0, 0, 0, 0, None, 0, 0))(hit, gi, t, n, d, lam, rgba)
        return rgb, depth, seg, dropped, path, shadow_totals

    def _shadowed_batch(self, p, active, light, c, r, vis, world_caps, caps):
        """Shadow rays of the batch-list branch: p [B,T,P,3], active [B,T,P], light [B,3] -> (1.0 where
        shadowed [B,T,P], dropped [B], path int32 (0 batch lists, 2 per-world lists), totals per
        ``shadow_<type>``). Falls back (``lax.cond``) to the per-world ``_shadowed_pairs`` like the primary rays."""
        nb, ntiles, npix = active.shape
        size = jnp.asarray(self.g_size)
        overlap = jax.vmap(self._light_overlap)(p, active, light, c, r, vis)               # [B, T, G]
        totals, fits = self._batch_fit(overlap, world_caps, caps, "shadow_")
        culled = [grp for grp in self.groups if grp.culled]
        names = list(totals)

        def batch_lists(_):
            shadow = jnp.zeros((nb * ntiles, npix), jnp.int32)
            pf = p.reshape(nb * ntiles, npix, 3)
            for grp, k in zip(culled, names):
                row, gl, valid = self._batch_pairs(overlap[:, :, grp.gids].reshape(nb * ntiles, -1), caps[k])
                b = row // ntiles
                g = jnp.asarray(grp.gids)[gl]
                blocked = self._item_blocked(grp.gtype, r[b, g], c[b, g], size[g], pf[row], light[b], valid)
                shadow = shadow.at[row].max(blocked.astype(jnp.int32), mode="drop")
            shadow = shadow.reshape(nb, ntiles, npix)
            return jnp.where(active, shadow > 0, False).astype(jnp.float32), jnp.zeros(nb, jnp.int32), jnp.int32(0)

        def per_world_lists(_):
            sh, dropped, _ = jax.vmap(lambda p_, a_, l_, c_, r_, v_, o_: self._shadowed_pairs(
                p_, a_, l_, c_, r_, size, v_, world_caps, o_))(p, active, light, c, r, vis, overlap)
            return sh, dropped, jnp.int32(2)

        sh, dropped, path = jax.lax.cond(fits, batch_lists, per_world_lists, None)
        return sh, dropped, path, totals
