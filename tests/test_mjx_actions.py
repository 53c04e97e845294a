"""The end-effector action path and contact-rich motions on the mjx backend, against cpu (C MuJoCo).

One compiled rollout per backend serves both tests: ``ACT_STEPS`` control steps of six worlds of
the small scene (one cube, one target), every step's ctrl from ``controller.ee_action_to_ctrl`` (xyz
+ rpy + gripper, damped-least-squares IK warm-started from the world's current joints, rpy turned
into a quaternion), the per-step states recorded:

- worlds 0-3: the four end-effector targets of ``test_controller.test_ee_targets_reached_in_simulation_cpu``
  (same seed), each held from the first step: from step ``HOLD`` on the TCP stays within 5 mm and 3
  degrees of its target, on mjx as on cpu (cpu gets there by step 10);
- world 4: grasp and lift of the cube (approach, descend, close, lift 18 cm);
- world 5: a push: the closed gripper lowered behind the cube slides it 9 cm along the table.

MJX is slow on a CPU (about a second per world and control step of contact-rich motion on the
shared 2-core machine), so the motions are short (``ACT_STEPS`` = 40) and one program serves both
tests.

Parity (worlds 4 and 5, every control step, not only the end state): TCP within ``TCP_TOL`` (2 mm)
and the cube within ``CUBE_TOL`` (5 mm) of cpu at every step. Why these bounds: the two backends
solve the same model with different numerics (MJX float32 with its own collision routines, C MuJoCo
float64), so states drift apart slowly (tests/test_physics.py's 12-step parity allows 2 mm); where
a pad or the pusher meets the cube, a contact that starts one substep apart shifts the cube by its
speed times 5 ms (~1 mm at the push's 0.2 m/s). Measured on a slower version of these motions
(96 steps): TCP 0.15 mm, cube 0.2 mm (lift) and 1.1 mm (push) at worst; the bounds leave room for
the faster motions here. A backend that gets the grasp or the contact wrong (a cube that slips out,
is not lifted, or is not pushed) is off by centimetres within a few steps.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sim_common
from envs import controller as C
from test_controller import DOWN_RPY, _angle_deg, _random_q

ACT_STEPS = 40
HOLD = 16                  # the ee-target worlds are checked from this step on (cpu reaches them by 10)
TCP_TOL = 2e-3             # m, every step (worlds 4, 5)
CUBE_TOL = 5e-3            # m, every step (worlds 4, 5)
CUBE0 = np.array([-0.1, 0.1], np.float32)   # sim_common.small_initial's cube


def _segments(start, segs):
    """ee actions [T, 8]: each segment (to_xyz, grip, n) moves linearly from the previous target
    over 70% of its n steps, then holds (the cpu pick test's schedule)."""
    out, p0 = [], np.asarray(start, np.float32)
    for p1, g, n in segs:
        p1 = np.asarray(p1, np.float32)
        for i in range(n):
            f = min(1.0, (i + 1) / (0.7 * n))
            out.append(np.concatenate([(1 - f) * p0 + f * p1, DOWN_RPY, [g]]))
        p0 = p1
    while len(out) < ACT_STEPS:
        out.append(out[-1])
    return np.asarray(out[:ACT_STEPS], np.float32)


def _actions(scene, tcp0):
    rng = np.random.default_rng(3)                          # the cpu test's four targets
    goal_q = _random_q(scene, rng, 4, spread=0.35)
    p, quat = jax.vmap(lambda q: C.arm_fk(scene, q))(jnp.asarray(goal_q))
    rpy = np.asarray(C.rpy_from_quat(quat))
    hold = np.concatenate([np.asarray(p), rpy, np.ones((4, 1), np.float32)], -1)
    hold = np.repeat(hold[:, None], ACT_STEPS, 1)
    c = list(CUBE0)
    lift = _segments(tcp0, [(c + [0.15], 1, 9), (c + [0.02], 1, 9), (c + [0.02], -1, 8), (c + [0.20], -1, 14)])
    behind, end = [c[0], c[1] + 0.06], [c[0], c[1] - 0.06]
    push = _segments(tcp0, [(behind + [0.12], -1, 9), (behind + [0.025], -1, 8), (end + [0.025], -1, 23)])
    return np.concatenate([hold, lift[None], push[None]], 0), np.asarray(p), np.asarray(quat)


@functools.lru_cache(maxsize=None)
def _rollout(backend):
    scene = sim_common.small_scene()
    ph = sim_common.physics(backend)
    q, mp, mq = sim_common.small_initial(scene)
    st0 = ph.reset(q, mp, mq)
    actions, p, quat = _actions(scene, np.asarray(st0.tcp_pos))
    W = actions.shape[0]
    st = jax.tree.map(lambda a: jnp.broadcast_to(a, (W,) + a.shape), st0)

    def world(s, acts):
        def body(s, a):
            s = ph.step(s, C.ee_action_to_ctrl(scene, s.qpos[scene.arm_qpos_adr], a))
            return s, (s.tcp_pos, s.tcp_quat, s.xpos[scene.obj_body[0]], s.finger_contact[0], s.diverged)
        return jax.lax.scan(body, s, acts)[1]
    tcp, tquat, cube, touch, div = jax.device_get(jax.jit(jax.vmap(world))(st, jnp.asarray(actions)))
    return dict(tcp=tcp, tquat=tquat, cube=cube, touch=touch, diverged=div, target=p, target_quat=quat)


@pytest.fixture(scope="module")
def runs():
    return {b: _rollout(b) for b in ("cpu", "mjx")}


@pytest.mark.parametrize("backend", ["cpu", "mjx"])
def test_ee_targets_reached_on_both_backends(runs, backend):
    r = runs[backend]
    for w in range(4):
        for t in range(HOLD - 1, ACT_STEPS):
            assert np.linalg.norm(r["tcp"][w, t] - r["target"][w]) < 5e-3, (backend, w, t)
            assert _angle_deg(r["tquat"][w, t], r["target_quat"][w]) < 3.0, (backend, w, t)
    assert not r["diverged"].any()


def test_grasp_lift_and_push_agree_step_by_step(runs):
    cpu, mjx = runs["cpu"], runs["mjx"]
    # the motions did what they are for, on both backends
    for r in (cpu, mjx):
        lift, push = r["cube"][4], r["cube"][5]
        assert lift[-1, 2] > 0.15 and r["touch"][4, -1].all()                # lifted and held
        assert push[-1, 1] < CUBE0[1] - 0.07 and push[:, 2].max() < 0.03      # slid, never lifted
        assert abs(push[-1, 0] - CUBE0[0]) < 0.02
    for w in (4, 5):
        dt = np.linalg.norm(cpu["tcp"][w] - mjx["tcp"][w], axis=-1)
        dc = np.linalg.norm(cpu["cube"][w] - mjx["cube"][w], axis=-1)
        assert dt.max() < TCP_TOL, (w, int(dt.argmax()), float(dt.max()))
        assert dc.max() < CUBE_TOL, (w, int(dc.argmax()), float(dc.max()))
    # the grasp closes at the same step within two, on both backends
    first = [int(np.argmax(r["touch"][4].all(-1))) for r in (cpu, mjx)]
    assert abs(first[0] - first[1]) <= 2 and first[0] > 0, first
