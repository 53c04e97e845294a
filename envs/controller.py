"""Cartesian control of the Panda in JAX: forward kinematics, DLS IK, both action spaces.

FK reads the static tables of the compiled MjModel (body_pos / body_quat of the chain
link0..link7, hand; joint axes; the tcp offset), so it matches the simulator exactly.
All functions are single-world and jittable; vmap over worlds at the edge.

Action spaces (RoboMME):
* joint: ``[q1..q7, g]`` absolute joint targets + gripper ``g`` in [-1 close, 1 open].
* ee: ``[x, y, z, roll, pitch, yaw, g]`` tool-centre pose in the world frame, rpy extrinsic
  x-y-z (R = Rz(yaw) Ry(pitch) Rx(roll)); the home pose points down with rpy (pi, 0, pi/2).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.scene import Scene, franka

IK_DAMPING = 0.05      # DLS lambda (m / rad)
IK_ITERS = 30
IK_MAX_STEP = 0.2      # rad per iteration (joint-space step clamp)
IK_NULLSPACE = 0.05    # pull towards home in the Jacobian null space
LIMIT_MARGIN = 1e-3    # rad inside the joint limits


def _qmul(a, b):
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _qrot(q, v):
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + q[..., :1] * t + jnp.cross(u, t)


def _qconj(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_from_rpy(rpy):
    """(w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy[..., 0] / 2, rpy[..., 1] / 2, rpy[..., 2] / 2
    qx = jnp.stack([jnp.cos(r), jnp.sin(r), 0 * r, 0 * r], -1)
    qy = jnp.stack([jnp.cos(p), 0 * p, jnp.sin(p), 0 * p], -1)
    qz = jnp.stack([jnp.cos(y), 0 * y, 0 * y, jnp.sin(y)], -1)
    return _qmul(qz, _qmul(qy, qx))


def rpy_from_quat(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw], -1)


def quat_error(q_target, q):
    """Rotation vector (world frame) taking ``q`` to ``q_target``."""
    e = _qmul(q_target, _qconj(q))
    e = jnp.where(e[..., :1] < 0, -e, e)
    s = jnp.linalg.norm(e[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, e[..., :1])
    return jnp.where(s > 1e-9, e[..., 1:] * angle / jnp.maximum(s, 1e-12), 2.0 * e[..., 1:])


def _quat_to_mat(q):
    w, x, y, z = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]], np.float32)


