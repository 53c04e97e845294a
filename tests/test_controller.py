"""Controller: FK and Jacobian against MuJoCo (mj_kinematics, mj_jacSite), IK and the action spaces
in simulation (cpu: several targets + pick-and-press; mjx: one target, sharing the compiled
rollout of the parity test)."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sim_common
from envs import controller as C
from envs.physics import make_physics
from envs.scene import SceneSpec, build_scene, default_state, place_objects

DOWN_RPY = np.array([np.pi, 0.0, np.pi / 2], np.float32)


def _rot_np(rpy):
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _angle_deg(q1, q2):
    """Angle between two unit quaternions (float64, sign-invariant)."""
    q1, q2 = np.asarray(q1, np.float64), np.asarray(q2, np.float64)
    q1, q2 = q1 / np.linalg.norm(q1), q2 / np.linalg.norm(q2)
    return float(np.degrees(2 * np.arctan2(np.linalg.norm(q1 - np.sign(q1 @ q2) * q2) / 2,
                                           np.linalg.norm(q1 + np.sign(q1 @ q2) * q2) / 2)))


def _random_q(scene, rng, n, spread=0.5):
    lo, hi = scene.arm_range[:, 0] + 0.05, scene.arm_range[:, 1] - 0.05
    return np.clip(scene.home_q + rng.normal(0, spread, (n, 7)), lo, hi).astype(np.float32)


def test_fk_and_jacobian_match_mujoco():
    scene = sim_common.small_scene()
    m, d = scene.mj_model, mujoco.MjData(scene.mj_model)
    rng = np.random.default_rng(0)
    fk = jax.jit(lambda q: C.arm_fk(scene, q))
    for q in rng.uniform(scene.arm_range[:, 0], scene.arm_range[:, 1], (5, 7)).astype(np.float32):
        d.qpos[scene.arm_qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        p, quat = fk(q)
        ref = np.zeros(4)
        mujoco.mju_mat2Quat(ref, d.site_xmat[scene.tcp_site])
        np.testing.assert_allclose(np.asarray(p), d.site_xpos[scene.tcp_site], atol=1e-5)
        assert _angle_deg(quat, ref) < 0.01
        # Jacobian: MuJoCo's site Jacobian is the reference
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, scene.tcp_site)
        jac = np.asarray(C.arm_jacobian(scene, q))
        np.testing.assert_allclose(jac[:3], jp[:, scene.arm_dof_adr], atol=1e-5)
        np.testing.assert_allclose(jac[3:], jr[:, scene.arm_dof_adr], atol=1e-5)


def test_rpy_convention_and_gripper_mapping():
    rng = np.random.default_rng(1)
    for rpy in rng.uniform(-1.2, 1.2, (5, 3)).astype(np.float32):
        q = np.asarray(C.quat_from_rpy(jnp.asarray(rpy)))
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, q.astype(np.float64))
        np.testing.assert_allclose(mat.reshape(3, 3), _rot_np(rpy), atol=1e-5)
        np.testing.assert_allclose(np.asarray(C.rpy_from_quat(jnp.asarray(q))), rpy, atol=1e-4)
    scene = sim_common.small_scene()
    ctrl = np.asarray(C.joint_action_to_ctrl(scene, jnp.r_[jnp.full(7, 10.0), -1.0]))
    np.testing.assert_allclose(ctrl[:7], scene.arm_range[:, 1])
    assert ctrl[7] == 0.0 and float(C.gripper_ctrl(1.0)) == pytest.approx(0.04)
    with pytest.raises(ValueError, match="action"):
        C.joint_action_to_ctrl(scene, jnp.zeros(7))


def test_ik_reaches_random_targets_fk_level():
    scene = sim_common.small_scene()
    rng = np.random.default_rng(2)
    ik = jax.jit(jax.vmap(lambda q0, p, qt: C.ik(scene, q0, p, qt)))
    fk = jax.vmap(lambda q: C.arm_fk(scene, q))
    goal_q = _random_q(scene, rng, 32)
    p, quat = fk(jnp.asarray(goal_q))
    sol = ik(jnp.tile(jnp.asarray(scene.home_q), (32, 1)), p, quat)
    p2, quat2 = fk(sol)
    pos_err = np.linalg.norm(np.asarray(p2 - p), axis=-1)
    ang_err = [_angle_deg(a, b) for a, b in zip(np.asarray(quat), np.asarray(quat2))]
    assert pos_err.max() < 5e-3 and max(ang_err) < 3.0
    lo, hi = scene.arm_range[:, 0], scene.arm_range[:, 1]
    assert np.all(np.asarray(sol) >= lo) and np.all(np.asarray(sol) <= hi)


def test_ee_targets_reached_in_simulation_cpu():
    """4 worlds, each an ee action (xyz + rpy) towards a random reachable pose, 30 steps held."""
    scene = sim_common.small_scene()
    ph = make_physics(scene, "cpu")
    rng = np.random.default_rng(3)
    goal_q = _random_q(scene, rng, 4, spread=0.35)
    p, quat = jax.vmap(lambda q: C.arm_fk(scene, q))(jnp.asarray(goal_q))
    rpy = C.rpy_from_quat(quat)
    actions = jnp.concatenate([p, rpy, jnp.ones((4, 1))], -1)
    q, mp, mq = sim_common.small_initial(scene)
    st = jax.vmap(ph.reset)(*(jnp.asarray(np.repeat(a[None], 4, 0)) for a in (q, mp, mq)))

    def world(st, a):
        def body(s, _):
            return ph.step(s, C.ee_action_to_ctrl(scene, s.qpos[scene.arm_qpos_adr], a)), None
        return jax.lax.scan(body, st, None, length=30)[0]
    final = jax.jit(jax.vmap(world))(st, actions)
    for w in range(4):
        assert np.linalg.norm(np.asarray(final.tcp_pos[w] - p[w])) < 5e-3
        assert _angle_deg(final.tcp_quat[w], quat[w]) < 3.0


def test_ee_target_reached_in_simulation_mjx():
    """One target on mjx, through the (cached) parity rollout: ctrl from IK, 12 steps held."""
    scene = sim_common.small_scene()
    q, mp, mq = sim_common.small_initial(scene)
    st0 = sim_common.physics("cpu").reset(q, mp, mq)  # reset is backend independent
    target = np.asarray(st0.tcp_pos) + np.array([0.1, 0.05, -0.1], np.float32)
    target_quat = C.quat_from_rpy(jnp.asarray(DOWN_RPY + np.array([0.0, 0.0, 0.3], np.float32)))
    q7 = C.ik(scene, jnp.asarray(scene.home_q), target, target_quat)
    ctrl = C.joint_action_to_ctrl(scene, jnp.concatenate([q7, jnp.ones(1)]))
    final, _ = sim_common.rollout_fn("mjx")(st0, ctrl)
    assert np.linalg.norm(np.asarray(final.tcp_pos) - target) < 5e-3
    assert _angle_deg(final.tcp_quat, target_quat) < 3.0


def test_pick_up_cube_and_press_button_cpu():
    scene = build_scene(SceneSpec(cube=1, button=1))
    ph = make_physics(scene, "cpu")
    q, mp, mq = default_state(scene)
    pos = np.array([[-0.1, 0.05, 0.02], [0.0, -0.15, 0.0]], np.float32)
    q, mp, mq = place_objects(scene, q, mp, mq, pos, np.tile([1.0, 0, 0, 0], (2, 1)), np.ones(2, bool))
    st = ph.reset(q, mp, mq)
    step = jax.jit(lambda s, a: ph.step(s, C.ee_action_to_ctrl(scene, s.qpos[scene.arm_qpos_adr], a)))

    def go(s, p0, p1, g, n):
        for i in range(n):
            f = min(1.0, (i + 1) / (0.7 * n))
            a = np.concatenate([(1 - f) * np.asarray(p0) + f * np.asarray(p1), DOWN_RPY, [g]])
            s = step(s, jnp.asarray(a, jnp.float32))
        return s
    cube = [-0.1, 0.05]
    st = go(st, st.tcp_pos, cube + [0.15], 1, 25)
    st = go(st, cube + [0.15], cube + [0.02], 1, 25)
    st = go(st, cube + [0.02], cube + [0.02], -1, 15)
    st = go(st, cube + [0.02], cube + [0.2], -1, 30)
    z = float(st.xpos[scene.obj_body[0]][2])
    assert z > 0.15 and bool(st.finger_contact[0].all()), (z, st.finger_contact)
    st = go(st, cube + [0.2], [0.1, 0.15, 0.2], -1, 25)
    st = go(st, [0.1, 0.15, 0.2], [0.1, 0.15, 0.2], 1, 15)  # release away from the button
    assert float(st.xpos[scene.obj_body[0]][2]) < 0.03 and not bool(st.finger_contact[0].any())
    st = go(st, [0.1, 0.15, 0.2], [0.0, -0.15, 0.1], -1, 30)
    assert float(st.button_depth[0]) < 1e-3
    st = go(st, [0.0, -0.15, 0.1], [0.0, -0.15, 0.026], -1, 25)
    assert float(st.button_depth[0]) > 5e-3
    st = go(st, [0.0, -0.15, 0.026], [0.0, -0.15, 0.12], -1, 20)
    assert float(st.button_depth[0]) < 1e-3 and not bool(st.diverged)
