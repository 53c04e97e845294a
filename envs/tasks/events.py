"""Live-event building blocks: PD wrenches on free bodies and smooth scripted paths.

Live events (reveals, swaps, moving cubes) move objects physically: a wrench through
``xfrc_applied`` makes the body track a reference path, with gravity compensation and
attitude hold. The gains are mass-scaled (``kp = m / tau^2``, ``kd = 1.6 m / tau``,
``tau = 0.1 s``) so the zero-order hold over one 50 ms control step stays stable for a 64 g
cube and a 150 g container alike; contacts (a container pushing the cube it covers, the
table) act on the bodies as usual. Nothing is teleported.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs.tasks.geometry import quat_mul, yaw_quat

GRAVITY = 9.81
TAU = 0.1


def body_mass_inertia(scene):
    m = scene.mj_model
    mass = np.array(m.body_mass[scene.obj_body], np.float32)
    inertia = np.array(m.body_inertia[scene.obj_body].max(-1), np.float32)
    return mass, inertia


def pd_wrench(scene, obs, on, ref_pos, ref_vel, ref_yaw, tau=TAU):
    """[nobj, 6] world wrench making each object with ``on[i]`` track (ref_pos, ref_vel),
    upright at yaw ``ref_yaw``; zero for the others (and for fixed objects)."""
    mass, inertia = body_mass_inertia(scene)
    free = jnp.asarray(scene.obj_qpos_adr >= 0)
    m = jnp.asarray(mass)[:, None]
    e = ref_pos - obs.obj_pos
    ev = ref_vel - obs.obj_vel[:, :3]
    force = m * (e / tau ** 2 + 1.6 * ev / tau) + m * jnp.array([0.0, 0.0, GRAVITY])
    force = jnp.clip(force, -m * (GRAVITY + 40.0), m * (GRAVITY + 40.0))   # bounded if blocked
    q_ref = yaw_quat(ref_yaw)
    q_conj = obs.obj_quat * jnp.array([1.0, -1.0, -1.0, -1.0])
    q_err = quat_mul(q_ref, q_conj)
    rot = 2.0 * q_err[:, 1:] * jnp.sign(q_err[:, :1] + 1e-9)
    w = obs.obj_vel[:, 3:]
    inert = jnp.asarray(inertia)[:, None]
    tau_r = 0.2
    torque = inert * (rot / tau_r ** 2 - 1.6 * w / tau_r)
    wrench = jnp.concatenate([force, torque], -1)
    return jnp.where((on & free)[:, None], wrench, 0.0)


def smooth(s):
    """Smoothstep on [0, 1] and its derivative (per unit of s)."""
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * (3 - 2 * s), 6 * s * (1 - s)


def lift_profile(t, t0, rise, hold, fall, height):
    """Height offset and vertical speed of a lift-hold-lower motion starting at tick ``t0``:
    up over ``rise`` ticks, held ``hold`` ticks, down over ``fall`` ticks. Returns
    (dz, vz, active) with active True while the motion runs (plus 4 settling ticks)."""
    dt = 0.05
    u = (t - t0).astype(jnp.float32)
    up, dup = smooth(u / rise)
    down, ddown = smooth((u - rise - hold) / fall)
    dz = height * (up - down)
    vz = height * (dup / rise - ddown / fall) / dt
    active = (u >= 0) & (u < rise + hold + fall + 4)
    return dz, vz, active


def swap_paths(t, t0, dur, a, b, bulge, lift=0.0):
    """Positions and velocities of two objects exchanging places a <-> b over ``dur`` ticks.

    Both move on mirrored curves bowing ``bulge`` metres to opposite sides of the a-b line
    (so they pass each other), raised by ``lift`` metres during the motion. Returns
    (pa, va, pb, vb, active)."""
    dt = 0.05
    u = (t - t0).astype(jnp.float32)
    s, ds = smooth(u / dur)
    d = b - a
    n = jnp.stack([-d[1], d[0], 0.0 * d[2]]) / (jnp.linalg.norm(d[:2]) + 1e-9)
    bow = jnp.sin(jnp.pi * s)
    dbow = jnp.pi * jnp.cos(jnp.pi * s) * ds
    lz, dlz = smooth(jnp.minimum(u, dur - u) / 4.0)
    up = jnp.array([0.0, 0.0, 1.0]) * lift
    pa = a + d * s + n * bulge * bow + up * lz
    pb = b - d * s - n * bulge * bow + up * lz
    va = (d * ds + n * bulge * dbow) / dur / dt + up * dlz * jnp.sign(dur / 2 - u) / 4.0 / dt
    vb = (-d * ds - n * bulge * dbow) / dur / dt + up * dlz * jnp.sign(dur / 2 - u) / 4.0 / dt
    active = (u >= 0) & (u < dur + 4)
    return pa, va, pb, vb, active
