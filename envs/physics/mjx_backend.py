"""``mjx`` backend: MJX ``impl="jax"``; batch with ``jax.vmap`` and ``jax.jit`` at the edge (GPU).

One deliberate deviation from ``mjx.step``: the implicitfast velocity derivative. C MuJoCo
(``mjd_actuator_vel``) and MuJoCo Warp drop the kv term of an actuator whose force is clamped
by ``forcerange`` (its force no longer depends on velocity); MJX-JAX 3.17 keeps it, which
over-damps every saturated joint (the Panda's kp saturates at ~20 mrad of error), so a
saturated arm moved at half the speed of the cpu backend. ``_step`` is ``mjx.forward``
followed by MJX's own implicit integration with C's derivative.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import forward as mjx_forward
from mujoco.mjx._src import support as mjx_support

from envs.physics.state import finger_contact_jnp, geom_tables
from envs.scene import Scene


def _qderiv(m, d):
    """d qfrc / d qvel as in C ``mjd_smooth_vel`` for affine actuators (clamped ones skipped)."""
    bias_vel = m.actuator_biasprm[:, 2] * (m.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)
    gain_vel = m.actuator_gainprm[:, 2] * (m.actuator_gaintype == mujoco.mjtGain.mjGAIN_AFFINE)
    vel = bias_vel + gain_vel * d.ctrl
    force = d.actuator_force
    clamped = jnp.asarray(m.actuator_forcelimited) & (
        (force <= m.actuator_forcerange[:, 0]) | (force >= m.actuator_forcerange[:, 1]))
    vel = jnp.where(clamped, 0.0, vel)
    moment = d._impl.actuator_moment
    qderiv = moment.T @ (moment * vel[:, None]) - jnp.diag(m.dof_damping)
    if m.ntendon:
        ten_j = d._impl.ten_J
        qderiv -= ten_j.T @ (m.tendon_damping[:, None] * ten_j)
    return qderiv


def _step(m, d):
    """``mjx.step`` for implicitfast with C MuJoCo's actuator-derivative rule."""
    d = mjx.forward(m, d)
    qm = mjx_support.full_m(m, d) if mjx_support.is_sparse(m) else d._impl.M
    qh, _ = jax.scipy.linalg.cho_factor(qm - m.opt.timestep * _qderiv(m, d))
    qacc = jax.scipy.linalg.cho_solve((qh, False), d.qfrc_smooth + d.qfrc_constraint)
    return mjx_forward._advance(m, d, d.act_dot, qacc)


class MjxBackend:
    """``advance`` for the ``mjx`` backend (single world; vmap/jit outside)."""
    name = "mjx"

    def __init__(self, scene: Scene):
        self.scene = scene
        mm = scene.mj_model
        if mm.opt.integrator != mujoco.mjtIntegrator.mjINT_IMPLICITFAST or np.any(
                mm.actuator_dyntype != mujoco.mjtDyn.mjDYN_NONE) or np.any(mm.dof_dampingpoly):
            raise ValueError("scene: the mjx backend's step assumes implicitfast, actuators without "
                             "dynamics and linear damping")
        self.model = mjx.put_model(mm, impl="jax")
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
            stepped = jax.lax.fori_loop(0, nsub, lambda _, dd: _step(m, dd), d)
            keep = lambda a, b: jnp.where(skip, a, b)  # noqa: E731  (frozen diverged world)
            d = stepped.replace(qpos=keep(d.qpos, stepped.qpos), qvel=keep(d.qvel, stepped.qvel),
                                qacc_warmstart=keep(d.qacc_warmstart, stepped.qacc_warmstart),
                                time=keep(d.time, stepped.time))
            d = mjx.kinematics(m, d)  # contacts stay those of the last substep (as in C)
        else:
            d = mjx.collision(m, mjx.kinematics(m, d))
        c = d._impl.contact
        contact = finger_contact_jnp(self.geom_obj, self.geom_side, self.scene.nobj, c.geom, c.dist)
        return (d.qpos, d.qvel, d.qacc_warmstart, d.time, d.xpos, d.xquat, contact, jnp.zeros((), bool))


def active_contacts(scene: Scene, qpos, mocap_pos, mocap_quat):
    """Active contacts (dist < includemargin) of one world as MJX emits them: ``(kept, every)``.

    ``kept`` counts the rows of the scene's own model (with its ``max_contact_points`` cap, if
    any); ``every`` those of the same model without the cap. ``every - kept`` active contacts
    were dropped by the cap; 0 means the cap cost nothing at this state. Diagnostic for benches
    and tests (two collision passes), not for the stepping loop.
    """
    m_cap = mjx.put_model(scene.mj_model, impl="jax")
    mm = scene.mj_model.__copy__()
    nid = mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_NUMERIC, "max_contact_points")
    if nid >= 0:
        mm.numeric_data[mm.numeric_adr[nid]] = -1
    m_all = mjx.put_model(mm, impl="jax")
    f = jnp.float32

    def count(m):
        d = mjx.make_data(m).replace(qpos=jnp.asarray(qpos, f), mocap_pos=jnp.asarray(mocap_pos, f),
                                     mocap_quat=jnp.asarray(mocap_quat, f))
        c = mjx.collision(m, mjx.kinematics(m, d))._impl.contact
        return jnp.sum(c.dist < c.includemargin)
    return count(m_cap), count(m_all)

