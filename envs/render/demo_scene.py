"""A small self-contained MJCF with every primitive the ray caster supports.

Used by the renderer's tests and as the benchmark's fallback scene when ``envs.scene`` is not
available. It mimics the task scenes' layout (table top at z = 0, the RoboMME front camera, a
jointed "arm" from the robot base with a wrist camera on its hand, a container hiding a cube) but
is not the Franka scene; real scenes come from ``envs.scene.build_scene``.
"""
from __future__ import annotations

import dataclasses
from typing import Tuple

import mujoco
import numpy as np

DEMO_XML = """
<mujoco model="render_demo">
  <visual><global offwidth="512" offheight="512"/><map znear="0.01" zfar="50"/></visual>
  <statistic extent="1" center="0 0 0"/>
  <worldbody>
    <light directional="true" dir="-0.3 -0.2 -1" pos="0 0 2"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.4 0.4 0.42 1"/>
    <geom name="table" type="box" pos="0 0 -0.025" size="0.6 0.8 0.025" rgba="0.62 0.52 0.42 1"/>
    <camera name="front" pos="0.3 0 0.4" xyaxes="0 1 0 -0.894427 0 0.447214" fovy="90"/>
    <body name="link0" pos="-0.615 0 0">
      <geom name="base" type="cylinder" size="0.07 0.05" pos="0 0 0.05" rgba="0.9 0.9 0.92 1"/>
      <joint name="j0" type="hinge" axis="0 0 1"/>
      <body name="link1" pos="0 0 0.1">
        <joint name="j1" type="hinge" axis="0 1 0"/>
        <geom name="upper" type="capsule" fromto="0 0 0 0.3 0 0.3" size="0.045" rgba="0.92 0.92 0.95 1"/>
        <body name="link2" pos="0.3 0 0.3">
          <joint name="j2" type="hinge" axis="0 1 0"/>
          <geom name="fore" type="capsule" fromto="0 0 0 0.3 0 -0.05" size="0.04" rgba="0.92 0.92 0.95 1"/>
          <body name="hand" pos="0.32 0 -0.08">
            <joint name="j3" type="hinge" axis="0 0 1"/>
            <geom name="palm" type="box" size="0.03 0.08 0.02" rgba="0.2 0.2 0.22 1"/>
            <geom name="finger_l" type="box" pos="0 0.05 -0.045" size="0.01 0.01 0.025" rgba="0.3 0.3 0.3 1"/>
            <geom name="finger_r" type="box" pos="0 -0.05 -0.045" size="0.01 0.01 0.025" rgba="0.3 0.3 0.3 1"/>
            <camera name="wrist" pos="0.05 0 0.0" xyaxes="0 -1 0 1 0 0" fovy="75"/>
          </body>
        </body>
      </body>
    </body>
    <body name="cube_red" pos="0.0 0.12 0.02"><freejoint/>
      <geom type="box" size="0.02 0.02 0.02" rgba="0.85 0.1 0.1 1"/></body>
    <body name="cube_green" pos="-0.12 -0.16 0.02" euler="0 0 30"><freejoint/>
      <geom type="box" size="0.02 0.02 0.02" rgba="0.1 0.75 0.2 1"/></body>
    <body name="ball" pos="0.1 -0.05 0.03"><freejoint/>
      <geom type="sphere" size="0.03" rgba="0.95 0.8 0.1 1"/></body>
    <body name="target" pos="-0.05 0.02 0.002">
      <geom type="cylinder" size="0.05 0.002" rgba="0.6 0.2 0.8 1"/></body>
    <body name="button" pos="0.15 -0.22 0.0">
      <geom type="cylinder" size="0.04 0.01" pos="0 0 0.01" rgba="0.3 0.3 0.3 1"/>
      <geom type="cylinder" size="0.025 0.008" pos="0 0 0.028" rgba="0.9 0.1 0.1 1"/></body>
    <body name="peg" pos="0.14 0.22 0.02" euler="0 90 20"><freejoint/>
      <geom type="capsule" size="0.018 0.06" rgba="0.2 0.5 0.9 1"/></body>
    <body name="egg" pos="-0.22 0.22 0.03" euler="0 0 40"><freejoint/>
      <geom type="ellipsoid" size="0.045 0.028 0.03" rgba="0.95 0.55 0.2 1"/></body>
    <body name="container" pos="-0.2 -0.02 0.0">
      <geom type="box" pos="0 0 0.078" size="0.04 0.04 0.004" rgba="0.55 0.4 0.25 1"/>
      <geom type="box" pos="0.038 0 0.038" size="0.002 0.04 0.038" rgba="0.55 0.4 0.25 1"/>
      <geom type="box" pos="-0.038 0 0.038" size="0.002 0.04 0.038" rgba="0.55 0.4 0.25 1"/>
      <geom type="box" pos="0 0.038 0.038" size="0.04 0.002 0.038" rgba="0.55 0.4 0.25 1"/>
      <geom type="box" pos="0 -0.038 0.038" size="0.04 0.002 0.038" rgba="0.55 0.4 0.25 1"/></body>
    <body name="cube_hidden" pos="-0.2 -0.02 0.02"><freejoint/>
      <geom type="box" size="0.02 0.02 0.02" rgba="0.1 0.3 0.9 1"/></body>
    <body name="patch" pos="0.0 0.12 0.0405">
      <geom name="highlight" type="box" size="0.012 0.012 0.0005" rgba="1 1 1 0"/></body>
  </worldbody>
</mujoco>
"""

ARM_BODIES = ("link0", "link1", "link2", "hand")
OBJECT_BODIES = ("cube_red", "cube_green", "ball", "target", "button", "peg", "egg", "container",
                 "cube_hidden", "patch")


@dataclasses.dataclass(frozen=True)
class DemoScene:
    """Scene-like holder with the fields the renderer reads (same meaning as ``envs.scene.Scene``)."""
    mj_model: mujoco.MjModel
    geom_entity: np.ndarray
    entity_names: Tuple[str, ...]
    geom_rgba: np.ndarray
    obj_entity: np.ndarray


def demo_scene() -> DemoScene:
    m = mujoco.MjModel.from_xml_string(DEMO_XML)
    names = ("background",) + ARM_BODIES + OBJECT_BODIES
    ent = np.zeros(m.ngeom, np.int32)
    for g in range(m.ngeom):
        body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g]))
        ent[g] = names.index(body) if body in names else 0
    obj_entity = np.array([names.index(b) for b in OBJECT_BODIES], np.int32)
    return DemoScene(m, ent, names, m.geom_rgba.copy(), obj_entity)


def demo_poses(scene: DemoScene, qpos=None):
    """Body poses (xpos, xquat) after C MuJoCo forward kinematics at ``qpos`` (default: model's)."""
    d = mujoco.MjData(scene.mj_model)
    if qpos is not None:
        d.qpos[:] = qpos
    mujoco.mj_forward(scene.mj_model, d)
    return d.xpos.astype(np.float32).copy(), d.xquat.astype(np.float32).copy(), d