def quat_to_mat(q):
    """jnp (w, x, y, z) -> rotation matrix [3, 3]."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])])


def rot_error(r_target, r):
    """Small-angle-safe rotation error vector (world frame): 0.5 * sum_i r_i x rt_i.

    Equals sin(angle) * axis; good as a DLS error direction (exact angles: ``quat_error``).
    """
    return 0.5 * jnp.sum(jnp.cross(r.T, r_target.T), axis=0)


def _chain(scene: Scene):
    """Static tables of the arm chain read from the MjModel (numpy, computed at trace time).

    Joint i rotates about ``axis_i`` through its body origin: R_joint = C + cos q A + sin q B
    with A = I - a a^T, B = [a]_x, C = a a^T (Rodrigues), so a whole chain is a few matmuls.
    """
    m = scene.mj_model
    jnts = [m.jnt_qposadr.tolist().index(a) for a in scene.arm_qpos_adr]
    bodies = [m.jnt_bodyid[j] for j in jnts]
    base = m.body_parentid[bodies[0]]
    axes = np.array(m.jnt_axis[jnts], np.float32)
    skew = np.array([[[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]] for a in axes], np.float32)
    outer = np.einsum("ni,nj->nij", axes, axes)
    return dict(
        base_pos=np.array(m.body_pos[base], np.float32), base_rot=_quat_to_mat(m.body_quat[base]),
        pos=np.array(m.body_pos[bodies], np.float32),
        rot=np.stack([_quat_to_mat(m.body_quat[b]) for b in bodies]),
        axis=axes, rod_a=np.eye(3, dtype=np.float32)[None] - outer, rod_b=skew, rod_c=outer,
        hand_pos=np.array(m.body_pos[scene.hand_body], np.float32),
        hand_rot=_quat_to_mat(m.body_quat[scene.hand_body]),
        tcp=np.array(scene.tcp_in_hand, np.float32))


def _mat_to_quat(r):
    """Rotation matrix -> unit quaternion (w, x, y, z), branch-free (Shepperd via argmax)."""
    t = jnp.stack([1 + r[0, 0] + r[1, 1] + r[2, 2], 1 + r[0, 0] - r[1, 1] - r[2, 2],
                   1 - r[0, 0] + r[1, 1] - r[2, 2], 1 - r[0, 0] - r[1, 1] + r[2, 2]])
    cands = jnp.stack([
        jnp.stack([t[0], r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
        jnp.stack([r[2, 1] - r[1, 2], t[1], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]),
        jnp.stack([r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], t[2], r[1, 2] + r[2, 1]]),
        jnp.stack([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], t[3]])])
    k = jnp.argmax(t)
    q = cands[k] / (2.0 * jnp.sqrt(jnp.maximum(t[k], 1e-12)))
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def _fk_frames(scene: Scene, q7):
    """(tcp_pos, tcp_rot[3,3], joint origins [7,3], joint axes [7,3]) in the world frame."""
    c = _chain(scene)
    cq, sq = jnp.cos(q7)[:, None, None], jnp.sin(q7)[:, None, None]
    rj = c["rod_c"] + cq * c["rod_a"] + sq * c["rod_b"]          # [7, 3, 3]
    local = jnp.einsum("nij,njk->nik", jnp.asarray(c["rot"]), rj)  # body rot then joint rot
    p, r = jnp.asarray(c["base_pos"]), jnp.asarray(c["base_rot"])
    origins, axes = [], []
    for i in range(7):
        p = p + r @ c["pos"][i]
        axes.append(r @ (c["rot"][i] @ c["axis"][i]))
        origins.append(p)
        r = r @ local[i]
    p = p + r @ c["hand_pos"]
    r = r @ c["hand_rot"]
    return p + r @ c["tcp"], r, jnp.stack(origins), jnp.stack(axes)


def arm_fk(scene: Scene, q7):
    """Tool-centre (pos[3], quat[4]) in the world frame for arm joints ``q7``."""
    tcp, rot, _, _ = _fk_frames(scene, jnp.asarray(q7, jnp.float32))
    return tcp, _mat_to_quat(rot)


def arm_jacobian(scene: Scene, q7):
    """Geometric Jacobian [6, 7] (linear; angular) of the tool-centre point."""
    tcp, _, origins, axes = _fk_frames(scene, jnp.asarray(q7, jnp.float32))
    return jnp.concatenate([jnp.cross(axes, tcp[None] - origins).T, axes.T], 0)


def ik(scene: Scene, q7, target_pos, target_quat, iters: int = IK_ITERS, damping: float = IK_DAMPING):
    """Damped-least-squares IK from ``q7`` towards the tcp pose target, within joint limits."""
    lo = jnp.asarray(scene.arm_range[:, 0]) + LIMIT_MARGIN
    hi = jnp.asarray(scene.arm_range[:, 1]) - LIMIT_MARGIN
    home = jnp.asarray(scene.home_q)
    target_pos = jnp.asarray(target_pos, jnp.float32)
    target_quat = jnp.asarray(target_quat, jnp.float32)
    target_rot = quat_to_mat(target_quat / jnp.linalg.norm(target_quat))

    def body(_, q):
        tcp, rot, origins, axes = _fk_frames(scene, q)
        jac = jnp.concatenate([jnp.cross(axes, tcp[None] - origins).T, axes.T], 0)
        err = jnp.concatenate([target_pos - tcp, rot_error(target_rot, rot)])
        jjt = jac @ jac.T + (damping ** 2) * jnp.eye(6)
        pinv = jac.T @ jnp.linalg.solve(jjt, jnp.eye(6))
        dq = pinv @ err + (jnp.eye(7) - pinv @ jac) @ (IK_NULLSPACE * (home - q))
        dq = dq * jnp.minimum(1.0, IK_MAX_STEP / (jnp.max(jnp.abs(dq)) + 1e-9))
        return jnp.clip(q + dq, lo, hi)

    q0 = jnp.clip(jnp.asarray(q7, jnp.float32), lo, hi)
    return jax.lax.fori_loop(0, iters, body, q0)


def gripper_ctrl(g):
    """Gripper command in [-1 close, 1 open] -> tendon target (m per finger)."""
    return franka.FINGER_MAX * (jnp.clip(jnp.asarray(g, jnp.float32), -1.0, 1.0) + 1.0) / 2.0


def joint_action_to_ctrl(scene: Scene, action):
    """``[q1..q7, g]`` -> actuator ctrl [nu] (arm targets clipped to their ranges)."""
    action = jnp.asarray(action, jnp.float32)
    if action.shape != (8,):
        raise ValueError(f"action: joint action must have shape (8,), got {action.shape}")
    arm = jnp.clip(action[:7], scene.arm_range[:, 0], scene.arm_range[:, 1])
    return jnp.concatenate([arm, gripper_ctrl(action[7])[None]]) if scene.has_gripper else arm


def ee_action_to_ctrl(scene: Scene, q7, action, iters: int = IK_ITERS):
    """``[x, y, z, roll, pitch, yaw, g]`` -> actuator ctrl [nu] via IK warm-started at ``q7``."""
    action = jnp.asarray(action, jnp.float32)
    if action.shape != (7,):
        raise ValueError(f"action: ee action must have shape (7,), got {action.shape}")
    q = ik(scene, q7, action[:3], quat_from_rpy(action[3:6]), iters=iters)
    return joint_action_to_ctrl(scene, jnp.concatenate([q, action[6:7]]))
