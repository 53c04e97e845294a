"""Ray caster vs MuJoCo's own renderer and ray caster (mujoco.Renderer via EGL, mujoco.mj_ray)."""
import functools
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.render import RenderConfig, Renderer, annotate, mask_centroid_yx, write_mp4
from envs.render import geometry as G
from envs.render.demo_scene import demo_poses, demo_scene

CAMERAS = ("front", "wrist")


def _frames(rend, xpos, xquat, rgba, cams):
    """Per camera ``render_debug``'s (rgb, depth, seg, dropped) as numpy."""
    return {cam: jax.device_get(jax.jit(lambda p, q, c, cam=cam: rend.render_debug(p, q, c, cam))(
        xpos, xquat, rgba))[:4] for cam in cams}


@pytest.fixture(scope="module")
def demo():
    """The renderer's own MJCF: every primitive type, a hidden cube, an alpha-0 highlight patch."""
    scene = demo_scene()
    xpos, xquat, data = demo_poses(scene)
    rend = Renderer(scene, RenderConfig(256, 256))
    return scene, xpos, xquat, data, rend, _frames(rend, xpos, xquat, scene.geom_rgba, ("front",))


@pytest.fixture(scope="module")
def library():
    """envs.scene's Franka scene with every object-library kind placed on the table (tile culling)."""
    scene_mod = pytest.importorskip("envs.scene")
    from envs.render.scenes import LIBRARY, forward, library_states
    scene = scene_mod.build_scene(scene_mod.SceneSpec(**LIBRARY, stick=1))
    data = forward(scene, *library_states(scene, 1, seed=1)[0])
    xpos, xquat = data.xpos.astype(np.float32), data.xquat.astype(np.float32)
    rend = Renderer(scene, RenderConfig(256, 256, cull="tiles"))
    return scene, xpos, xquat, data, rend, _frames(rend, xpos, xquat, scene.geom_rgba, CAMERAS)


@pytest.fixture(scope="module")
def library_pairs(library):
    """The library scene drawn with pair-list culling (cull="pairs")."""
    scene, xpos, xquat, data, _, _ = library
    rend = Renderer(scene, RenderConfig(256, 256, cull="pairs"))
    return scene, xpos, xquat, data, rend, _frames(rend, xpos, xquat, scene.geom_rgba, CAMERAS)


