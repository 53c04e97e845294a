"""The ray caster on every task scene against MuJoCo's own renderer (``mujoco.Renderer``) and MuJoCo's
own ray caster (``mujoco.mj_multiRay``): test episode 38 of each task at reset, front and wrist
cameras, 256 x 256, the renderer's defaults. (A file of its own so the test runner's two workers
share the suite's render work.)"""
import mujoco
import numpy as np
import pytest

import envs
from envs.render import RenderConfig, Renderer
from envs.render.scenes import forward
from test_render import CAMERAS, GROUPS_012, _episode_states, _frames, assert_matches_mujoco_renderer


def coplanar_overlaps(scene, data, rgba):
    """Entities of visible upright cylinders (discs) whose top face lies in the same plane as, and
    overlaps, another such disc's: where two meet, both depths are equal and a z-buffer may show
    either (RouteStick's route of 1 mm target discs)."""
    m = scene.mj_model
    g = [i for i in range(m.ngeom) if m.geom_type[i] == mujoco.mjtGeom.mjGEOM_CYLINDER and rgba[i, 3] > 0
         and abs(data.geom_xmat[i].reshape(3, 3)[2, 2]) > 1 - 1e-6]
    top = {i: data.geom_xpos[i, 2] + m.geom_size[i, 1] for i in g}
    out = set()
    for a in g:
        for b in g:
            if a < b and abs(top[a] - top[b]) < 1e-6 and np.linalg.norm(
                    data.geom_xpos[a, :2] - data.geom_xpos[b, :2]) < m.geom_size[a, 0] + m.geom_size[b, 0]:
                out |= {int(scene.geom_entity[a]), int(scene.geom_entity[b])}
    return out


def mj_ray_picture(scene, data, rend, cam, xpos, xquat, rgba):
    """(entity [H, W], depth along the optical axis [H, W]) from ``mujoco.mj_multiRay`` through every
    pixel centre (rays from the renderer's camera; 0 / inf where nothing is hit)."""
    model = scene.mj_model.__copy__()
    model.geom_rgba[:] = rgba                       # mj_ray skips geoms with alpha 0, as the renderer does
    h, w = rend.height, rend.width
    yx = np.stack(np.mgrid[0:h, 0:w], -1).reshape(-1, 2).astype(np.float32)
    o, d = map(np.asarray, rend.pixel_ray(cam, yx, xpos, xquat))
    geomid, dist = np.zeros(len(yx), np.int32), np.zeros(len(yx))
    mujoco.mj_multiRay(model, data, o[0].astype(np.float64), d.astype(np.float64).ravel(), GROUPS_012, 1, -1,
                       geomid, dist, None, len(yx), np.inf)
    ent = np.where(geomid >= 0, scene.geom_entity[np.clip(geomid, 0, None)], 0)
    _, crot = rend.camera_pose(cam, xpos, xquat)
    axis = -np.asarray(crot)[:, 2]                  # the camera looks along its -z
    depth = np.where(geomid >= 0, dist * (d @ axis), np.inf)
    return ent.reshape(h, w), depth.reshape(h, w)


@pytest.mark.parametrize("task", list(envs.TASKS))
def test_task_scene_matches_mujoco(task):
    """Each task's scene: against ``mujoco.Renderer`` the issue's bounds (per-object IoU >= 0.97,
    depth within 2 mm) for every object but coplanar overlapping discs, where the two z-buffers may
    each show either disc (RouteStick, PatternLock; on RouteStick MuJoCo's IoU falls to ~0.7); against ``mj_multiRay``
    (exact, no z-buffer) the entity of 99.9% of all pixels, and IoU >= 0.97 for those discs too."""
    scene, (state,) = _episode_states(task, [38])
    q, mp, mq, rgba = state
    data = forward(scene, q, mp, mq)
    xpos, xquat = data.xpos.astype(np.float32), data.xquat.astype(np.float32)
    rend = Renderer(scene, RenderConfig(256, 256))
    frames = _frames(rend, xpos, xquat, rgba, CAMERAS)
    ties = coplanar_overlaps(scene, data, rgba)
    assert ties or task != "RouteStick"              # its route of discs overlap (PatternLock's grid too)
    for cam in CAMERAS:
        _, depth, seg, dropped = frames[cam]
        assert int(dropped) == 0, cam
        assert_matches_mujoco_renderer(scene, data, cam, depth, seg, min_entities=3, rgba=rgba, ties=ties)
        ray_ent, ray_depth = mj_ray_picture(scene, data, rend, cam, xpos, xquat, rgba)
        assert (seg == ray_ent).mean() >= 0.999, (cam, (seg != ray_ent).sum())
        hit = (seg == ray_ent) & (ray_ent > 0)
        np.testing.assert_allclose(depth[hit], ray_depth[hit], atol=2e-3)
        for e in ties:
            a, b = seg == e, ray_ent == e
            assert (a & b).sum() / (a | b).sum() >= 0.97, (cam, scene.entity_names[e])
