"""Sample frames for the docs: ``python -m envs.render.samples [--out docs/frames] [--scenes ...]``.

Renders the front and wrist cameras (RGB, segmentation false-colour, depth) of the object-library
scene, the renderer's demo MJCF and any named task (its first test episode after ``Env.reset``),
and writes one PNG per scene and camera: ``<scene>_<camera>.png`` with the three
panels side by side, and front frames annotated with object letters. Host script.
"""
from __future__ import annotations

import argparse
import os

import cv2
import numpy as np


def seg_colors(seg, n):  # host
    rng = np.random.default_rng(7)
    lut = rng.integers(40, 255, (max(n, 1), 3)).astype(np.uint8)
    lut[0] = (20, 20, 20)
    return lut[np.clip(seg, 0, n - 1)]


def depth_gray(depth, far=2.0):  # host
    d = np.clip(np.asarray(depth) / far, 0, 1)
    return np.repeat((255 * (1 - d)).astype(np.uint8)[..., None], 3, -1)


def panels(rend, scene, xpos, xquat, rgba, cam):  # host
    import jax
    from envs.render import annotate, mask_centroid_yx
    rgb, depth, seg = map(np.asarray, jax.jit(lambda p, q, c: rend.render(p, q, c, cam))(xpos, xquat, rgba))
    if cam == "front" and hasattr(scene, "obj_entity"):
        ents = np.asarray(scene.obj_entity)
        yx = np.asarray(mask_centroid_yx(seg, ents))
        letters = [chr(ord("A") + i) for i in range(len(ents))]
        rgb = annotate(rgb, letters, yx[:, ::-1], valid=yx[:, 0] >= 0)
    return np.concatenate([rgb, seg_colors(seg, rend.nentity), depth_gray(depth)], 1)


def main(argv=None) -> int:  # host
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/frames")
    ap.add_argument("--scenes", nargs="*", default=["library", "demo"])
    ap.add_argument("--res", type=int, default=256)
    args = ap.parse_args(argv)
    from envs.render import RenderConfig, Renderer
    from envs.render.scenes import scene_by_name, world_poses
    os.makedirs(args.out, exist_ok=True)
    for name in args.scenes:
        scene = scene_by_name(name)
        rgba = np.asarray(scene.geom_rgba, np.float32)
        if name == "demo":
            from envs.render.demo_scene import demo_poses
            xpos, xquat, _ = demo_poses(scene)
        elif name == "library":
            xpos, xquat = (a[0] for a in world_poses(scene, 1, seed=1))
        else:   # a task: its first test episode, as reset by the environment (demo phase if any)
            import envs
            env = envs.make(name, backend="cpu")
            state = env.reset(env.episode("test", 0, 0))
            xpos, xquat, rgba = (np.asarray(a) for a in (state.phys.xpos, state.phys.xquat, state.rgba))
        rend = Renderer(scene, RenderConfig(args.res, args.res))
        for cam in rend.cameras:
            img = panels(rend, scene, xpos, xquat, rgba, cam)
            path = os.path.join(args.out, f"{name}_{cam}.png")
            cv2.imwrite(path, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