def mujoco_seg_depth(scene, data, cam, size=256, rgba=None):
    """MuJoCo's segmentation (mapped to entities) and depth; skips the test without an OpenGL context.
    ``rgba``: per-geom colours to draw with (an episode's; alpha 0 hides a geom), else the model's."""
    model = scene.mj_model
    if rgba is not None:
        model = model.__copy__()
        model.geom_rgba[:] = rgba
    try:
        mr = mujoco.Renderer(model, size, size)
    except Exception as e:  # pragma: no cover - depends on the machine's GL libraries
        pytest.skip(f"mujoco.Renderer unavailable (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {e}")
    opt = mujoco.MjvOption()
    opt.sitegroup[:] = 0          # sites (e.g. the TCP marker) are not geoms; the ray caster skips them
    try:
        mr.enable_segmentation_rendering()
        mr.update_scene(data, cam, scene_option=opt)
        ms = mr.render().copy()
        mr.disable_segmentation_rendering()
        mr.enable_depth_rendering()
        mr.update_scene(data, cam, scene_option=opt)
        md = mr.render().copy()
    finally:
        mr.close()
    is_geom = (ms[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & (ms[..., 0] >= 0)
    seg = np.where(is_geom, scene.geom_entity[np.clip(ms[..., 0], 0, None)], 0)
    return seg, md, is_geom


def assert_matches_mujoco_renderer(scene, data, cam, depth, seg, min_entities, rgba=None, ties=()):
    """The issue's check against ``mujoco.Renderer``: every entity of >= 50 pixels in MuJoCo's picture
    (at least ``min_entities``) has segmentation IoU >= 0.97, and depth is within 2 mm on 99.9% of
    the pixels where both name the same geom entity (> 99% of MuJoCo's geom pixels). ``ties``:
    entities exempt from the IoU bound because they are coplanar with another (the z-buffer picks
    either: the caller shows that separately) -> MuJoCo's geom pixels beyond znear (bool [H, W])."""
    mseg, mdepth, is_geom = mujoco_seg_depth(scene, data, cam, rgba=rgba)
    # MuJoCo clips geometry nearer than znear (e.g. the fingertips in the wrist view); the ray
    # caster does not, so those pixels are left out of the comparison.
    znear = scene.mj_model.vis.map.znear * scene.mj_model.stat.extent
    keep = depth > znear + 1e-3
    seg, mseg, is_geom = np.where(keep, seg, -1), np.where(keep, mseg, -1), is_geom & keep
    ents = [e for e in np.unique(mseg) if e > 0 and (mseg == e).sum() >= 50]
    assert len(ents) >= min_entities, ents
    for e in ents:
        a, b = seg == e, mseg == e
        iou = (a & b).sum() / (a | b).sum()
        assert iou >= 0.97 or e in ties, (cam, scene.entity_names[e], iou)
    agree = is_geom & (seg == mseg)
    err = np.abs(depth - mdepth)[agree]
    assert agree.sum() > 0.99 * is_geom.sum()
    assert (err <= 0.002).mean() >= 0.999, np.percentile(err, [50, 99, 99.9])
    return is_geom


@pytest.mark.parametrize("which,cam", [("library", "front"), ("library", "wrist"), ("demo", "front"),
                                       ("library_pairs", "front"), ("library_pairs", "wrist")])
def test_segmentation_and_depth_match_mujoco_renderer(request, which, cam):
    scene, xpos, xquat, data, rend, frames = request.getfixturevalue(which)
    rgb, depth, seg, overflow = frames[cam]
    assert int(overflow) == 0
    # the scene has more geoms of some type than the per-tile capacity, so top_k culling is exercised
    assert rend.cull == "pairs" or any(g.culled and len(g.gids) > rend.k_cull[G.TYPE_NAMES[g.gtype]]
                                       for g in rend.groups)
    is_geom = assert_matches_mujoco_renderer(scene, data, cam, depth, seg, min_entities=7)
    assert rgb.dtype == np.uint8 and rgb.shape == (256, 256, 3) and seg.dtype == np.int32
    # shading: lit table brighter than shadowed table, both darker than the base colour
    table = (seg == 0) & is_geom & (rgb.max(-1) > 0)
    lum = rgb.mean(-1)[table]
    assert lum.max() - lum.min() > 40


def test_vmap_worlds_and_hidden_geoms(library):
    """Two worlds in one vmap; world 1 hides one cube (alpha 0): it vanishes from its frame only."""
    scene, xpos, xquat, _, rend, frames = library
    cube = int(scene.obj_entity[0])
    rgba = np.stack([scene.geom_rgba, scene.geom_rgba])
    rgba[1, scene.geom_entity == cube, 3] = 0.0
    batch = jax.jit(jax.vmap(lambda p, q, c: rend.render(p, q, c, "front")))
    rgb, depth, seg = map(np.asarray, batch(np.stack([xpos, xpos]), np.stack([xquat, xquat]), rgba))
    np.testing.assert_array_equal(seg[0], frames["front"][2])
    np.testing.assert_array_equal(rgb[0], frames["front"][0])
    np.testing.assert_allclose(depth[0], frames["front"][1], atol=1e-6)
    assert (seg[0] == cube).sum() >= 50 and not (seg[1] == cube).any()
    gone = seg[0] == cube
    assert (seg[1][gone] == 0).mean() > 0.9           # the table shows through where the cube was
    np.testing.assert_array_equal(seg[1][~gone], seg[0][~gone])


@pytest.mark.parametrize("cam", CAMERAS)
def test_project_and_pixel_ray_against_numpy_camera(demo, cam):
    scene, xpos, xquat, data, rend, _ = demo
    cid = mujoco.mj_name2id(scene.mj_model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
    cpos, cmat = data.cam_xpos[cid], data.cam_xmat[cid].reshape(3, 3)
    f = 128 / np.tan(np.deg2rad(scene.mj_model.cam_fovy[cid]) / 2)
    pts = np.random.default_rng(0).uniform([-0.3, -0.3, 0], [0.3, 0.3, 0.1], (50, 3))
    pc = (pts - cpos) @ cmat
    ref = np.stack([127.5 + f * pc[:, 0] / -pc[:, 2], 127.5 - f * pc[:, 1] / -pc[:, 2]], -1)
    xy = np.asarray(rend.project(pts, cam, xpos, xquat))
    np.testing.assert_allclose(xy, ref, atol=1e-3)
    o, d = map(np.asarray, rend.pixel_ray(cam, xy[:, ::-1], xpos, xquat))
    np.testing.assert_allclose(o, np.broadcast_to(cpos, o.shape), atol=1e-5)
    u = (pts - cpos) / np.linalg.norm(pts - cpos, axis=-1, keepdims=True)
    np.testing.assert_allclose(d, u, atol=1e-5)


GROUPS_012 = np.array([1, 1, 1, 0, 0, 0], np.uint8)   # the geom groups the renderer draws


def test_raycast_matches_mj_ray(library):
    scene, xpos, xquat, data, rend, _ = library
    rng = np.random.default_rng(1)
    yx = rng.uniform(0, 255, (300, 2))
    o, d = map(np.asarray, rend.pixel_ray("front", yx, xpos, xquat))
    dist, ent, point = map(np.asarray, jax.jit(lambda o, d, p, q, c: rend.raycast(o, d, p, q, c))(
        o, d, xpos, xquat, scene.geom_rgba))
    geomid = np.zeros(1, np.int32)
    for i in range(len(yx)):
        ref = mujoco.mj_ray(scene.mj_model, data, o[i].astype(np.float64), d[i].astype(np.float64), GROUPS_012, 1,
                            -1, geomid)
        ref_ent = scene.geom_entity[geomid[0]] if ref >= 0 else -1
        assert ent[i] == ref_ent, (i, yx[i], ent[i], ref_ent)
        if ref >= 0:
            assert abs(dist[i] - ref) < 1e-4, (i, dist[i], ref)
            np.testing.assert_allclose(point[i], o[i] + ref * d[i], atol=2e-4)
    assert (ent >= 1).sum() >= 20   # many rays hit the arm or objects, not only the table


def test_mask_centroid_and_projection_of_sphere(demo):
    scene, xpos, xquat, _, rend, frames = demo
    seg = frames["front"][2]
    ents = np.array([scene.entity_names.index(n) for n in ("ball", "cube_red", "egg")] + [99])
    yx = np.asarray(mask_centroid_yx(seg, ents))
    for k, e in enumerate(ents[:3]):
        rows, cols = np.nonzero(seg == e)
        np.testing.assert_allclose(yx[k], [rows.mean(), cols.mean()], atol=1e-3)
    np.testing.assert_array_equal(yx[3], [-1, -1])
    ball_body = mujoco.mj_name2id(scene.mj_model, mujoco.mjtObj.mjOBJ_BODY, "ball")
    xy = np.asarray(rend.project(xpos[ball_body], "front", xpos, xquat))
    assert np.abs(xy[::-1] - yx[0]).max() <= 1.0, (xy, yx[0])


def test_visibility_matches_mj_ray_reference(demo):
    scene, xpos, xquat, data, rend, _ = demo
    names = scene.entity_names
    ents = scene.obj_entity
    frac, occ = map(np.asarray, jax.jit(lambda p, q, e: rend.visibility(p, q, e, "front", scene.geom_rgba))(
        xpos, xquat, ents))
    body, local, valid = rend._samples
    cid = mujoco.mj_name2id(scene.mj_model, mujoco.mjtObj.mjOBJ_CAMERA, "front")
    cpos = data.cam_xpos[cid]
    geomid = np.zeros(1, np.int32)
    for k, e in enumerate(ents):
        seen, occluders = 0, []
        for s in np.nonzero(valid[e])[0]:
            p = data.xpos[body[e, s]] + data.xmat[body[e, s]].reshape(3, 3) @ local[e, s]
            vec = p - cpos
            dist = mujoco.mj_ray(scene.mj_model, data, cpos, vec / np.linalg.norm(vec), GROUPS_012, 1, -1,
                                geomid)
            hit = scene.geom_entity[geomid[0]] if dist >= 0 else -1
            visible_geom = dist < 0 or scene.geom_rgba[geomid[0], 3] > 0
            assert visible_geom or names[e] == "patch"
            if hit == e:
                seen += 1
            elif hit >= 0 and dist < np.linalg.norm(vec) - 1e-4:
                occluders.append(hit)
        ref = seen / valid[e].sum()
        if names[e] != "patch":   # mj_ray does not skip alpha-0 geoms; the renderer does
            assert abs(frac[k] - ref) < 1e-6, (names[e], frac[k], ref)
            want = max(set(occluders), key=occluders.count) if occluders else -1
            assert occ[k] == want, (names[e], occ[k], want)
    by = dict(zip([names[e] for e in ents], zip(frac, occ)))
    assert by["cube_hidden"] == (0.0, names.index("container"))
    assert by["ball"][0] == 1.0 and by["patch"] == (0.0, -1)


def test_annotate_and_write_mp4(tmp_path, demo):
    rgb = demo[5]["front"][0]
    out = annotate(rgb, ["A", "B"], [[40.0, 60.0], [200.0, 180.0]])
    diff = np.abs(out.astype(int) - rgb).sum(-1) > 0
    rows, cols = np.nonzero(diff)
    assert diff[50:70, 30:50].any() and diff[170:190, 190:210].any()
    assert not diff[100:140, 100:140].any()
    path = write_mp4(np.stack([rgb, out, rgb]), str(tmp_path / "ep.mp4"))
    cap = cv2.VideoCapture(path)
    read = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        read.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    cap.release()
    assert len(read) == 3 and read[0].shape == (256, 256, 3)
    assert np.abs(read[0].astype(int) - rgb).mean() < 8


def test_bad_input_errors(demo):
    scene, xpos, xquat, _, rend, _ = demo
    with pytest.raises(ValueError, match="unknown camera 'frnt'; valid: front"):
        rend.render(xpos, xquat, scene.geom_rgba, "frnt")
    with pytest.raises(ValueError, match="geom_rgba"):
        rend.render(xpos, xquat, scene.geom_rgba[:3], "front")
    with pytest.raises(ValueError, match="width"):
        Renderer(scene, RenderConfig(width=0))
    assert RenderConfig().resolved_impl() == "xla" and rend.impl == "xla"      # 'auto' off a GPU
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><asset><mesh name="t" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>'
        '<worldbody><geom name="tet" type="mesh" mesh="t"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="geom 'tet'.*mesh"):
        Renderer(m)


def test_every_primitive_matches_mj_ray(demo):
    """Rays from random points around the demo scene aimed at random points inside each geom:
    distance and entity against MuJoCo's analytic ray casts (plane, sphere, capsule, ellipsoid,
    cylinder, box)."""
    scene, xpos, xquat, data, rend, _ = demo
    m = scene.mj_model
    rng = np.random.default_rng(3)
    n = 40
    gids = np.repeat(np.arange(m.ngeom), n)
    target = data.geom_xpos[gids] + rng.uniform(-0.5, 0.5, (len(gids), 3)) * m.geom_size[gids].min(-1, keepdims=True)
    direction = rng.normal(size=(len(gids), 3))
    direction[:, 2] = -np.abs(direction[:, 2])          # from above, so planes are hit from their front
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    origin = target - 1.5 * direction
    dist, ent, _ = map(np.asarray, jax.jit(lambda o, d, p, q, c: rend.raycast(o, d, p, q, c))(
        origin, direction, xpos, xquat, scene.geom_rgba))     # like mj_ray, skips alpha-0 geoms
    geomid = np.zeros(1, np.int32)
    types_hit = set()
    for i in range(len(gids)):
        ref = mujoco.mj_ray(m, data, origin[i], direction[i], GROUPS_012, 1, -1, geomid)
        assert (ref >= 0) == np.isfinite(dist[i]), (i, ref, dist[i])
        if ref >= 0:
            assert ent[i] == scene.geom_entity[geomid[0]], (i, m.geom_type[geomid[0]])
            assert abs(dist[i] - ref) < 1e-4, (i, m.geom_type[geomid[0]], dist[i], ref)
            types_hit.add(int(m.geom_type[geomid[0]]))
    assert types_hit == {G.PLANE, G.SPHERE, G.CAPSULE, G.ELLIPSOID, G.CYLINDER, G.BOX}


def test_pair_culling_equals_tile_culling(library, library_pairs):
    """Both culling schemes draw the same picture (tile culling with enough shadow candidates,
    k_shadow=16, so neither drops a shadow caster); too small a pair capacity is counted."""
    scene, xpos, xquat, _, _, pairs = library_pairs
    tiles = _frames(Renderer(scene, RenderConfig(256, 256, cull="tiles", k_shadow=16)), xpos, xquat, scene.geom_rgba, CAMERAS)
    for cam in CAMERAS:
        (r0, d0, s0, o0), (r1, d1, s1, o1) = tiles[cam], pairs[cam]
        assert int(o0) == 0 and int(o1) == 0
        assert (s0 == s1).mean() > 0.999, cam
        same = s0 == s1
        np.testing.assert_allclose(d1[same], d0[same], rtol=2e-4, atol=1e-6)
        assert (np.abs(r0.astype(int) - r1).max(-1)[same] > 2).mean() < 1e-3, cam
    small = Renderer(scene, RenderConfig(256, 256, cull="pairs", pair_cap={"box": 8}))
    *_, dropped, info = jax.device_get(jax.jit(lambda p, q, c: small.render_debug(p, q, c, "front"))(
        xpos, xquat, scene.geom_rgba))
    assert int(dropped) == int(info["box"]) - 8 > 0 and bool(info["overflow"])     # counted and flagged
    with pytest.raises(ValueError, match="pair_cap: unknown key 'boxes'"):
        Renderer(scene, RenderConfig(cull="pairs", pair_cap={"boxes": 8}))
    with pytest.raises(ValueError, match="cull='pair'"):
        Renderer(scene, RenderConfig(cull="pair"))


def _episode_states(name, indices):
    """(scene, [(qpos, mocap_pos, mocap_quat, rgba)]): test episodes of task ``name`` at reset, placed
    as ``env.reset`` places them (no physics backend: one jitted episode function, no eager reset)."""
    import envs
    from envs.scene.layout import default_state, place_objects
    task = envs.TASKS[name]
    eps = jax.device_get(jax.jit(jax.vmap(lambda i: task.episode("test", 0, i)))(np.asarray(indices, np.int32)))
    home = default_state(task.scene)
    states = []
    for i in range(len(indices)):
        ep = jax.tree.map(lambda x, i=i: x[i], eps)
        q, mp, mq = map(np.asarray, place_objects(task.scene, *home, ep.obj_pos, ep.obj_quat, ep.obj_active))
        states.append((q.astype(np.float64), mp, mq, np.asarray(ep.geom_rgba, np.float32)))
    return task.scene, states


def _poses(scene, states):
    """xpos [B,nbody,3], xquat [B,nbody,4], rgba [B,ngeom,4] of ``_episode_states``-like states
    (C MuJoCo forward kinematics)."""
    from envs.render.scenes import forward
    ds = [forward(scene, q, mp, mq) for q, mp, mq, _ in states]
    return (np.stack([d.xpos for d in ds]).astype(np.float32), np.stack([d.xquat for d in ds]).astype(np.float32),
            np.stack([st[3] for st in states]))


def _task_worlds(name, indices):
    """(scene, xpos [B,nbody,3], xquat [B,nbody,4], rgba [B,ngeom,4]) at the reset of test episodes."""
    scene, states = _episode_states(name, indices)
    return (scene, *_poses(scene, states))


def _reach(scene, state, targets, iters=100):
    """``state`` (qpos, mocap_pos, mocap_quat, rgba) with the arm moved so the TCP is at each of
    ``targets`` [n,3], the gripper pointing down with the fingers along world x (damped least squares
    on C MuJoCo's TCP-site Jacobian, host: no JAX program to compile) -> n states."""
    from envs import controller
    m = scene.mj_model
    d = mujoco.MjData(m)
    down = np.zeros(9)
    mujoco.mju_quat2Mat(down, np.asarray(controller.quat_from_rpy(np.array([np.pi, 0.0, np.pi / 2])), np.float64))
    down = down.reshape(3, 3)
    adr, dof, site = scene.arm_qpos_adr, scene.arm_dof_adr, scene.tcp_site
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    states = []
    for target in np.asarray(targets, np.float64):
        d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = state[:3]
        for _ in range(iters):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            rot = d.site_xmat[site].reshape(3, 3)
            err = np.concatenate([target - d.site_xpos[site], 0.5 * np.cross(rot.T, down.T).sum(0)])
            mujoco.mj_jacSite(m, d, jp, jr, site)
            jac = np.concatenate([jp[:, dof], jr[:, dof]])
            dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err)
            d.qpos[adr] = np.clip(d.qpos[adr] + dq, scene.arm_range[:, 0], scene.arm_range[:, 1])
        mujoco.mj_kinematics(m, d)
        assert np.abs(d.site_xpos[site] - target).max() < 1e-3, (target, d.site_xpos[site])
        assert np.abs(d.site_xmat[site].reshape(3, 3) - down).max() < 1e-3
        states.append((d.qpos.copy(), *state[1:]))
    return states


@functools.lru_cache(maxsize=None)
def _jitted(rend, cam):
    """(jit(vmap(render_debug)), jit(render_batch_debug)) of ``rend`` for ``cam``, compiled once per
    renderer, camera and batch shape however often a test calls them."""
    return (jax.jit(jax.vmap(lambda p, q, c: rend.render_debug(p, q, c, cam))),
            jax.jit(lambda p, q, c: rend.render_batch_debug(p, q, c, cam)))


@pytest.fixture(scope="module")
def video_unmask():
    """VideoUnmask's hard test episode 38 (15 containers, 95 boxes on the table; at reset the three
    cubes lie under raised containers) at reset and with the arm reaching: the TCP 5 cm above the
    first container, at the first cube (inside its container) and towards the front camera (x 0.19 m,
    12 cm up: about as far as the gripper reaches pointing down). -> (scene, Renderer at the
    defaults, xpos [4,nbody,3], xquat [4,nbody,4], rgba [4,ngeom,4], world labels)."""
    scene, (state,) = _episode_states("VideoUnmask", [38])
    obj = _poses(scene, [state])[0][0][scene.obj_body]
    on_table = np.abs(obj[:, :2]).max(-1) < 0.5
    container, cube = (next(i for i in range(scene.nobj) if on_table[i] and scene.obj_kind[i] == k)
                       for k in ("container", "cube"))
    targets = [obj[container] + [0.0, 0.0, 0.05], obj[cube], [0.19, 0.0, 0.12]]
    labels = ("reset", "above a container", "at a cube", "towards the front camera")
    return (scene, Renderer(scene, RenderConfig(256, 256)), *_poses(scene, [state] + _reach(scene, state, targets)), labels)


def test_pair_capacity_holds_the_busiest_task_scene(video_unmask):
    """VideoUnmask's hard episodes put 15 containers (95 boxes) on the table: the pair work lists are
    sized per scene (``PAIRS_PER_GEOM``), so nothing is dropped (front camera, at reset and with the
    arm reaching); the old fixed default dropped ~1,100 items there (whole container walls missing
    from the picture)."""
    from envs.render.capacity import DEFAULT_PAIR_CAP, PAIRS_PER_GEOM
    scene, rend, xpos, xquat, rgba, _ = video_unmask
    nbox = sum(len(g.gids) for g in rend.groups if g.culled and G.TYPE_NAMES[g.gtype] == "box")
    caps = rend.pair_caps("front")
    assert caps["box"] == max(DEFAULT_PAIR_CAP["box"], PAIRS_PER_GEOM * nbox) > DEFAULT_PAIR_CAP["box"]
    assert not jax.device_get(_jitted(rend, "front")[0](xpos, xquat, rgba))[3].any()


class _Unculled(Renderer):
    """``cull="pairs"`` without culling: every (tile, visible geom) pair is a primary and a shadow work
    item (give it ``pair_cap`` >= tiles x geoms of a type): brute force through the same kernels."""

    def _frame_setup(self, xpos, xquat, geom_rgba, camera):
        *head, overlap, near_z = super()._frame_setup(xpos, xquat, geom_rgba, camera)
        return (*head, jnp.broadcast_to(head[2][None], overlap.shape), near_z)     # head[2]: visible [G]

    def _light_overlap(self, p, active, light, c, r, vis):
        return jnp.broadcast_to(vis[None], (p.shape[0], vis.shape[0]))


def test_wrist_camera_lists_hold_the_arm_reaching(video_unmask):
    """The wrist camera rides on the hand, so what the arm reaches for (container walls) and the arm's
    own shadow fill its view. With one capacity for every camera and the old culling (bounding
    rectangle on screen, bounding sphere across the light; f887af6) the wrist camera's lists dropped
    3,175, 4,511 and 666 items in the three reaching worlds here (~17,000 pixels of shadow missing
    above the container and at the cube) and the front camera's 612 with the arm reaching towards it
    (5,341 pixels of the arm missing; still 60 with a 1,536-item capsule list). Now nothing is
    dropped on either camera, and the pictures equal brute force (``_Unculled``: no culling, nothing
    dropped), which also checks that the swept-sphere and light-extent culling lose no hit."""
    scene, rend, xpos, xquat, rgba, labels = video_unmask
    ntiles = len(rend._tile_rect)
    brute = _Unculled(scene, RenderConfig(256, 256, pair_cap={
        pre + G.TYPE_NAMES[g.gtype]: ntiles * len(g.gids) for g in rend.groups if g.culled for pre in ("", "shadow_")}))
    info = {}
    for cam in ("wrist", "front"):
        rgb, depth, seg, dropped, *more = jax.device_get(_jitted(rend, cam)[0](xpos, xquat, rgba))
        assert not dropped.any(), (cam, dict(zip(labels, dropped.tolist())))
        one = jax.jit(lambda p, q, c, cam=cam: brute.render_debug(p, q, c, cam))
        for b in range(len(labels)):           # one world at a time: the unculled lists are large
            r0, d0, s0, o0, _ = jax.device_get(one(xpos[b], xquat[b], rgba[b]))
            assert int(o0) == 0
            np.testing.assert_array_equal(seg[b], s0, err_msg=f"{cam}, {labels[b]}")
            np.testing.assert_array_equal(rgb[b], r0, err_msg=f"{cam}, {labels[b]}")
            np.testing.assert_array_equal(depth[b], d0, err_msg=f"{cam}, {labels[b]}")
        info[cam] = more[0]
        assert not info[cam].pop("overflow").any()
        caps = rend.pair_caps(cam)
        assert all(v.max() <= caps[k] for k, v in info[cam].items()), (cam, info[cam], caps)
    assert rend.camera_moves("wrist") and not rend.camera_moves("front")
    # why the wrist camera has its own capacities (MOVING_PAIR_CAP): it needs more than the front's
    assert info["wrist"]["shadow_capsule"].max() > rend.pair_caps("front")["shadow_capsule"], info["wrist"]
    # and why the front camera's capsule list grew from 1,024 to 2,048: the arm reaching towards it
    assert info["front"]["capsule"][3] > 1536, info["front"]


def _batch_vs_vmap(rend, xpos, xquat, rgba, cam="front", ref=None):
    """render_batch_debug against jax.vmap(render_debug) (``ref``: its output, if already computed):
    same pictures and dropped counts -> (path name, info, dropped, ref)."""
    from envs.render.batch import BATCH_PATHS
    per_world, batch = _jitted(rend, cam)
    if ref is None:
        ref = jax.device_get(per_world(xpos, xquat, rgba))
    r0, d0, s0, o0, _ = ref
    r1, d1, s1, o1, info = jax.device_get(batch(xpos, xquat, rgba))
    assert r1.shape == r0.shape and r1.dtype == np.uint8 and s1.dtype == np.int32 and d1.dtype == np.float32
    np.testing.assert_array_equal(r1, r0)
    np.testing.assert_array_equal(s1, s0)
    np.testing.assert_allclose(d1, d0, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(o1, o0)
    assert bool(info.pop("overflow")) == bool((o1 > 0).any())
    return BATCH_PATHS[int(info["path"])], {k: int(v) for k, v in info.items()}, o1, ref


def _crowded(rend, xpos, xquat, cam="front"):
    """``xpos`` [B,nbody,3] with every body but the world piled on the camera's axis 8 cm in front of
    it: their geoms fill the view, so each world needs several times its usual work items (the batch
    lists overflow; PatternLock's cylinders overflow a per-world list)."""
    out = xpos.copy()
    for b in range(len(xpos)):
        pos, rot = map(np.asarray, rend.camera_pose(cam, xpos[b], xquat[b]))
        out[b, 1:] = pos - 0.08 * rot[:, 2]
    return out


def test_render_batch_equals_vmap_render_library(library):
    """Batch-sized work lists draw exactly what vmap(render) draws, on the batch lists, on the per-world
    fallback (a crowded batch that overflows the batch lists), with only the shadow rays falling back
    (tiny shadow batch_frac), and when a world overflows its per-world pair_cap (the fallback
    reproduces the dropped counts). Two renderers, each compiled once for both of its batches."""
    from envs.render.scenes import forward, library_states
    scene = library[0]
    ds = [forward(scene, *st) for st in library_states(scene, 3, seed=2)]
    xpos, xquat = (np.stack([getattr(d, k) for d in ds]).astype(np.float32) for k in ("xpos", "xquat"))
    rgba = np.stack([scene.geom_rgba] * 3).astype(np.float32)
    rgba[1, scene.geom_entity == int(scene.obj_entity[0]), 3] = 0.0       # per-world colours are honoured
    fast = Renderer(scene, RenderConfig(64, 64))
    path, info, _, ref = _batch_vs_vmap(fast, xpos, xquat, rgba)
    assert path == "batch" and info["box"] > 0 and info["shadow_box"] > 0
    assert all(0 <= info[k] <= fast.batch_caps(3, "front")[k] for k in info if k != "path")
    path, info, _, _ = _batch_vs_vmap(fast, _crowded(fast, xpos, xquat), xquat, rgba)
    assert path == "per_world" and info["shadow_box"] == -1
    # world 0 overflows its per-world box list by one item while the batch list (3 x that) would hold
    # the batch: the per-world path runs anyway, so world 0 drops exactly what vmap(render) drops
    hidden = rgba.copy()
    hidden[1:, np.isin(scene.geom_entity, scene.obj_entity), 3] = 0.0
    overlap = jax.jit(jax.vmap(lambda p, q, c: fast._frame_setup(p, q, c, "front")[6]))(xpos, xquat, hidden)
    boxes = np.concatenate([g.gids for g in fast.groups if g.culled and G.TYPE_NAMES[g.gtype] == "box"])
    nbox = np.asarray(overlap)[:, :, boxes].sum((1, 2))
    assert 3 * (nbox[0] - 1) >= nbox.sum() and nbox.max() == nbox[0], nbox
    shadow_only = {k: 1e-3 for k in fast.pair_caps("front") if k.startswith("shadow_")}
    small = Renderer(scene, RenderConfig(64, 64, pair_cap={"box": int(nbox[0]) - 1}, batch_frac={**{k: 1.0 for k in fast.pair_caps(
        "front")}, **shadow_only}))
    path, _, dropped, _ = _batch_vs_vmap(small, xpos, xquat, hidden)
    assert path == "per_world" and dropped.shape == (3,) and dropped[0] >= 1
    # every object hidden: the primary lists hold the batch, the shadow lists (1e-3 of the per-world
    # capacity per world) do not, so only the shadow rays take the per-world lists
    hidden[0] = hidden[1]
    path, *_ = _batch_vs_vmap(small, xpos, xquat, hidden)
    assert path == "batch_primary"


@pytest.mark.parametrize("task,indices", [("VideoUnmask", [38, 1]), ("PatternLock", [0, 1, 2])])
def test_render_batch_equals_vmap_render_task_scenes(task, indices):
    """Scenes with many geoms (VideoUnmask's hard episode 38: 15 containers; PatternLock's grid of
    cylinders): the batch lists (default batch_frac) and the fallback (a crowded batch: the batch
    lists overflow) both equal vmap(render), one compiled program each."""
    scene, xpos, xquat, rgba = _task_worlds(task, indices)
    rend = Renderer(scene, RenderConfig(64, 64))
    path, info, _, _ = _batch_vs_vmap(rend, xpos, xquat, rgba)
    assert path == "batch" and max(v for k, v in info.items() if k != "path") > 0
    assert _batch_vs_vmap(rend, _crowded(rend, xpos, xquat), xquat, rgba)[0] == "per_world"


def test_render_batch_bad_inputs(library):
    scene, xpos, xquat, _, _, _ = library
    rend = Renderer(scene, RenderConfig(32, 32))
    with pytest.raises(ValueError, match=r"render_batch\(xpos\): expected shape \(B, "):
        rend.render_batch(xpos, xquat[None], scene.geom_rgba[None], "front")
    with pytest.raises(ValueError, match="batch sizes differ"):
        rend.render_batch(xpos[None], np.stack([xquat, xquat]), scene.geom_rgba[None], "front")
    with pytest.raises(ValueError, match="render_batch needs cull='pairs'"):
        Renderer(scene, RenderConfig(32, 32, cull="tiles")).render_batch(xpos[None], xquat[None], scene.geom_rgba[None], "front")
    with pytest.raises(ValueError, match="batch_frac: unknown key 'boxes'"):
        Renderer(scene, RenderConfig(batch_frac={"boxes": 0.5}))
    with pytest.raises(ValueError, match=r"batch_frac\['box'\]=0.0"):
        Renderer(scene, RenderConfig(batch_frac={"box": 0.0}))


def _fused_vs_xla(scene, xpos, xquat, rgba, cam, res, tile, **kw):
    """impl="fused" against the XLA pair-list path (same tile, capacities) on one batch: (xla, fused)
    outputs (rgb, depth, seg, dropped) as numpy."""
    xla = Renderer(scene, RenderConfig(res, res, tile=tile, **kw))
    fused = Renderer(scene, RenderConfig(res, res, tile=tile, impl="fused", **kw))
    ref = jax.device_get(jax.jit(jax.vmap(lambda p, q, c: xla.render_debug(p, q, c, cam)[:4]))(xpos, xquat, rgba))
    out = jax.device_get(jax.jit(lambda p, q, c: fused.render_batch_debug(p, q, c, cam)[:4])(xpos, xquat, rgba))
    return ref, out


def _assert_same_pictures(ref, out, max_seg_diff=0, max_edge_flips=0):
    """``max_edge_flips``: pixels (same id on both paths) whose colours may differ by more than
    rounding, each where the hit point sits on an edge of the shading: a shadow's edge (the shadow
    ray grazes an occluder) or a cylinder's rim (cap or side normal; PatternLock's 1 mm discs). The
    XLA path starts from its packed-key depth (relative error ~1e-5 here), the kernel from the
    full-precision one, so the two can fall on either side. Each such pixel must be an edge
    displaced by less than a pixel: the kernel's colour there appears (within 1) among the XLA
    path's 3 x 3 neighbours of it. (Not the converse: on a rim the XLA path can show the side's
    shade, seen nowhere else.) A colour the kernel gets wrong inside a face fails this."""
    (r0, d0, s0, o0), (r1, d1, s1, o1) = ref, out
    assert r1.shape == r0.shape and r1.dtype == np.uint8 and d1.dtype == np.float32 and s1.dtype == np.int32
    assert (s1 != s0).sum() <= max_seg_diff, (s1 != s0).sum()
    same = s1 == s0
    # colours: the XLA path rounds half to even, the kernel half up; depth: the XLA path keeps the
    # nearest hit as a packed key (depth to 32 - geom bits bits, relative error < 2**-17 here)
    a, b = r0.astype(int), r1.astype(int)
    flips = same & (np.abs(b - a).max(-1) > 1)
    assert flips.sum() <= max_edge_flips, (int(flips.sum()), np.argwhere(flips)[:5].tolist())
    for w, y, x in np.argwhere(flips):
        win = (w, slice(max(y - 1, 0), y + 2), slice(max(x - 1, 0), x + 2))
        seen = np.abs(a[win] - b[w, y, x]).max(-1).min() <= 1    # the kernel's colour next to it on the XLA path
        assert seen, (int(w), int(y), int(x), a[w, y, x].tolist(), b[w, y, x].tolist())
    np.testing.assert_allclose(d1[same], d0[same], rtol=2e-5, atol=1e-6)
    np.testing.assert_array_equal(o1, o0)


def test_fused_kernel_equals_xla_path(library):
    """Renderer(impl="fused"), one Pallas kernel per tile (interpreted on a CPU), draws what the XLA
    path draws: library scene, front and wrist cameras, per-world colours (an object hidden in world 1),
    tile 16 and 8; and with a box list too small for the scene, both drop the same items."""
    from envs.render.scenes import forward, library_states
    scene = library[0]
    ds = [forward(scene, *st) for st in library_states(scene, 2, seed=3)]
    xpos, xquat = (np.stack([getattr(d, k) for d in ds]).astype(np.float32) for k in ("xpos", "xquat"))
    rgba = np.stack([scene.geom_rgba] * 2).astype(np.float32)
    rgba[1, scene.geom_entity == int(scene.obj_entity[0]), 3] = 0.0
    for cam, tile in (("front", 16), ("wrist", 8)):
        ref, out = _fused_vs_xla(scene, xpos, xquat, rgba, cam, 64, tile)
        assert (ref[2] > 0).mean() > 0.1, cam   # objects and the arm are in view (15% of the front view)
        _assert_same_pictures(ref, out)
    ref, out = _fused_vs_xla(scene, xpos, xquat, rgba, "front", 32, 16, pair_cap={"box": 4})
    assert (out[3] > 0).all()
    _assert_same_pictures(ref, out)
    # the render bench's --impl both reports these pictures' differences through diff_stats
    from ledger_jax.bench.render import diff_stats
    stats = jax.device_get(diff_stats(ref[:3], out[:3]))
    assert int(stats["seg_pixels_differ"]) == 0 and int(stats["rgb_max_abs_same_id"]) <= 1
    assert float(stats["depth_max_abs_same_id"]) <= 2e-5 * float(np.abs(ref[1][np.isfinite(ref[1])]).max()) + 1e-6
    seg, rgb = out[2].copy(), out[0].copy()
    seg[0, :2, :3] = -7                                  # 6 pixels of another id
    rgb[1, 5, 6] = np.where(rgb[1, 5, 6] > 127, 0, 255)   # one pixel's colour far off
    stats = jax.device_get(diff_stats(ref[:3], (rgb, out[1], seg)))
    assert int(stats["seg_pixels_differ"]) == 6 and float(stats["seg_frac_differ"]) == 6 / seg.size
    assert int(stats["rgb_pixels_over_8"]) == 1 and int(stats["rgb_max_abs_same_id"]) >= 128
    # the single-world API (a batch of one; under vmap Pallas adds a grid axis) draws the same
    fused = Renderer(scene, RenderConfig(32, 32, tile=16, impl="fused", pair_cap={"box": 4}))
    per_world = jax.device_get(jax.jit(jax.vmap(lambda p, q, c: fused.render_debug(p, q, c, "front")[:4]))(
        xpos, xquat, rgba))
    for a, b in zip(per_world, out):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="power-of-two tile"):
        Renderer(scene, RenderConfig(64, 64, tile=12, impl="fused"))
    with pytest.raises(ValueError, match=r"impl='fused'\): needs cull='pairs'"):
        Renderer(scene, RenderConfig(64, 64, impl="fused", cull="tiles"))
    with pytest.raises(ValueError, match="valid: xla, fused"):
        Renderer(scene, RenderConfig(64, 64, impl="triton"))


@pytest.mark.gpu
@pytest.mark.parametrize("task", ["VideoUnmask", "PatternLock"])
def test_fused_kernel_on_gpu_equals_xla_path(task):
    """On the accelerator the kernel compiles through Pallas' Triton backend: task scenes at 256x256,
    both cameras, against the XLA path on the same device (a handful of edge pixels may differ, as
    the two compilers contract floating-point operations differently)."""
    scene, xpos, xquat, rgba = _task_worlds(task, [38, 1, 2])
    for cam in CAMERAS:
        ref, out = _fused_vs_xla(scene, xpos, xquat, rgba, cam, 256, 16)
        _assert_same_pictures(ref, out, max_seg_diff=int(0.001 * ref[2].size), max_edge_flips=int(0.001 * ref[2].size))


def test_fused_kernel_equals_xla_path_on_a_task_scene_at_256():
    """The kernel (interpreted) on VideoUnmask's front camera at the policy's 256 x 256 (episode 38:
    15 containers, 109 culled geoms): segmentation identical; RGB within 1 except where the two
    paths' shadow rays graze a shadow's edge differently: at most 4 of 65,536 pixels (1 was seen
    here, lit on one path and in shadow on the other), each an edge (``_assert_same_pictures``
    checks its neighbours). A colour changed inside a face, away from any edge, fails that check."""
    scene, xpos, xquat, rgba = _task_worlds("VideoUnmask", [38])
    ref, out = _fused_vs_xla(scene, xpos, xquat, rgba, "front", 256, 16)
    same = ref[2] == out[2]
    flips = same & (np.abs(ref[0].astype(int) - out[0].astype(int)).max(-1) > 1)
    assert int(flips.sum()) <= 4, int(flips.sum())
    _assert_same_pictures(ref, out, max_edge_flips=4)
    rgb = out[0].copy()
    y, x = np.argwhere((ref[2][0] == ref[2][0, 128, 128]) & (ref[0][0].astype(int).sum(-1) > 150))[0]
    rgb[0, y, x] = rgb[0, y, x] // 3              # one pixel darkened inside a lit face
    with pytest.raises(AssertionError):
        _assert_same_pictures(ref, (rgb, *out[1:]), max_edge_flips=4)


def test_render_bench_runs_several_scenes_in_one_process(capsys, monkeypatch):
    """``bench render --scene A,B``: one JSON row per scene, in order, from one process (each scene's
    bench, ``_one_scene``, replaced by a recorder here: compiling two renderers on a CPU costs ~1
    minute); a bad name anywhere in the list stops it before the first scene is benched, naming the
    closest valid one."""
    from ledger_jax.bench import render as bench
    seen = []

    def one(args, name, device):
        seen.append((name, args.worlds, device.platform))
        return {"scene": name, "frames_per_s": 1.0}
    monkeypatch.setattr(bench, "_one_scene", one)
    with pytest.raises(SystemExit, match=r"--scene 'VideoUnmsk' unknown \(valid: VideoUnmask"):
        bench.main(["--backend", "cpu", "--scene", "library,VideoUnmsk", "--json"])
    assert seen == [] and capsys.readouterr().out == ""
    assert bench.main(["--backend", "cpu", "--worlds", "3", "--scene", "demo,PatternLock,library", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["scene"] for r in rows] == ["demo", "PatternLock", "library"]
    assert seen == [("demo", 3, "cpu"), ("PatternLock", 3, "cpu"), ("library", 3, "cpu")]
