"""What a camera tracker is given: the rendered front frame and an identity-free instance mask.

The pixel tracker (:mod:`.pixel_tracker`) sees what SAM3 plus the paper's LLM occlusion query
provide, and nothing of the simulator's state:

- ``rgb`` uint8[H, W, 3]: the front camera's frame (``envs.render.Renderer`` at the tracker's
  resolution, which may be below the policy's 256 x 256);
- ``inst`` int32[H, W]: instance labels, -1 where there is no instance (the table, the
  background). Each visible object is one instance, and so is the robot (its links merged, as a
  "robot arm" prompt gives one mask). Every frame the labels are relabelled by a fresh random
  permutation, so a label says which pixels belong together in this frame and nothing else: no
  object slot, no identity across frames;
- ``robot`` bool[M]: per label, "robot or not robot" (the recovery gate's question).

Single world, pure, jittable; ``vmap`` over episodes at the call site. The per-frame key comes
from the episode's key and the frame's tick (:func:`frame_key`), so relabelling never depends on
the batch.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class CameraFrame:
    """One frame as the tracker gets it (see the module docstring)."""
    rgb: jax.Array          # uint8[H, W, 3]
    inst: jax.Array         # int32[H, W], -1 = no instance
    robot: jax.Array        # bool[M]


def frame_key(key, t):
    """The relabelling key of the frame at tick ``t`` of an episode with key ``key``."""
    return jax.random.fold_in(jax.random.fold_in(key, 0x5E6), t)


@dataclasses.dataclass
class Perception:
    """# host: static tables turning a render into a :class:`CameraFrame`.

    ``group[e]`` is the instance of segmentation entity ``e`` before relabelling: -1 for the
    background/table, 0 for every robot entity, 1 + i for object slot i. ``n_labels`` = M =
    1 + nobj (labels of objects out of view have no pixels)."""
    renderer: object
    group: np.ndarray
    camera: str = "front"

    @classmethod
    def from_scene(cls, scene, res: int = 256, renderer=None, camera: str = "front", tile: int = 16,
                   shadows: bool = True) -> "Perception":
        """``res``: the tracker's frame size (square); ``renderer``: one to reuse when it already
        renders at that size (the env's, at 256) with ``shadows``; else one is built with ``tile``
        (16: the same pictures as the renderer's default 8, at half the CPU time per frame at 128 x
        128). ``shadows=False`` draws no shadow rays (a third of the CPU time per frame at 128)."""
        from envs.render import RenderConfig, Renderer
        if renderer is None or (renderer.width, renderer.height) != (res, res) or renderer.shadows != shadows:
            renderer = Renderer(scene, RenderConfig(width=res, height=res, tile=tile, shadows=shadows))
        n = int(np.max(scene.geom_entity)) + 1
        n = max(n, len(scene.entity_names))
        group = np.full(n, -1, np.int32)
        group[np.asarray(scene.robot_entities)] = 0
        group[np.asarray(scene.obj_entity)] = 1 + np.arange(len(scene.obj_entity))
        return cls(renderer, group, camera)

    @property
    def n_labels(self) -> int:
        return int(self.group.max()) + 1

    @property
    def size(self):
        """(H, W) of the frames."""
        return self.renderer.height, self.renderer.width

    def from_seg(self, rgb, seg, key) -> CameraFrame:
        """Device: the frame of a render already made (``seg``: entity ids at the same size)."""
        M = self.n_labels
        perm = jax.random.permutation(key, M).astype(jnp.int32)
        g = jnp.asarray(self.group)[jnp.clip(seg, 0, self.group.shape[0] - 1)]
        inst = jnp.where(g >= 0, perm[jnp.maximum(g, 0)], -1).astype(jnp.int32)
        robot = jnp.zeros(M, bool).at[perm[0]].set(True)
        return CameraFrame(rgb=jnp.asarray(rgb, jnp.uint8), inst=inst, robot=robot)

    def frame(self, xpos, xquat, geom_rgba, key) -> CameraFrame:
        """Device: render one world's camera frame and relabel its instances (single world)."""
        rgb, _, seg = self.renderer.render(xpos, xquat, geom_rgba, self.camera)
        return self.from_seg(rgb, seg, key)


def kinematic_poses(scene, obj_pos, obj_quat, active):
    """# host: body poses (xpos f32[T, nbody, 3], xquat f32[T, nbody, 4]) of a scene with its objects
    placed frame by frame (obj_pos [T, nobj, 3], obj_quat [T, nobj, 4], active bool[nobj]) and the arm
    at home, from C MuJoCo's forward kinematics: scripted clips for the renderer (tests, benchmarks)
    without stepping the physics."""
    import mujoco

    from envs.scene.layout import default_state, place_objects
    m = scene.mj_model
    d = mujoco.MjData(m)
    q0, mp0, mq0 = (np.asarray(x) for x in default_state(scene))
    xp, xq = [], []
    for pos, quat in zip(np.asarray(obj_pos, np.float32), np.asarray(obj_quat, np.float32)):
        qpos, mp, mq = place_objects(scene, q0, mp0, mq0, pos, quat, np.asarray(active, bool))
        d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = np.asarray(qpos), np.asarray(mp), np.asarray(mq)
        mujoco.mj_kinematics(m, d)
        xp.append(d.xpos.astype(np.float32).copy())
        xq.append(d.xquat.astype(np.float32).copy())
    return np.stack(xp), np.stack(xq)
