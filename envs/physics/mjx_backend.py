"""``mjx`` backend: MJX ``impl="jax"``; batch with ``jax.vmap`` and ``jax.jit`` at the edge (GPU)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs.physics.state import finger_contact_jnp, geom_tables
from envs.scene import Scene


class MjxBackend:
    """``advance`` for the ``mjx`` backend (single world; vmap/jit outside)."""
    name = "mjx"

    def __init__(self, scene: Scene):
        self.scene = scene
        self.model = mjx.put_model(scene.mj_model, impl="jax")
        self._template = mjx.make_data(self.model)
        self.geom_obj, self.geom_side = geom_tables(scene)

    def advance(self, nsub, qpos, qvel, warm, ctrl, xfrc, mocap_pos, mocap_quat, time, skip):
        m = self.model
        f = jnp.float32
        d = self._template.replace(
            qpos=jnp.asarray(qpos, f), qvel=jnp.asarray(qvel, f), qacc_warmstart=jnp.asarray(warm, f),
            ctrl=jnp.asarray(ctrl, f), xfrc_applied=jnp.asarray(xfrc, f),
            mocap_pos=jnp.asarray(mocap_pos, f), mocap_quat=jnp.asarray(mocap_quat, f),
            time=jnp.asarray(time, f))
        if nsub:
            stepped = jax.lax.fori_loop(0, nsub, lambda _, dd: mjx.step(m, dd), d)
            keep = lambda a, b: jnp.where(skip, a, b)  # noqa: E731  (frozen diverged world)
            d = d.replace(qpos=keep(d.qpos, stepped.qpos), qvel=keep(d.qvel, stepped.qvel),
                          qacc_warmstart=keep(d.qacc_warmstart, stepped.qacc_warmstart),
                          time=keep(d.time, stepped.time))
        d = mjx.kinematics(m, d)
        d = mjx.collision(m, d)
        c = d._impl.contact
        contact = finger_contact_jnp(self.geom_obj, self.geom_side, self.scene.nobj, c.geom, c.dist)
        return (d.qpos, d.qvel, d.qacc_warmstart, d.time, d.xpos, d.xquat, contact, jnp.zeros((), bool))
