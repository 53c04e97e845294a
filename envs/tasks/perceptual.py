"""Shared pieces of the 8 perceptual-memory tasks (Counting, Imitation).

Conventions used by every task of this group (documented once here, repeated where used):

* Left / right / forward / backward are in the **robot's frame**: the robot stands at
  x = -0.615 facing +x, so *forward* is +x (away from the base), *left* is +y. (In the front
  image, which looks back at the robot, the robot's left appears on the image's right.)
* Layouts are sampled on device with static shapes: each object draws ``CANDIDATES``
  uniform positions and keeps the first that clears every object placed before it.
* Event counters (picks, swings, arrivals, visits) count *rising edges* of a condition,
  so holding a cube above a target for many steps is one arrival.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import vocab
from envs.tasks import base

CANDIDATES = 64

# Unit vectors of the eight ``move {direction}`` words in the world xy plane (robot frame).
DIRECTION_XY = {
    "forward": (1.0, 0.0), "backward": (-1.0, 0.0), "left": (0.0, 1.0), "right": (0.0, -1.0),
    "forward-left": (1.0, 1.0), "forward-right": (1.0, -1.0),
    "backward-left": (-1.0, 1.0), "backward-right": (-1.0, -1.0),
}
DIRECTION_TABLE = np.array([DIRECTION_XY[d] for d in vocab.DIRECTIONS], np.float32)   # [8, 2]

TIMES_WORDS = ("zero times", "one time", "two times", "three times", "four times", "five times",
               "six times", "seven times", "eight times")


def colour_index(name: str) -> int:
    return vocab.COLORS.index(name)


CUBE_PALETTE = np.array([colour_index(c) for c in ("red", "green", "blue", "yellow", "orange", "pink")], np.int32)


def sample_layout(key, n: int, lo: Sequence[float], hi: Sequence[float], min_dist,
                  fixed_xy=None, fixed_clear=None, candidates: int = CANDIDATES):
    """Positions xy [n, 2] inside the box lo..hi, pairwise >= ``min_dist`` apart (scalar or
    [n]: the clearance of each new object) and clear of ``fixed_xy`` [k, 2] by ``fixed_clear``
    [k]. Falls back to the best candidate when none clears (rare; still deterministic)."""
    lo = jnp.asarray(lo, jnp.float32)
    hi = jnp.asarray(hi, jnp.float32)
    md = jnp.broadcast_to(jnp.asarray(min_dist, jnp.float32), (n,))
    placed = jnp.full((n, 2), 1e3, jnp.float32)
    if fixed_xy is None:
        fixed_xy = jnp.zeros((0, 2), jnp.float32)
        fixed_clear = jnp.zeros((0,), jnp.float32)
    fixed_xy = jnp.asarray(fixed_xy, jnp.float32)
    fixed_clear = jnp.asarray(fixed_clear, jnp.float32)
    keys = jax.random.split(key, n)
    for i in range(n):
        cand = jax.random.uniform(keys[i], (candidates, 2), minval=lo, maxval=hi)
        d_obj = jnp.linalg.norm(cand[:, None] - placed[None], axis=-1) - md[i]            # [C, n]
        d_fix = jnp.linalg.norm(cand[:, None] - fixed_xy[None], axis=-1) - fixed_clear[None]
        slack = jnp.minimum(jnp.min(d_obj, axis=1, initial=1e3), jnp.min(d_fix, axis=1, initial=1e3))
        ok = slack >= 0
        j = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(slack))
        placed = placed.at[i].set(cand[j])
    return placed


def with_z(xy, z):
    xy = jnp.asarray(xy, jnp.float32)
    return jnp.concatenate([xy, jnp.broadcast_to(jnp.asarray(z, jnp.float32), xy.shape[:-1] + (1,))], -1)


def rising(now, before):
    """Rising edge of a boolean condition."""
    return now & ~before


def any_other_picked(obs: base.Obs, mask, exclude):
    """Some object in ``mask`` other than ``exclude`` is grasped and lifted above 5 cm."""
    nobj = mask.shape[0]
    other = mask & (jnp.arange(nobj) != exclude)
    return jnp.any(other & obs.grasped & (obs.obj_pos[:, 2] > base.PICK_Z))


def holding(obs: base.Obs, obj):
    """Oracle-side "in hand": grasped, or between the (not fully open) fingers and off the
    table (bridges single-step flickers of the contact-based ``grasped``)."""
    near = jnp.linalg.norm(obs.obj_pos[obj] - obs.tcp_pos) < 0.03
    return obs.grasped[obj] | (near & (obs.grip < 0.07) & (obs.grip > 0.004) & (obs.obj_pos[obj, 2] > 0.03))


def any_pressed(obs: base.Obs):
    return jnp.any(obs.button_depth > base.PRESS_DEPTH) if obs.button_depth.shape[0] else jnp.bool_(False)


def wrap_angle(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def swept_angle(prev_xy, now_xy, centre_xy):
    """Signed angle (rad, counter-clockwise positive seen from above) swept around
    ``centre_xy`` [..., 2] by a point moving from ``prev_xy`` to ``now_xy``."""
    a = prev_xy - centre_xy
    b = now_xy - centre_xy
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = jnp.sum(a * b, -1)
    return jnp.arctan2(cross, dot)


def count_word(n: int, noun: str) -> str:  # host
    return f"{base.NUMBER_WORDS[n]} {noun}{'' if n == 1 else 's'}"


def carry_path(t, t0, p_from, p_to, height, rise, travel, fall):
    """Reference (pos[3], vel[3], active) of a lift-carry-lower motion starting at tick ``t0``:
    up ``height`` over ``rise`` ticks, across to above ``p_to`` over ``travel``, down over
    ``fall``. Used by the scene resets after a demonstration (PD wrenches, not teleports)."""
    from envs.tasks.events import smooth
    u = (jnp.asarray(t) - t0).astype(jnp.float32)
    up, dup = smooth(u / rise)
    ac, dac = smooth((u - rise) / travel)
    dn, ddn = smooth((u - rise - travel) / fall)
    z = p_from[2] + (p_to[2] - p_from[2]) * dn + height * (up - dn)
    xy = p_from[:2] + (p_to[:2] - p_from[:2]) * ac
    vz = (height * (dup / rise - ddn / fall) + (p_to[2] - p_from[2]) * ddn / fall) / base.DT
    vxy = (p_to[:2] - p_from[:2]) * dac / travel / base.DT
    active = (u >= 0) & (u < rise + travel + fall + 6)
    return jnp.concatenate([xy, z[None]]), jnp.concatenate([vxy, vz[None]]), active


def robot_home_after(obs: base.Obs, demo_t):
    """The demonstration robot is back at its home pose with nothing in hand."""
    return (demo_t > 20) & (obs.tcp_pos[2] > 0.45) & ~jnp.any(obs.grasped)



def holding_peg(obs: base.Obs, peg):
    """Oracle-side "peg in hand": grasped, or the TCP on the peg's axis segment with the
    fingers closed on it (a bar held by one end tilts and its pad contacts flicker)."""
    from envs.tasks.geometry import quat_to_mat
    c = obs.obj_pos[peg]
    a = quat_to_mat(obs.obj_quat[peg])[:, 0]
    s = jnp.clip(jnp.dot(obs.tcp_pos - c, a), -0.05, 0.05)
    on_axis = jnp.linalg.norm(obs.tcp_pos - (c + a * s)) < 0.02
    return obs.grasped[peg] | (on_axis & (obs.grip > 0.004) & (obs.grip < 0.07) & (c[2] > 0.02))


def pd_wrench_principal(scene, obs: base.Obs, on, ref_pos, ref_vel, ref_yaw, tau=0.1, tau_r=0.2):
    """``events.pd_wrench`` with the attitude gains per principal axis of each body.

    ``events.pd_wrench`` scales the torque by the largest principal inertia; for a thin bar
    (the peg: 12x smaller inertia about its long axis) the held torque over a 50 ms control
    step then over-corrects about that axis and spins the bar up until the world diverges.
    Here torque = R diag(I) R^T (rot / tau_r^2 - 1.6 w / tau_r) in the principal frame R.

    ``obs.obj_vel[:, 3:]`` is the free joint's angular velocity, which MuJoCo (and MJX) give in
    the body's *local* frame; it is rotated to the world frame before it damps the world
    attitude error (used as a world vector it damps the wrong axes once the body has turned,
    and a peg lying rolled over was spun up to 500 rad/s in free flight)."""
    from envs.tasks.events import GRAVITY, body_mass_inertia
    from envs.tasks.geometry import quat_mul, yaw_quat
    m = scene.mj_model
    mass, _ = body_mass_inertia(scene)
    inertia = jnp.asarray(np.array(m.body_inertia[scene.obj_body], np.float32))      # [nobj, 3]
    iquat = jnp.asarray(np.array(m.body_iquat[scene.obj_body], np.float32))
    free = jnp.asarray(scene.obj_qpos_adr >= 0)
    mm = jnp.asarray(mass)[:, None]
    force = mm * ((ref_pos - obs.obj_pos) / tau ** 2 + 1.6 * (ref_vel - obs.obj_vel[:, :3]) / tau)
    force = jnp.clip(force + mm * jnp.array([0.0, 0.0, GRAVITY]), -20.0, 20.0)
    q_err = quat_mul(yaw_quat(ref_yaw), obs.obj_quat * jnp.array([1.0, -1.0, -1.0, -1.0]))
    rot = 2.0 * q_err[:, 1:] * jnp.sign(q_err[:, :1] + 1e-9)
    from envs.tasks.geometry import quat_to_mat
    w_world = jnp.einsum("nij,nj->ni", quat_to_mat(obs.obj_quat), obs.obj_vel[:, 3:])
    want = rot / tau_r ** 2 - 1.6 * w_world / tau_r
    R = quat_to_mat(quat_mul(obs.obj_quat, iquat))                                    # [nobj, 3, 3]
    local = jnp.einsum("nji,nj->ni", R, want) * inertia
    torque = jnp.einsum("nij,nj->ni", R, local)
    return jnp.where((on & free)[:, None], jnp.concatenate([force, torque], -1), 0.0)
