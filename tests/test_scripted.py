"""Scripted executor: back-projection of <y, x>, physical pick by pixel, wrong pixel -> the
task's failure check, empty subgoal -> privileged expert (flagged)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from policies.rollout import cached_runner
from envs.tasks import base
from envs.tasks import subgoal as sg

CHUNK = 20
TASK = "VideoUnmask"
EASY = 3                   # an easy test episode: 3 containers, one pick


@pytest.fixture(scope="module")
def runner():
    return cached_runner(TASK, "cpu", CHUNK)


def test_resolve_pixel_to_object_and_table(runner):
    env, ex = runner.env, runner.ex
    ep = env.episode("test", 0, EASY)
    s = env.reset(ep, demo=False)
    cubes = env.task.slots("cube")
    conts = env.task.slots("container")
    resolve = jax.jit(lambda s, yx: ex.resolve(s, yx, jnp.int32(-1)))
    # the demonstration starts with the containers 0.12 m up: a cube's pixel sees the cube,
    # a container's pixel the container
    yx = jnp.stack([env.pixel_of(s, int(cubes[0])), env.pixel_of(s, int(conts[1]))])
    slot, point = resolve(s, yx)
    assert np.asarray(slot).tolist() == [int(cubes[0]), int(conts[1])]
    np.testing.assert_allclose(np.asarray(point)[0, :2], np.asarray(s.obs.obj_pos)[cubes[0], :2], atol=0.025)
    # an empty table pixel: ray-plane intersection, compared with a NumPy reference
    yx_t = jnp.array([[240.0, 20.0], [240.0, 20.0]])
    slot_t, point_t = resolve(s, yx_t)
    o, d = env.renderer.pixel_ray("front", np.array([240.0, 20.0]), s.phys.xpos, s.phys.xquat)
    o, d = np.asarray(o, np.float64), np.asarray(d, np.float64)
    ref = o + (-o[2] / d[2]) * d
    assert int(slot_t[0]) == -1
    np.testing.assert_allclose(np.asarray(point_t)[0], ref, atol=2e-3)


def _run(runner, mode="oracle", fixed=None):
    env = runner.env
    eps = env.episodes("test", 0, np.array([EASY], np.int32))
    fx = None if fixed is None else jax.tree.map(lambda x: jnp.asarray(x)[None], fixed)
    return runner.run(eps, mode=mode, max_steps=400, fixed=fx), eps


def test_oracle_pick_by_pixel_succeeds(runner):
    res, eps = _run(runner)
    assert int(res["status"][0]) == base.SUCCESS, runner.env.task.reasons[int(res["reason"][0])]
    assert int(res["n_privileged"][0]) == 0
    assert 0 < int(res["steps"][0]) < 400


def test_wrong_pixel_lifts_wrong_container_and_fails(runner):
    env, task = runner.env, runner.env.task
    ep = jax.device_get(env.episode("test", 0, EASY))
    target = int(ep.p["stage_obj"][0])
    wrong = [int(c) for c in task.slots("container") if bool(ep.obj_active[c]) and c != target][0]
    s = env.reset(env.episode("test", 0, EASY), demo=False)
    p = np.array([ep.obj_pos[wrong][0], ep.obj_pos[wrong][1], 0.045], np.float32)   # where it rests after the demo
    x, y = np.asarray(env.renderer.project(jnp.asarray(p), "front", s.phys.xpos, s.phys.xquat))
    sub = sg.encode(f"pick up the container at <{int(round(y))}, {int(round(x))}> that hides the red cube")
    res, _ = _run(runner, fixed=sub)
    assert int(res["status"][0]) == base.FAIL
    assert task.reasons[int(res["reason"][0])] == "wrong_container"


def test_empty_subgoal_uses_privileged_expert(runner):
    res, _ = _run(runner, mode="privileged")
    assert int(res["status"][0]) == base.SUCCESS
    assert int(res["n_privileged"][0]) >= 1


def test_empty_subgoal_holds_still_with_on_defer_hold(runner):
    """``on_defer="hold"``: an empty subgoal handed mid-motion stops the arm where it is (no expert
    step, never done); the gripper keeps its state."""
    from policies.scripted import Executor
    env = runner.env
    with pytest.raises(ValueError, match="valid: oracle, hold"):
        Executor(env, on_defer="expert")
    ex = Executor(env, on_defer="hold")
    ep = env.episode("test", 0, EASY)
    target = int(jax.device_get(ep.p["stage_obj"][0]))

    @jax.jit
    def run(ep):
        s = env.reset(ep, demo=False)
        yx = env.pixel_of(s, target)
        sub = sg.by_template("pick up the container at <> that hides the {color} cube", color=0)
        est = ex.begin(ex.init(s), sub.replace(yx=jnp.stack([yx, yx])), s, ep)

        def step(c, _):
            s, est = c
            a, est = ex.act(est, s, ep)
            s = env.step(ep, s, a)
            return (s, est), (s.obs.tcp_pos, s.obs.grip)
        (s, est), _ = jax.lax.scan(step, (s, est), None, length=12)     # reaching: the arm moves
        est = ex.begin(est, sg.empty(), s, ep)
        (s, est), (tcp, grip) = jax.lax.scan(step, (s, est), None, length=40)
        return tcp, grip, est
    tcp, grip, est = jax.device_get(run(ep))
    assert int(est.n_privileged) == 0 and not bool(est.privileged) and not bool(est.done)
    assert int(est.cur.action) == sg.A["remain"]
    # the arm was moving when the empty subgoal came (it was 12 steps into a reach), then stays put
    assert np.linalg.norm(tcp[-1] - tcp[-20]) < 2e-3, tcp[[-20, -1]]
    assert abs(float(grip[-1]) - float(grip[0])) < 1e-3
