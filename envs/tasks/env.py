"""``Env``: one task on one physics backend; the jittable single-episode step the harness scans.

    env = envs.make("VideoUnmask", backend="cpu")
    ep = env.episode("test", seed=0, index=3)          # Episode pytree (jit/vmap over index)
    s = env.reset(ep)                                  # EnvState (demo phase if the task has one)
    s, rec = env.demo(ep, s, executor)                 # the demonstration (Video* tasks), executor the robot
    s = env.step(ep, s, action)                        # action f32[8]: 7 joint targets + gripper
    sub, objs = env.oracle(ep, s)                      # ground-truth next subgoal, <y, x> filled

``step``: task live events (wrenches / mocap targets / colours from the last observation)
-> one 20 Hz physics step -> observation -> checks (status latched once decided).
Every function is single-episode and pure; batch with ``jax.vmap`` at the call site.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import controller
from envs.tasks import base
from envs.tasks.base import Episode, Obs, TaskState


@struct.dataclass
class EnvState:
    phys: object          # envs.physics.PhysicsState
    task: TaskState
    obs: Obs
    rgba: jax.Array       # f32[ngeom, 4] colours to render this step (highlights included)


# Height of each kind's visual centre above its origin (oracle pixels = projected centre).
_VIS_Z = {"cube": 0.0, "container": 0.045, "button": 0.02, "target": 0.0, "bin": 0.01, "peg": 0.0,
          "box_hole": 0.03, "stick": 0.06}


class Env:
    def __init__(self, task, backend: str = "auto", **physics_opts):
        from envs.physics import make_physics
        from envs.render import Renderer
        self.task = task
        self.scene = scene = task.scene
        self.physics = make_physics(scene, backend, **physics_opts)
        self.renderer = Renderer(scene)
        m = scene.mj_model
        self.geom_obj = np.full(m.ngeom, -1, np.int32)
        for i, g in enumerate(scene.obj_geoms):
            self.geom_obj[g] = i
        self.entity_obj = np.full(len(scene.entity_names) + 1, -1, np.int32)
        self.entity_obj[scene.obj_entity] = np.arange(scene.nobj)
        self.vis_z = np.array([_VIS_Z[k] for k in scene.obj_kind], np.float32)
        self._free = np.nonzero(scene.obj_qpos_adr >= 0)[0]
        self._fixed = np.nonzero(scene.obj_qpos_adr < 0)[0]
        self._episodes_fns = {}       # split -> jitted batch sampler (see ``episodes``)

    @property
    def name(self):
        return self.task.name

    # ---- episodes
    def episode(self, split: str, seed: int, index) -> Episode:
        return self.task.episode(split, seed, index)

    def episodes(self, split: str, seed: int, indices) -> Episode:
        """Batch of episodes (vmapped over ``indices``), in one jitted program per split (seed and
        indices traced; op by op, a task's sampler compiled ~270 small programs, ~10 s on a CPU)."""
        fn = self._episodes_fns.get(split)
        if fn is None:
            # default XLA options (not the harness's CPU jit_options): the same floats as ``episode`` op by op
            fn = self._episodes_fns[split] = jax.jit(jax.vmap(lambda s, i: self.task.episode(split, s, i)))
        idx = jnp.asarray(indices, jnp.int32)
        return fn(jnp.full(idx.shape, seed, jnp.int32), idx)

    # ---- state
    def reset(self, ep: Episode, demo: bool | None = None) -> EnvState:
        """Initial state of ``ep``; in the demonstration phase when the task has one."""
        from envs.scene.layout import default_state, place_objects
        scene = self.scene
        q0, mp0, mq0 = default_state(scene)
        qpos, mp, mq = place_objects(scene, q0, mp0, mq0, ep.obj_pos, ep.obj_quat, ep.obj_active)
        phys = self.physics.reset(qpos, mp, mq)
        in_demo = self.task.has_demo if demo is None else demo
        ts = self.task.init_state(ep, in_demo)
        return EnvState(phys=phys, task=ts, obs=self.observe(phys, ts), rgba=ep.geom_rgba)

    def end_demo(self, ep: Episode, s: EnvState) -> EnvState:
        """Leave the demonstration phase: the rollout clock and the checks start now."""
        ts = s.task.replace(in_demo=jnp.bool_(False), t=jnp.int32(0), stage=jnp.int32(0),
                            status=jnp.int32(0), reason=jnp.int32(0))
        ts = ts.replace(m=self.task.after_demo(ep, ts, s.obs) if hasattr(self.task, "after_demo") else ts.m)
        return s.replace(task=ts, obs=self.observe(s.phys, ts))

    def observe(self, phys, ts: TaskState) -> Obs:
        scene = self.scene
        nobj = scene.nobj
        vel = jnp.zeros((nobj, 6), jnp.float32)
        if len(self._free):
            adr = scene.obj_dof_adr[self._free][:, None] + np.arange(6)
            vel = vel.at[self._free].set(phys.qvel[adr])
        grasped = base.grasped(phys.finger_contact, phys.gripper) if scene.has_gripper else \
            jnp.zeros((nobj,), bool)
        return Obs(q=phys.qpos[scene.arm_qpos_adr], grip=phys.gripper, tcp_pos=phys.tcp_pos,
                   tcp_quat=phys.tcp_quat, obj_pos=phys.xpos[scene.obj_body], obj_quat=phys.xquat[scene.obj_body],
                   obj_vel=vel, grasped=grasped, button_depth=phys.button_depth, t=ts.t, stage=ts.stage,
                   status=ts.status, reason=ts.reason)

    def step(self, ep: Episode, s: EnvState, action) -> EnvState:
        """One control step with ``action`` = [q1..q7, g] (RoboMME joint action space)."""
        scene = self.scene
        live = self.task.events(ep, s.task, s.obs)
        xfrc = jnp.zeros((scene.mj_model.nbody, 6), jnp.float32).at[scene.obj_body].add(live.wrench)
        phys = s.phys
        if len(self._fixed):
            mp = phys.mocap_pos.at[scene.obj_mocap_id[self._fixed]].set(live.mocap_pos[self._fixed])
            phys = phys.replace(mocap_pos=mp)
        ctrl = controller.joint_action_to_ctrl(scene, action)
        phys = self.physics.step(phys, ctrl, xfrc)
        ts = s.task
        ts = ts.replace(t=ts.t + jnp.where(ts.in_demo, 0, 1).astype(jnp.int32),
                        demo_t=ts.demo_t + ts.in_demo.astype(jnp.int32))
        obs = self.observe(phys, ts)
        ts = self.task.check(ep, ts, obs, phys.diverged)
        obs = obs.replace(stage=ts.stage, status=ts.status, reason=ts.reason)
        return EnvState(phys=phys, task=ts, obs=obs, rgba=live.rgba)

    # ---- oracle
    def pixel_of(self, s: EnvState, obj):
        """Front-image ``(y, x)`` of object slot ``obj`` (projected visual centre)."""
        p = s.obs.obj_pos[obj] + jnp.array([0.0, 0.0, 1.0]) * jnp.asarray(self.vis_z)[obj][..., None]
        xy = self.renderer.project(p, "front", s.phys.xpos, s.phys.xquat)
        return jnp.stack([xy[..., 1], xy[..., 0]], -1)

    def oracle(self, ep: Episode, s: EnvState):
        """Ground-truth next subgoal: (SubgoalArray with ``<y, x>`` filled and obj = -1, i.e. what
        a planner hands the executor; int32[2] object slots it refers to)."""
        return self._grounded(s, self.task.oracle(ep, s.task, s.obs))

    def expert(self, ep: Episode, s: EnvState):
        """The subgoal the executor's privileged expert runs now (``Task.expert``), as ``oracle``."""
        return self._grounded(s, self.task.expert(ep, s.task, s.obs))

    def _grounded(self, s: EnvState, sub):
        objs = sub.obj
        yx = self.pixel_of(s, jnp.maximum(objs, 0))
        yx = jnp.where((objs >= 0)[:, None], yx, 0.0)
        return sub.replace(yx=yx, obj=jnp.full((2,), -1, jnp.int32)), objs

    # ---- demonstration
    def demo(self, ep: Episode, s: EnvState, executor, frames: bool = False, steps: int | None = None):
        from envs.tasks.demo import run_demo
        return run_demo(self, ep, s, executor, frames, steps)
