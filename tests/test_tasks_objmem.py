"""The 8 object-memory tasks: smoke (reset, demo/live steps, shapes, no NaN), demonstrations
reproduce from the seed (and do not depend on the batch), failure checks fire."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from policies.rollout import cached_runner
from envs.tasks import TASKS, base

MINE = ("VideoUnmask", "ButtonUnmask", "VideoUnmaskSwap", "ButtonUnmaskSwap", "PickHighlight", "VideoRepick",
        "VideoPlaceButton", "VideoPlaceOrder")
CHUNK = 20


@pytest.mark.parametrize("name", MINE)
def test_smoke_and_demo_reproduces(name):
    runner = cached_runner(name, "cpu", CHUNK)
    env, task = runner.env, runner.env.task
    # the same episode twice next to a different (hard) one
    eps = env.episodes("test", 0, np.array([3, 3, 45], np.int32))
    if name == "VideoUnmask":   # the jitted batch sampler draws the floats of the single-episode one, op by op
        for a, b in zip(jax.tree.leaves(jax.device_get(task.episode("test", 0, 45))),
                        jax.tree.leaves(jax.device_get(eps))):
            np.testing.assert_array_equal(a, b[2])
    modes = jnp.zeros((3,), jnp.int32)
    c = runner._init_fn(eps, modes)
    c1, rec1 = runner._chunk_fn(eps, c)
    c2, rec2 = runner._chunk_fn(eps, runner._init_fn(eps, modes))
    nobj = task.scene.nobj
    assert rec1["obj_pos"].shape == (3, CHUNK, nobj, 3) and rec1["tcp_pos"].shape == (3, CHUNK, 3)
    assert c1.s.obs.q.shape == (3, 7) and c1.s.obs.grasped.shape == (3, nobj)
    for k in ("obj_pos", "tcp_pos", "grip"):
        assert np.all(np.isfinite(np.asarray(rec1[k]))), k
        np.testing.assert_array_equal(np.asarray(rec1[k])[0], np.asarray(rec1[k])[1])   # batch-independent
        np.testing.assert_array_equal(np.asarray(rec1[k]), np.asarray(rec2[k]))         # reproducible
    assert not np.allclose(np.asarray(rec1["obj_pos"])[0], np.asarray(rec1["obj_pos"])[2])
    assert (np.asarray(c1.s.task.status) == base.RUNNING).all()
    assert bool(np.asarray(rec1["in_demo"]).all()) == task.has_demo
    # host-side strings and tracked objects
    ep0 = jax.tree.map(lambda x: np.asarray(x)[0], eps)
    text = task.instruction(ep0)
    assert isinstance(text, str) and len(text) > 20
    tracked = task.tracked(ep0)
    assert tracked and all(t.description for t in tracked)
    assert {t.slot for t in tracked} <= set(np.nonzero(np.asarray(ep0.obj_active))[0].tolist())


def test_demonstration_moves_things():
    """VideoUnmask: the containers start up (cubes visible) and end down over the cubes."""
    runner = cached_runner("VideoUnmask", "cpu", CHUNK)
    env, task = runner.env, runner.env.task
    eps = env.episodes("test", 0, np.array([0], np.int32))
    c = runner._init_fn(eps, jnp.zeros((1,), jnp.int32))
    recs = []
    for _ in range(-(-task.demo_steps // CHUNK)):
        c, r = runner._chunk_fn(eps, c)
        recs.append(np.asarray(r["obj_pos"])[0])
    z = np.concatenate(recs)[:, task.slots("container"), 2]
    act = np.asarray(eps.obj_active)[0][task.slots("container")]
    assert (z[0, act] > 0.1).all() and (np.abs(z[task.demo_steps - 1, act]) < 0.01).all()
    cubes = task.slots("cube")
    xy_c = np.concatenate(recs)[-1][task.slots("container")[:3], :2]
    xy_b = np.concatenate(recs)[-1][cubes, :2]
    assert np.abs(xy_c - xy_b).max() < 0.02                          # each cube covered by its container


def _obs(task, ep, pos=None, grasped=None, depth=None, grip=0.03):
    scene = task.scene
    nobj = scene.nobj
    if pos is None:
        pos = np.asarray(ep.obj_pos).copy()
        pos[:, 2] = np.where(np.asarray(ep.obj_active), np.asarray(scene.obj_rest_z), pos[:, 2])
    z = jnp.zeros
    return base.Obs(q=z(7), grip=jnp.float32(grip), tcp_pos=z(3), tcp_quat=jnp.array([1.0, 0, 0, 0]),
                    obj_pos=jnp.asarray(pos, jnp.float32), obj_quat=jnp.asarray(ep.obj_quat),
                    obj_vel=z((nobj, 6)), grasped=jnp.zeros(nobj, bool) if grasped is None else jnp.asarray(grasped),
                    button_depth=jnp.zeros(len(scene.button_obj)) if depth is None else jnp.asarray(depth),
                    t=jnp.int32(0), stage=jnp.int32(0), status=jnp.int32(0), reason=jnp.int32(0))


def _lift(task, ep, obj, z=0.2):
    pos = np.asarray(ep.obj_pos).copy()
    pos[:, 2] = np.asarray(task.scene.obj_rest_z)
    pos[obj, 2] = z
    g = np.zeros(task.scene.nobj, bool)
    g[obj] = True
    return pos, g


def _fail_reason(task, ep, ts, obs):
    ts = jax.jit(task.check)(ep, ts, obs, jnp.bool_(False))
    return int(ts.status), task.reasons[int(ts.reason)], ts


@pytest.mark.parametrize("name", ["VideoUnmask", "VideoUnmaskSwap", "ButtonUnmask", "ButtonUnmaskSwap"])
def test_container_failure_checks(name):
    task = TASKS[name]
    ep = jax.device_get(task.episode("test", 0, 40))
    k = 0
    target = int(ep.p["stage_obj"][task.n_buttons])            # the first LIFT stage's container
    wrong = [int(c) for c in task.slots("container") if bool(ep.obj_active[c]) and c != target][0]
    ts = task.init_state(ep, False).replace(stage=jnp.int32(task.n_buttons))
    st, why, _ = _fail_reason(task, ep, ts, _obs(task, ep, *_lift(task, ep, wrong)))
    assert (st, why) == (base.FAIL, "wrong_container")
    st, why, ts1 = _fail_reason(task, ep, ts, _obs(task, ep, *_lift(task, ep, target)))
    assert st in (base.RUNNING, base.SUCCESS) and int(ts1.stage) == task.n_buttons + 1
    if task.n_buttons:                                        # lifting before the press(es)
        st, why, _ = _fail_reason(task, ep, task.init_state(ep, False), _obs(task, ep, *_lift(task, ep, target)))
        assert (st, why) == (base.FAIL, "container_before_press")
    del k


def test_pickhighlight_failure_check():
    task = TASKS["PickHighlight"]
    ep = jax.device_get(task.episode("test", 0, 30))
    cubes = task.slots("cube")
    hl = np.asarray(ep.p["highlight"])
    act = np.asarray(ep.obj_active)[cubes]
    wrong = int(cubes[np.nonzero(~hl & act)[0][0]])
    right = int(cubes[np.nonzero(hl)[0][0]])
    ts = task.init_state(ep, False).replace(stage=jnp.int32(1))
    st, why, _ = _fail_reason(task, ep, ts, _obs(task, ep, *_lift(task, ep, wrong, 0.1)))
    assert (st, why) == (base.FAIL, "unhighlighted_cube")
    st, _, ts1 = _fail_reason(task, ep, ts, _obs(task, ep, *_lift(task, ep, right, 0.1)))
    assert st == base.RUNNING and int(ts1.stage) == 2


def test_videorepick_failure_checks():
    task = TASKS["VideoRepick"]
    ep = jax.device_get(task.episode("test", 0, 45))
    tgt = int(ep.p["target"])
    wrong = [int(c) for c in task.slots("cube") if bool(ep.obj_active[c]) and c != tgt][0]
    ts = task.init_state(ep, False)
    st, why, _ = _fail_reason(task, ep, ts, _obs(task, ep, *_lift(task, ep, wrong, 0.1)))
    assert (st, why) == (base.FAIL, "wrong_cube")
    st, why, _ = _fail_reason(task, ep, ts, _obs(task, ep, depth=np.array([0.008])))
    assert (st, why) == (base.FAIL, "early_press")
    st, _, ts1 = _fail_reason(task, ep, ts, _obs(task, ep, *_lift(task, ep, tgt, 0.1)))
    assert st == base.RUNNING and int(ts1.stage) == 1


@pytest.mark.parametrize("name", ["VideoPlaceButton", "VideoPlaceOrder"])
def test_placing_failure_checks(name):
    task = TASKS[name]
    ep = jax.device_get(task.episode("test", 0, 30))
    cube = int(task.slots("cube")[0])
    answer = int(ep.p["answer"])
    other = [int(t) for t in task.slots("target") if bool(ep.obj_active[t]) and t != answer][0]
    ts = task.init_state(ep, False).replace(stage=jnp.int32(1), m={"picked": jnp.bool_(True)})
    pos = np.asarray(ep.obj_pos).copy()
    pos[:, 2] = np.where(np.asarray(ep.obj_active), np.asarray(task.scene.obj_rest_z), pos[:, 2])
    pos[cube, :2] = pos[other, :2] + 0.01
    st, why, _ = _fail_reason(task, ep, ts, _obs(task, ep, pos=pos))
    assert (st, why) == (base.FAIL, "wrong_target")
    pos[cube, :2] = pos[answer, :2] + 0.01
    st, why, _ = _fail_reason(task, ep, ts, _obs(task, ep, pos=pos))
    assert (st, why) == (base.SUCCESS, "success")
    # resting on the wrong target before it was picked again (the demo's end pose) is no failure
    pos[cube, :2] = pos[other, :2]
    st, _, _ = _fail_reason(task, ep, task.init_state(ep, False), _obs(task, ep, pos=pos))
    assert st == base.RUNNING


def test_demo_frames_are_rendered_and_reproducible():
    """Frames are optional (CPU rendering is costly): 3 recorded ticks of VideoUnmask."""
    runner = cached_runner("VideoUnmask", "cpu", CHUNK)
    env, task = runner.env, runner.env.task
    ep = env.episode("test", 0, 3)
    demo = jax.jit(lambda ep: env.demo(ep, env.reset(ep), runner.ex, frames=True, steps=3)[1])
    rec = demo(ep)
    assert rec.front.shape == (3, 256, 256, 3) and rec.front.dtype == jnp.uint8
    assert rec.wrist.shape == (3, 256, 256, 3) and rec.front_seg.shape == (3, 256, 256)
    seg = np.asarray(rec.front_seg[0])
    for c in task.slots("cube"):                              # the lifted containers leave the cubes visible
        assert (seg == task.scene.obj_entity[c]).sum() > 20
    np.testing.assert_array_equal(np.asarray(rec.front), np.asarray(demo(ep).front))


@pytest.mark.parametrize("name", ("VideoUnmaskSwap", "ButtonUnmaskSwap"))
def test_swap_paths_keep_containers_apart(name):
    """Every planned swap of the 50 test episodes keeps all container centres >= SWAP_CLEAR
    apart (NumPy re-trace of the mirrored bowed paths of ``events.swap_paths``), and every
    swap really exchanges the pair's places."""
    from envs.tasks import containers as C
    env = cached_runner(name, "cpu", CHUNK).env
    eps = env.episodes("test", 0, np.arange(50, dtype=np.int32))
    p = {k: np.asarray(v) for k, v in eps.p.items()}
    s = np.linspace(0.0, 1.0, 101)
    sm = s * s * (3 - 2 * s)
    worst = np.inf
    for e in range(50):
        na = int(p["n_active"][e])
        for k in range(int(p["n_swaps"][e])):
            a, b = p["pairs"][e, k]
            pos, nxt = p["stage_pos"][e, k][:na], p["stage_pos"][e, k + 1][:na]
            np.testing.assert_allclose(nxt[a], pos[b], atol=1e-6)
            np.testing.assert_allclose(nxt[b], pos[a], atol=1e-6)
            d = pos[b] - pos[a]
            n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
            bow = np.sin(np.pi * sm)[:, None] * p["bows"][e, k] * n
            tr = np.repeat(pos[None], len(s), 0)
            tr[:, a] = pos[a] + d * sm[:, None] + bow
            tr[:, b] = pos[b] - d * sm[:, None] - bow
            for i in range(na):
                for j in range(i + 1, na):
                    worst = min(worst, np.linalg.norm(tr[:, i] - tr[:, j], axis=1).min())
    assert worst >= C.SWAP_CLEAR - 0.005, worst      # the line's pass-around dips 3 mm on the curve
