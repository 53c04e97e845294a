"""Scene: the Franka MJCF (gripper / stick tool), table, cameras and the object library.

``build_scene(SceneSpec(cube=6, button=1)) -> Scene``; see docs/ARCHITECTURE.md.
"""
from envs.scene.builder import (CONTROL_DT, TIMESTEP, Scene, SceneSpec, build_scene,  # noqa: F401
                                scene_xml)
from envs.scene.layout import default_ctrl, default_state, place_objects  # noqa: F401
from envs.scene.objects import FREE_KINDS, KINDS  # noqa: F401
