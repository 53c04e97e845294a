"""Ray caster vs MuJoCo's own renderer and ray caster (mujoco.Renderer via EGL, mujoco.mj_ray)."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.render import Renderer, annotate, mask_centroid_yx, write_mp4
from envs.render.demo_scene import demo_poses, demo_scene

CAMERAS = ("front", "wrist")


@pytest.fixture(scope="module")
def demo():
    scene = demo_scene()
    xpos, xquat, data = demo_poses(scene)
    rend = Renderer(scene, 256, 256)
    frames = {cam: tuple(np.asarray(a) for a in jax.jit(lambda p, q, c, cam=cam: rend.render_debug(p, q, c, cam))(
        xpos, xquat, scene.geom_rgba)) for cam in CAMERAS}
    return scene, xpos, xquat, data, rend, frames


def mujoco_seg_depth(scene, data, cam, size=256):
    """MuJoCo's segmentation (mapped to entities) and depth; skips the test without an OpenGL context."""
    try:
        mr = mujoco.Renderer(scene.mj_model, size, size)
    except Exception as e:  # pragma: no cover - depends on the machine's GL libraries
        pytest.skip(f"mujoco.Renderer unavailable (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {e}")
    try:
        mr.enable_segmentation_rendering()
        mr.update_scene(data, cam)
        ms = mr.render().copy()
        mr.disable_segmentation_rendering()
        mr.enable_depth_rendering()
        mr.update_scene(data, cam)
        md = mr.render().copy()
    finally:
        mr.close()
    is_geom = (ms[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & (ms[..., 0] >= 0)
    seg = np.where(is_geom, scene.geom_entity[np.clip(ms[..., 0], 0, None)], 0)
    return seg, md, is_geom


@pytest.mark.parametrize("cam", CAMERAS)
def test_segmentation_and_depth_match_mujoco_renderer(demo, cam):
    scene, xpos, xquat, data, rend, frames = demo
    rgb, depth, seg, overflow = frames[cam]
    assert int(overflow) == 0
    mseg, mdepth, is_geom = mujoco_seg_depth(scene, data, cam)
    ents = [e for e in np.unique(mseg) if e > 0 and (mseg == e).sum() >= 50]
    assert len(ents) >= 7, ents
    for e in ents:
        a, b = seg == e, mseg == e
        iou = (a & b).sum() / (a | b).sum()
        assert iou >= 0.97, (cam, scene.entity_names[e], iou)
    agree = is_geom & (seg == mseg)
    err = np.abs(depth - mdepth)[agree]
    assert agree.mean() > 0.99
    assert (err <= 0.002).mean() >= 0.999, np.percentile(err, [50, 99, 99.9])
    assert rgb.dtype == np.uint8 and rgb.shape == (256, 256, 3) and seg.dtype == np.int32


def test_top_k_culling_matches_all_candidates(demo):
    """k_cull smaller than the number of boxes forces the top_k path; result must not change."""
    scene, xpos, xquat, _, _, frames = demo
    small = Renderer(scene, 256, 256, k_cull=3, k_shadow=2)
    rgb, depth, seg, overflow = map(np.asarray, jax.jit(lambda p, q, c: small.render_debug(p, q, c, "front"))(
        xpos, xquat, scene.geom_rgba))
    assert int(overflow) == 0
    np.testing.assert_array_equal(seg, frames["front"][2])
    np.testing.assert_allclose(depth, frames["front"][1], atol=1e-5)
    assert np.mean(np.abs(rgb.astype(int) - frames["front"][0])) < 0.5


def test_vmap_worlds_and_hidden_geoms(demo):
    """Two worlds in one vmap: the alpha-0 highlight patch appears only where its alpha is 1."""
    scene, xpos, xquat, *_ = demo
    rend = Renderer(scene, 64, 64)
    patch = scene.entity_names.index("patch")
    rgba = np.stack([scene.geom_rgba, scene.geom_rgba])
    rgba[1, scene.geom_entity == patch, 3] = 1.0
    batch = jax.jit(jax.vmap(lambda p, q, c: rend.render(p, q, c, "front")))
    rgb, depth, seg = map(np.asarray, batch(np.stack([xpos, xpos]), np.stack([xquat, xquat]), rgba))
    single = [np.asarray(a) for a in jax.jit(lambda p, q, c: rend.render(p, q, c, "front"))(xpos, xquat, rgba[1])]
    assert not (seg[0] == patch).any() and (seg[1] == patch).sum() >= 1
    np.testing.assert_array_equal(seg[1], single[2])
    np.testing.assert_array_equal(rgb[1], single[0])
    red = scene.entity_names.index("cube_red")
    assert (seg[0] == red).sum() > (seg[1] == red).sum()   # the patch covers part of the red cube's top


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


def test_raycast_matches_mj_ray(demo):
    scene, xpos, xquat, data, rend, _ = demo
    m = scene.mj_model
    rng = np.random.default_rng(1)
    yx = rng.uniform(0, 255, (200, 2))
    o, d = map(np.asarray, rend.pixel_ray("front", yx, xpos, xquat))
    dist, ent, point = map(np.asarray, rend.raycast(o, d, xpos, xquat, scene.geom_rgba))
    geomid = np.zeros(1, np.int32)
    for i in range(len(yx)):
        ref = mujoco.mj_ray(m, data, o[i].astype(np.float64), d[i].astype(np.float64), None, 1, -1, geomid)
        ref_ent = scene.geom_entity[geomid[0]] if ref >= 0 else -1
        assert ent[i] == ref_ent, (i, yx[i], ent[i], ref_ent)
        if ref >= 0:
            assert abs(dist[i] - ref) < 1e-4, (i, dist[i], ref)
            np.testing.assert_allclose(point[i], o[i] + ref * d[i], atol=2e-4)
    assert (ent >= 1).sum() >= 5   # some rays hit the arm or objects, not only the table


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
            dist = mujoco.mj_ray(scene.mj_model, data, cpos, vec / np.linalg.norm(vec), None, 1, -1, geomid)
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
        Renderer(scene, width=0)
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><asset><mesh name="t" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>'
        '<worldbody><geom name="tet" type="mesh" mesh="t"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="geom 'tet'.*mesh"):
        Renderer(m)
