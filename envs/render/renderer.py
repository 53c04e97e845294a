"""JAX ray caster over a scene's primitive geoms: RGB, depth and segmentation for one world.

Design (why it is fast and memory-bounded):
- Static tables (geom type, size, local pose, body, entity) are read once from the MjModel
  and grouped by geom type, so each intersection kernel is type-specialised (no select over
  types per pixel-geom pair).
- Geoms are moved into the camera frame once per world. Primary rays then start at the origin
  with static directions ``(x, y, -1)``, so the ray parameter ``t`` *is* MuJoCo-style depth
  along the optical axis.
- Culling (``cull="pairs"``, the default; see ``_render_pairs``): per world the (tile, geom)
  overlaps are compacted into fixed-capacity work lists (sized per scene and camera,
  ``pair_caps``: a camera on the moving hand sees near geoms large), so the work follows what each
  tile really overlaps (the lists' unused slots point one past the last tile, so the scatters that
  merge the items' hits skip them without evaluating their ray tests; the compaction counts per tile,
  then across tiles, not over the flat overlaps: see ``worklists.compact``). A geom overlaps a tile if both its
  screen rectangle and the image of a
  swept sphere containing it reach the tile (``_swept_overlap``); shadow rays test each geom's exact
  extent across the light (``_light_overlap``). Overflowing items are dropped and counted
  (``render_debug``, ``render_batch_debug``). ``render_batch`` (see ``render_batch_debug``)
  compacts the (world, tile, geom) overlaps of a whole batch into lists sized to the batch
  (``batch_frac`` of the per-world capacities per world), with a batch-level fallback to the
  per-world lists; same pictures.
  The older scheme (``cull="tiles"``) is described next.
- Tile culling: the image is cut into ``tile x tile`` pixel tiles. Per world, each geom's
  screen-space bounding rectangle (its local bounding box clipped to the near plane, projected)
  and swept-sphere image are tested against every tile (the same test as ``cull="pairs"``); each
  tile keeps its ``k_cull[type]`` nearest overlapping geoms of each type (``lax.top_k``). Pixels
  then test only their tile's candidates. Large geoms (planes, the table: bounding radius >
  ``dense_radius``) are tested at every pixel. Shadow rays are culled the same way in light space,
  per tile, from the bounds of the tile's hit points (``_light_overlap``).
- Tiles are processed in chunks with ``lax.map(batch_size=tile_chunk)``, so live memory is
  ``tile_chunk * tile**2 * k`` per world, never ``pixels * geoms``.
If more than ``k_cull[type]`` geoms of one type overlap a tile, the farthest are dropped
(``overflow`` in ``render_debug`` counts such tiles); the defaults leave headroom for the
task scenes and the tests check the result against MuJoCo's own renderer.
"""
from __future__ import annotations

import dataclasses
import difflib
from typing import Dict, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.render import capacity as CAP
from envs.render import geometry as G
from envs.render.worklists import compact, light_basis

CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float32)
EDGES = np.array([(i, i | bit) for bit in (1, 2, 4) for i in range(8) if not i & bit], np.int32)   # 12 box edges


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera read from the MJCF (static). Looks along its local -z, y up."""
    name: str
    cam_id: int
    body: int
    pos: np.ndarray    # in the body frame
    quat: np.ndarray   # in the body frame, (w, x, y, z)
    fovy: float        # vertical field of view, degrees


@dataclasses.dataclass(frozen=True)
class _Group:
    gtype: int
    gids: np.ndarray   # compact geom indices of this type
    culled: bool       # tested per tile (True) or at every pixel (False)


def _source_tables(source):
    """(mj_model, geom_entity[ngeom], entity_names) from a Scene or a bare MjModel."""
    if isinstance(source, mujoco.MjModel):
        m = source
        ent = m.geom_bodyid.astype(np.int32)  # bare model: one entity per body, 0 = world
        names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}" for b in range(m.nbody))
        return m, ent, names
    m = getattr(source, "mj_model", None)
    if not isinstance(m, mujoco.MjModel):
        raise TypeError(f"Renderer(source): expected a mujoco.MjModel or a Scene with .mj_model, got {type(source).__name__}")
    ent = np.asarray(getattr(source, "geom_entity"), np.int32)
    if ent.shape != (m.ngeom,):
        raise ValueError(f"scene.geom_entity: expected shape ({m.ngeom},), got {ent.shape}")
    names = tuple(getattr(source, "entity_names", ())) or tuple(f"entity{i}" for i in range(int(ent.max()) + 1))
    return m, ent, names


class Renderer:
    """Ray-cast renderer for one world; batch worlds with ``jax.vmap`` at the call site, or, outside
    any vmap, with ``render_batch`` (``cull="pairs"``: work lists sized to the batch, same pictures).

    ``render(xpos[nbody,3], xquat[nbody,4], geom_rgba[ngeom,4], camera)`` returns
    ``rgb uint8[H,W,3]`` (Lambert: ambient + the model's first light with a shadow ray + a
    headlight, like MuJoCo's), ``depth f32[H,W]`` (metres along the optical axis, like MuJoCo's depth
    buffer; ``far`` where nothing is hit) and ``seg int32[H,W]`` (entity ids; 0 where nothing
    is hit, which is also the table/background entity). Geoms with alpha 0 are invisible;
    other alphas are drawn opaque. Only geoms in ``groups`` are drawn (MuJoCo's default 0-2).
    Pixel coordinates: pixel (row v, column u) has its centre at continuous [x, y] = [u, v].
    """

    def __init__(self, source, width: int = 256, height: int = 256, *, tile: int = 8,
                 k_cull: Union[int, Dict[str, int], None] = None, k_shadow: int = 4, dense_radius: float = 0.3, groups: Sequence[int] = (0, 1, 2),
                 shadows: bool = True, ambient: float = 0.2, diffuse: float = 0.55, headlight: float = 0.3,
                 light_dir: Optional[Sequence[float]] = None, background=(0.55, 0.62, 0.72),
                 far: float = 10.0, tile_chunk: int = 64, samples_per_entity: int = 24,
                 cull: str = "pairs", pair_cap: Union[int, Dict[str, int], None] = None,
                 batch_frac: Union[float, Dict[str, float], None] = None,
                 impl: str = "xla", num_warps: int = 4):
        m, geom_entity, names = _source_tables(source)
        k_cull = CAP.k_per_type(k_cull)
        for field, val in (("width", width), ("height", height), ("tile", tile), ("k_shadow", k_shadow),
                           ("tile_chunk", tile_chunk), *((f"k_cull[{t!r}]", v) for t, v in k_cull.items())):
            if int(val) != val or val <= 0:
                raise ValueError(f"Renderer({field}={val!r}): must be a positive integer")
        self.mj_model, self.width, self.height, self.tile = m, int(width), int(height), int(tile)
        self.k_cull, self.k_shadow, self.shadows = k_cull, int(k_shadow), bool(shadows)
        self.ambient, self.diffuse, self.far = float(ambient), float(diffuse), float(far)
        self.headlight = float(headlight)
        self.background = np.asarray(background, np.float32)
        self.tile_chunk = int(tile_chunk)
        if cull not in ("tiles", "pairs"):
            raise ValueError(f"Renderer(cull={cull!r}): valid: tiles, pairs")
        self.cull = cull
        # impl="fused": one Pallas kernel per image tile (envs.render.fused), same culling and pictures
        if impl not in ("xla", "fused"):
            raise ValueError(f"Renderer(impl={impl!r}): valid: xla, fused")
        if impl == "fused":
            from envs.render import fused
            fused.check_tile(int(tile))
            if cull != "pairs":
                raise ValueError(f"Renderer(impl='fused'): needs cull='pairs', got cull={cull!r}")
        self.impl = impl
        self.num_warps = int(num_warps)   # impl="fused" on a GPU: warps per (world, tile) program
        self.entity_names = names
        self.nentity = max(len(names), int(geom_entity.max()) + 1)

        keep = np.isin(m.geom_group, np.asarray(groups))
        bad = [i for i in np.nonzero(keep)[0] if m.geom_type[i] not in G.SUPPORTED]
        if bad:
            i = bad[0]
            gname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or f"geom{i}"
            raise ValueError(f"geom {gname!r} (id {i}) has type {G.TYPE_NAMES.get(int(m.geom_type[i]))}; the ray "
                             f"caster supports {', '.join(G.TYPE_NAMES[t] for t in G.SUPPORTED)} (or move it to a "
                             f"group not in groups={tuple(groups)})")
        gid = np.nonzero(keep)[0].astype(np.int32)
        self.geom_ids = gid                                   # compact -> MuJoCo geom id
        self._gmask = (1 << max(1, int(np.ceil(np.log2(len(gid) + 1))))) - 1   # geom-id bits of a packed key
        self.g_type = m.geom_type[gid].astype(np.int32)
        self.g_size = m.geom_size[gid].astype(np.float32)
        self.g_pos = m.geom_pos[gid].astype(np.float32)
        self.g_quat = m.geom_quat[gid].astype(np.float32)
        self.g_body = m.geom_bodyid[gid].astype(np.int32)
        self.g_entity = geom_entity[gid].astype(np.int32)
        self.g_half = np.stack([G.bound_half_extents(t, s) for t, s in zip(self.g_type, self.g_size)]
                               ).astype(np.float32).reshape(-1, 3)
        self.g_radius = np.linalg.norm(self.g_half, axis=-1).astype(np.float32)
        self.g_axis, self.g_seg_half, self.g_seg_radius = _swept_spheres(self.g_type, self.g_size, self.g_half)

        groups_ = []
        for t in G.SUPPORTED:
            for culled in (True, False):
                sel = (self.g_type == t) & ((self.g_radius <= dense_radius) & (t != G.PLANE) if culled else
                                            (self.g_radius > dense_radius) | (t == G.PLANE))
                if sel.any():
                    groups_.append(_Group(t, np.nonzero(sel)[0].astype(np.int32), culled))
        self.groups = tuple(groups_)
        self._culled_counts = {G.TYPE_NAMES[g.gtype]: len(g.gids) for g in self.groups if g.culled}
        self._pair_cap_arg = pair_cap
        CAP.pair_caps(pair_cap, self.tile, self._culled_counts)   # checks the overrides now, cameras or not
        self.batch_frac = CAP.batch_fracs(batch_frac)

        self.cameras: Dict[str, Camera] = {}
        for c in range(m.ncam):
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, c) or f"camera{c}"
            self.cameras[name] = Camera(name, c, int(m.cam_bodyid[c]), m.cam_pos[c].astype(np.float32),
                                        m.cam_quat[c].astype(np.float32), float(m.cam_fovy[c]))
        self._caps = {name: self._caps_for(cam) for name, cam in self.cameras.items()}

        if light_dir is None:
            light_dir = m.light_dir[0] if m.nlight else (0.3, 0.2, -1.0)
        ld = np.asarray(light_dir, np.float32)
        self.to_light = (-ld / np.linalg.norm(ld)).astype(np.float32)   # unit, world, towards the light

        # Static pixel layout: padded to whole tiles, tile-major.
        self.nty, self.ntx = -(-self.height // tile), -(-self.width // tile)
        v, u = np.meshgrid(np.arange(self.nty * tile), np.arange(self.ntx * tile), indexing="ij")
        to_tiles = lambda a: a.reshape(self.nty, tile, self.ntx, tile).transpose(0, 2, 1, 3).reshape(
            self.nty * self.ntx, tile * tile)
        self._pix_u, self._pix_v = to_tiles(u).astype(np.float32), to_tiles(v).astype(np.float32)
        ty, tx = np.meshgrid(np.arange(self.nty), np.arange(self.ntx), indexing="ij")
        self._tile_rect = np.stack([tx.ravel() * tile, tx.ravel() * tile + tile - 1,
                                    ty.ravel() * tile, ty.ravel() * tile + tile - 1], -1).astype(np.float32)
        self._samples = _entity_samples(self, int(samples_per_entity))

    # ------------------------------------------------------------------ cameras
    def camera(self, camera: Union[str, int, Camera]) -> Camera:
        if isinstance(camera, Camera):
            return camera
        if isinstance(camera, (int, np.integer)):
            for c in self.cameras.values():
                if c.cam_id == int(camera):
                    return c
            raise ValueError(f"camera id {camera}: model has {len(self.cameras)} cameras")
        if camera not in self.cameras:
            valid = list(self.cameras)
            close = difflib.get_close_matches(str(camera), valid, n=len(valid), cutoff=0.0)
            raise ValueError(f"unknown camera {camera!r}; valid: {', '.join(close) or '(model has none)'}")
        return self.cameras[camera]

    def camera_moves(self, camera) -> bool:
        """Whether ``camera`` rides on a moving body (a joint or a mocap body between it and the
        world), like the wrist camera on the hand: geoms of the robot and the objects it reaches
        for come arbitrarily near it, so its work lists are sized larger (``MOVING_PAIR_CAP``)."""
        m, b = self.mj_model, self.camera(camera).body
        while b > 0:
            if m.body_jntnum[b] > 0 or m.body_mocapid[b] >= 0:
                return True
            b = int(m.body_parentid[b])
        return False

    def _caps_for(self, cam: Camera) -> Dict[str, int]:
        base = CAP.MOVING_PAIR_CAP if self.camera_moves(cam) else CAP.DEFAULT_PAIR_CAP
        return CAP.pair_caps(self._pair_cap_arg, self.tile, self._culled_counts, base)

    def pair_caps(self, camera) -> Dict[str, int]:
        """Per-world work-list capacities of ``cull="pairs"`` for ``camera`` (host, static): per
        culled type and ``shadow_<type>``, from ``DEFAULT_PAIR_CAP`` (cameras fixed in the world)
        or ``MOVING_PAIR_CAP`` (``camera_moves``), see ``capacity.pair_caps``; ``pair_cap`` overrides both."""
        cam = self.camera(camera)
        return dict(self._caps[cam.name] if self.cameras.get(cam.name) is cam else self._caps_for(cam))

    def focal(self, camera) -> float:
        return 0.5 * self.height / np.tan(np.deg2rad(self.camera(camera).fovy) / 2)

    def camera_pose(self, camera, xpos, xquat):
        """World pose (pos[3], rot[3,3] whose columns are the camera axes) from body poses."""
        c = self.camera(camera)
        rb = G.quat_to_mat(xquat[c.body])
        return xpos[c.body] + rb @ c.pos, rb @ G.quat_to_mat(jnp.asarray(c.quat))

    def _geoms_in(self, frame_pos, frame_rot, xpos, xquat):
        """Geom centres [G,3] and rotations [G,3,3] (local -> frame) in a frame (pos, rot)."""
        rb = G.quat_to_mat(xquat[self.g_body])
        gpos = xpos[self.g_body] + jnp.einsum("gij,gj->gi", rb, self.g_pos)
        grot = rb @ G.quat_to_mat(jnp.asarray(self.g_quat))
        c = (gpos - frame_pos) @ frame_rot
        r = jnp.einsum("ji,gjk->gik", frame_rot, grot)
        return c, r

    def _visible(self, geom_rgba):
        if geom_rgba is None:
            return jnp.ones(len(self.geom_ids), bool)
        geom_rgba = jnp.asarray(geom_rgba)
        if geom_rgba.shape != (self.mj_model.ngeom, 4):
            raise ValueError(f"geom_rgba: expected shape ({self.mj_model.ngeom}, 4), got {geom_rgba.shape}")
        return geom_rgba[self.geom_ids, 3] > 0

    # ------------------------------------------------------------------ projection
    def project(self, points, camera, xpos, xquat):
        """World points [..., 3] -> continuous pixel [x, y] [..., 2] (pixel centres at integers)."""
        pos, rot = self.camera_pose(camera, xpos, xquat)
        p = (jnp.asarray(points) - pos) @ rot
        f = self.focal(camera)
        z = -p[..., 2]
        x = (self.width - 1) / 2 + f * p[..., 0] / z
        y = (self.height - 1) / 2 - f * p[..., 1] / z
        return jnp.stack([x, y], -1)

    def pixel_ray(self, camera, yx, xpos, xquat):
        """Ray through pixel ``<y, x>`` ([..., 2], row then column): (origin[..., 3], unit dir[..., 3])."""
        pos, rot = self.camera_pose(camera, xpos, xquat)
        yx = jnp.asarray(yx, jnp.float32)
        f = self.focal(camera)
        d = jnp.stack([(yx[..., 1] - (self.width - 1) / 2) / f, -(yx[..., 0] - (self.height - 1) / 2) / f,
                       -jnp.ones_like(yx[..., 0])], -1)
        d = d @ rot.T
        d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
        return jnp.broadcast_to(pos, d.shape), d

    # ------------------------------------------------------------------ ray casting
    def raycast(self, origins, dirs, xpos, xquat, geom_rgba=None):
        """World rays [..., 3] against every visible geom -> (dist[...] metres, inf on a miss;
        entity int32[...], -1 on a miss; hit point [..., 3]). Directions are normalised here."""
        o = jnp.asarray(origins, jnp.float32)
        d = jnp.asarray(dirs, jnp.float32)
        d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
        shape = jnp.broadcast_shapes(o.shape, d.shape)
        o, d = jnp.broadcast_to(o, shape).reshape(-1, 3), jnp.broadcast_to(d, shape).reshape(-1, 3)
        c, r = self._geoms_in(jnp.zeros(3), jnp.eye(3), xpos, xquat)
        vis = self._visible(geom_rgba)
        best_t = jnp.full(o.shape[:1], jnp.inf)
        best_g = jnp.full(o.shape[:1], -1, jnp.int32)
        for grp in self.groups:
            gc, gr, gs = c[grp.gids], r[grp.gids], jnp.asarray(self.g_size[grp.gids])
            ol = G.mtv(gr[None], o[:, None] - gc[None])                   # [R,Gg,3]
            dl = G.mtv(gr[None], d[:, None])
            t = G.intersect(grp.gtype, ol, dl, gs[None])
            t = jnp.where(vis[grp.gids][None], t, jnp.inf)
            tk, k = G.min_and_argmin(t)
            better = tk < best_t
            best_t = jnp.where(better, tk, best_t)
            best_g = jnp.where(better, jnp.asarray(grp.gids)[k], best_g)
        hit = jnp.isfinite(best_t)
        ent = jnp.where(hit, jnp.asarray(self.g_entity)[jnp.maximum(best_g, 0)], -1)
        point = o + jnp.where(hit, best_t, 0.0)[:, None] * d
        return best_t.reshape(shape[:-1]), ent.reshape(shape[:-1]), point.reshape(shape)

    # ------------------------------------------------------------------ visibility
    def visibility(self, xpos, xquat, entities, camera, geom_rgba=None):
        """For each entity id in ``entities`` [n]: (frac f32[n], occluder int32[n]).

        ``frac``: fraction of the entity's static sample points (inside its geoms) whose camera ray
        first hits the entity itself (points outside the image count as unseen). ``occluder``: the
        entity hit most often in front of the occluded points (arm link or another object), -1 if no
        point is occluded. One ray per sample point against all geoms; no image is rendered."""
        entities = jnp.asarray(entities, jnp.int32)
        body, local, valid = (jnp.asarray(a)[entities] for a in self._samples)   # [n,S], [n,S,3], [n,S]
        pts = xpos[body] + jnp.einsum("nsij,nsj->nsi", G.quat_to_mat(xquat[body]), local)
        pos, _ = self.camera_pose(camera, xpos, xquat)
        xy = self.project(pts, camera, xpos, xquat)
        z = jnp.einsum("nsi,i->ns", pts - pos, -self.camera_pose(camera, xpos, xquat)[1][:, 2])
        in_frame = (z > 0) & (xy[..., 0] >= -0.5) & (xy[..., 0] <= self.width - 0.5) & \
                   (xy[..., 1] >= -0.5) & (xy[..., 1] <= self.height - 0.5) & valid
        dist, ent, _ = self.raycast(jnp.broadcast_to(pos, pts.shape), pts - pos, xpos, xquat, geom_rgba)
        seen = in_frame & (ent == entities[:, None])
        occl = in_frame & ~seen & (ent >= 0) & (dist < jnp.linalg.norm(pts - pos, axis=-1) - 1e-4)
        nvalid = jnp.maximum(valid.sum(-1), 1)
        frac = seen.sum(-1) / nvalid
        votes = jnp.sum(jax.nn.one_hot(jnp.where(occl, ent, -1), self.nentity, dtype=jnp.int32), axis=1)
        occluder = jnp.where(occl.any(-1), jnp.argmax(votes, -1), -1).astype(jnp.int32)
        return frac.astype(jnp.float32), occluder

    # ------------------------------------------------------------------ rendering
    def _screen_bounds(self, c, r, vis, f):
        """Per geom: pixel rect [G,4] (x_lo, x_hi, y_lo, y_hi) of its local bounding box clipped to
        the near plane (corners in front plus edge/near-plane crossings), on-screen flag, nearest depth."""
        corners = c[:, None] + G.mv(r[:, None], CORNERS[None] * self.g_half[:, None])     # [G,8,3]
        near = 1e-3
        z = -corners[..., 2]
        a, b = corners[:, EDGES[:, 0]], corners[:, EDGES[:, 1]]                           # [G,12,3]
        za, zb = z[:, EDGES[:, 0]], z[:, EDGES[:, 1]]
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

    def _candidates(self, grp, overlap, score, k):
        """Per tile up to k candidate geoms of a group: (compact ids [T,k], valid [T,k])."""
        gids = jnp.asarray(grp.gids)
        if len(grp.gids) <= k:
            return jnp.broadcast_to(gids, overlap.shape), overlap
        vals, loc = jax.lax.top_k(jnp.where(overlap, score, -jnp.inf), k)
        return gids[loc], vals > -jnp.inf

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

    # ------------------------------------------------------------------ pair-list culling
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

    # ------------------------------------------------------------------ batch-level pair lists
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

    def _untile(self, a):
        tile = self.tile
        a = a.reshape((self.nty, self.ntx, tile, tile) + a.shape[2:])
        a = jnp.swapaxes(a, 1, 2).reshape((self.nty * tile, self.ntx * tile) + a.shape[4:])
        return a[: self.height, : self.width]


BATCH_PATHS = ("batch", "per_world", "batch_primary", "fused")   # render_batch_debug's info["path"]


def _swept_spheres(gtype, size, half):
    """Per geom a segment and a radius whose swept sphere contains it (host, static): (local axis
    index [G], segment half-length [G], radius [G]). Capsules and cylinders: their own axis and
    radius; spheres and ellipsoids: a point (their largest radius); boxes (and planes): the longest
    half-extent, radius the norm of the other two."""
    axis = np.full(len(gtype), 2, np.int32)
    seg = np.zeros(len(gtype), np.float32)
    rad = np.zeros(len(gtype), np.float32)
    for i, (t, s, hf) in enumerate(zip(gtype, size, half)):
        if t in (G.CAPSULE, G.CYLINDER):
            seg[i], rad[i] = s[1], s[0]
        elif t in (G.SPHERE, G.ELLIPSOID):
            rad[i] = np.max(hf)
        else:
            k = int(np.argmax(hf))
            axis[i], seg[i], rad[i] = k, hf[k], np.linalg.norm(np.delete(hf, k))
    return axis, seg, rad


def _entity_samples(rend: Renderer, n: int):
    """Static per-entity sample points inside its geoms: (body [E,n], local [E,n,3], valid [E,n])."""
    unit = np.concatenate([np.zeros((1, 3)), 0.6 * CORNERS, 0.8 * np.concatenate([np.eye(3), -np.eye(3)]),
                           0.45 * CORNERS * np.array([1, 1, 0])], 0)           # 23 points in [-1,1]^3
    body = np.zeros((rend.nentity, n), np.int32)
    local = np.zeros((rend.nentity, n, 3), np.float32)
    valid = np.zeros((rend.nentity, n), bool)
    for e in range(rend.nentity):
        pts = []
        for gi in np.nonzero((rend.g_entity == e) & (rend.g_type != G.PLANE))[0]:
            half = rend.g_half[gi].copy()
            if rend.g_type[gi] in (G.SPHERE, G.ELLIPSOID, G.CYLINDER, G.CAPSULE):
                half[:2] = half[:2] / np.sqrt(2)                 # keep corner points inside round shapes
            if rend.g_type[gi] in (G.SPHERE, G.ELLIPSOID):
                half[2] = half[2] / np.sqrt(2)
            rot = G.quat_to_mat_np(rend.g_quat[gi])
            for q in unit:
                pts.append((rend.g_body[gi], rend.g_pos[gi] + rot @ (q * half)))
        if not pts:
            continue
        pick = np.linspace(0, len(pts) - 1, min(n, len(pts))).round().astype(int)
        for s, i in enumerate(pick):
            body[e, s], local[e, s] = pts[i]
            valid[e, s] = True
    return body, local, valid


def mask_centroid_yx(seg, entity):
    """Mask centroid ``(y, x)`` (RoboMME ``<y, x>`` order, float pixels) of ``entity`` in ``seg``
    [H, W]; ``entity`` may be an array [n] -> [n, 2]. Returns (-1, -1) for an empty mask."""
    entity = jnp.asarray(entity, jnp.int32)
    m = (jnp.asarray(seg)[None] == entity.reshape(-1)[:, None, None]).astype(jnp.float32)
    ys = jnp.arange(m.shape[1], dtype=jnp.float32)
    xs = jnp.arange(m.shape[2], dtype=jnp.float32)
    area = m.sum((1, 2))
    y = jnp.einsum("nhw,h->n", m, ys) / jnp.maximum(area, 1)
    x = jnp.einsum("nhw,w->n", m, xs) / jnp.maximum(area, 1)
    yx = jnp.where((area > 0)[:, None], jnp.stack([y, x], -1), -1.0)
    return yx.reshape(entity.shape + (2,))
