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
from typing import Dict, Optional, Sequence, Union

import mujoco
import numpy as np

from envs.render import capacity as CAP
from envs.render import geometry as G
from envs.render.batch import BatchPath
from envs.render.camera import Camera, CameraQueries, entity_samples
from envs.render.perworld import PerWorldPath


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


# The renderer ``impl="auto"`` picks on a GPU. The fused kernel draws the XLA path's pictures (tests:
# test_fused_kernel_*) and is 4.0-4.4x faster on the task scenes (BENCHMARKS.md, Rendering); switch
# this to "fused" once the closed loop with it is verified on a GPU (ledger_jax/bench/gpu_fused_loop.sh).
GPU_IMPL = "xla"
IMPLS = ("xla", "fused")


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """What a ``Renderer`` draws with, besides its scene (a bad field: ``ValueError`` naming it).

    Image ``width`` x ``height``; ``tile``: pixel tile side of the culling; ``cull``: ``"pairs"``
    (work lists, the default) or ``"tiles"`` (``k_cull`` nearest candidates per tile and type, an int
    or a per-type dict); ``k_shadow``: shadow candidates per tile (``cull="tiles"``); geoms with a
    bounding radius above ``dense_radius`` (and planes) are tested at every pixel; ``groups``: the
    MJCF geom groups drawn; shading: ``ambient``, ``diffuse``, ``headlight``, ``light_dir`` (None: the
    model's first light), ``background``, ``shadows``; ``far``: depth where nothing is hit;
    ``tile_chunk``: tiles per ``lax.map`` step (``cull="tiles"``); ``samples_per_entity``: points of
    the visibility query; ``pair_cap`` / ``batch_frac``: overrides of the work-list capacities
    (``envs.render.capacity``); ``impl``: ``"xla"``, ``"fused"`` (one Pallas kernel per tile, for
    ``render_batch``; ``num_warps`` per program on a GPU) or ``"auto"`` (``GPU_IMPL`` on a GPU, else
    ``"xla"``)."""
    width: int = 256
    height: int = 256
    tile: int = 8
    cull: str = "pairs"
    k_cull: Union[int, Dict[str, int], None] = None
    k_shadow: int = 4
    dense_radius: float = 0.3
    groups: Sequence[int] = (0, 1, 2)
    shadows: bool = True
    ambient: float = 0.2
    diffuse: float = 0.55
    headlight: float = 0.3
    light_dir: Optional[Sequence[float]] = None
    background: Sequence[float] = (0.55, 0.62, 0.72)
    far: float = 10.0
    tile_chunk: int = 64
    samples_per_entity: int = 24
    pair_cap: Union[int, Dict[str, int], None] = None
    batch_frac: Union[float, Dict[str, float], None] = None
    impl: str = "auto"
    num_warps: int = 4

    def __post_init__(self):
        k_cull = CAP.k_per_type(self.k_cull)
        for field in ("width", "height", "tile", "k_shadow", "tile_chunk", "samples_per_entity", "num_warps"):
            val = getattr(self, field)
            if isinstance(val, bool) or int(val) != val or val <= 0:
                raise ValueError(f"RenderConfig({field}={val!r}): must be a positive integer")
        for t, v in k_cull.items():
            if int(v) != v or v <= 0:
                raise ValueError(f"RenderConfig(k_cull[{t!r}]={v!r}): must be a positive integer")
        if self.cull not in ("tiles", "pairs"):
            raise ValueError(f"RenderConfig(cull={self.cull!r}): valid: tiles, pairs")
        if self.impl not in IMPLS + ("auto",):
            raise ValueError(f"RenderConfig(impl={self.impl!r}): valid: {', '.join(IMPLS)}, auto")
        if self.impl == "fused":
            from envs.render import fused
            fused.check_tile(int(self.tile))
            if self.cull != "pairs":
                raise ValueError(f"RenderConfig(impl='fused'): needs cull='pairs', got cull={self.cull!r}")
        CAP.batch_fracs(self.batch_frac)

    def resolved_impl(self) -> str:
        """``impl`` with ``auto`` resolved on this backend (``GPU_IMPL`` on a GPU when the fused
        kernel can draw this configuration, else ``xla``)."""
        if self.impl != "auto":
            return self.impl
        import jax
        if jax.default_backend() != "gpu" or GPU_IMPL != "fused" or self.cull != "pairs":
            return "xla"
        from envs.render import fused
        try:
            fused.check_tile(int(self.tile))
        except ValueError:            # a tile the kernel cannot take, or no Pallas Triton backend
            return "xla"
        return "fused"


class Renderer(CameraQueries, PerWorldPath, BatchPath):
    """Ray-cast renderer for one world; batch worlds with ``jax.vmap`` at the call site, or, outside
    any vmap, with ``render_batch`` (``cull="pairs"``: work lists sized to the batch, same pictures).

    ``Renderer(scene_or_mj_model, RenderConfig(...))``.
    ``render(xpos[nbody,3], xquat[nbody,4], geom_rgba[ngeom,4], camera)`` returns
    ``rgb uint8[H,W,3]`` (Lambert: ambient + the model's first light with a shadow ray + a
    headlight, like MuJoCo's), ``depth f32[H,W]`` (metres along the optical axis, like MuJoCo's depth
    buffer; ``far`` where nothing is hit) and ``seg int32[H,W]`` (entity ids; 0 where nothing
    is hit, which is also the table/background entity). Geoms with alpha 0 are invisible;
    other alphas are drawn opaque. Only geoms in ``groups`` are drawn (MuJoCo's default 0-2).
    Pixel coordinates: pixel (row v, column u) has its centre at continuous [x, y] = [u, v].
    """

    def __init__(self, source, config: RenderConfig = RenderConfig()):
        if not isinstance(config, RenderConfig):
            raise TypeError(f"Renderer(config): expected a RenderConfig, got {type(config).__name__}")
        m, geom_entity, names = _source_tables(source)
        self.config, self.mj_model = config, m
        self.width, self.height, self.tile = config.width, config.height, config.tile
        self.k_cull, self.k_shadow, self.shadows = CAP.k_per_type(config.k_cull), config.k_shadow, config.shadows
        self.ambient, self.diffuse, self.far = float(config.ambient), float(config.diffuse), float(config.far)
        self.headlight = float(config.headlight)
        self.background = np.asarray(config.background, np.float32)
        self.tile_chunk, self.cull, self.num_warps = config.tile_chunk, config.cull, config.num_warps
        self.impl = config.resolved_impl()
        dense_radius, groups, light_dir = config.dense_radius, config.groups, config.light_dir
        pair_cap, batch_frac, samples_per_entity = config.pair_cap, config.batch_frac, config.samples_per_entity
        tile = config.tile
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
        self._samples = entity_samples(self, int(samples_per_entity))

    def _caps_for(self, cam: Camera) -> Dict[str, int]:
        base = CAP.MOVING_PAIR_CAP if self.camera_moves(cam) else CAP.DEFAULT_PAIR_CAP
        return CAP.pair_caps(self._pair_cap_arg, self.tile, self._culled_counts, base)

    def pair_caps(self, camera) -> Dict[str, int]:
        """Per-world work-list capacities of ``cull="pairs"`` for ``camera`` (host, static): per
        culled type and ``shadow_<type>``, from ``DEFAULT_PAIR_CAP`` (cameras fixed in the world)
        or ``MOVING_PAIR_CAP`` (``camera_moves``), see ``capacity.pair_caps``; ``pair_cap`` overrides both."""
        cam = self.camera(camera)
        return dict(self._caps[cam.name] if self.cameras.get(cam.name) is cam else self._caps_for(cam))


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
