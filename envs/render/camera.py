"""The renderer's camera side: MJCF cameras and the queries that render no image.

``Camera`` (static, from the MJCF) and the ``Renderer`` methods ``camera``, ``camera_moves``,
``focal``, ``camera_pose``, ``project`` (world points -> continuous ``[x, y]`` pixels, pixel centres
at integers), ``pixel_ray`` (``<y, x>`` -> world ray), ``raycast`` (world rays against every
visible geom) and ``visibility`` (per entity, the share of its sample points the camera sees, and
what hides the rest). Pinhole: ``x = (W-1)/2 + f X/Z``, ``f = H/2 / tan(fovy/2)``.
"""
from __future__ import annotations

import dataclasses
import difflib
from typing import Union

import jax
import jax.numpy as jnp
import numpy as np

from envs.render import geometry as G


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera read from the MJCF (static). Looks along its local -z, y up."""
    name: str
    cam_id: int
    body: int
    pos: np.ndarray    # in the body frame
    quat: np.ndarray   # in the body frame, (w, x, y, z)
    fovy: float        # vertical field of view, degrees


class CameraQueries:
    """Mixin of ``Renderer`` (it reads the renderer's static tables): cameras, projection, rays."""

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


def entity_samples(rend, n: int):
    """Static per-entity sample points inside its geoms: (body [E,n], local [E,n,3], valid [E,n])."""
    unit = np.concatenate([np.zeros((1, 3)), 0.6 * G.CORNERS, 0.8 * np.concatenate([np.eye(3), -np.eye(3)]),
                           0.45 * G.CORNERS * np.array([1, 1, 0])], 0)           # 23 points in [-1,1]^3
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
