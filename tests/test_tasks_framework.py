"""Task framework: registry, episode identity, difficulty split, subgoal encoding, checks."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import vocab
from envs.tasks import TASKS, base
from envs.tasks import subgoal as sg

MINE = ("VideoUnmask", "ButtonUnmask", "VideoUnmaskSwap", "ButtonUnmaskSwap", "PickHighlight", "VideoRepick",
        "VideoPlaceButton", "VideoPlaceOrder")


def test_registry_lists_tasks_and_suggests_closest():
    for n in MINE:
        assert n in TASKS and TASKS[n].name == n
    assert set(TASKS) <= set(envs.tasks.MODULES)
    with pytest.raises(KeyError) as e:
        TASKS["VideoUnmsk"]
    msg = str(e.value)
    assert "valid tasks" in msg
    assert msg.index("VideoUnmask") < msg.index("PickHighlight")     # closest first


def test_suites():
    for n in MINE:
        assert TASKS[n].suite in base.SUITES
    assert TASKS["VideoUnmask"].suite == "Permanence" and TASKS["VideoRepick"].suite == "Reference"


def test_difficulty_split_is_26_12_12():
    d = np.array([base.difficulty_of(i) for i in range(50)])
    assert (np.bincount(d) == [26, 12, 12]).all()
    dj = np.asarray(base.difficulty_of(jnp.arange(100)))
    assert (dj == np.array([base.difficulty_of(i) for i in range(100)])).all()


def test_episode_keys_independent_of_batch():
    task = TASKS["VideoUnmask"]
    one = jax.jit(lambda i: task.episode("test", 7, i))(jnp.int32(5))
    batch = jax.jit(jax.vmap(lambda i: task.episode("test", 7, i)))(jnp.arange(3, 9))
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(batch)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[2])
    other = jax.jit(lambda i: task.episode("test", 8, i))(jnp.int32(5))
    assert not np.allclose(np.asarray(one.obj_pos), np.asarray(other.obj_pos))
    with pytest.raises(ValueError, match="split"):
        task.episode("tset", 0, 0)
    with pytest.raises(ValueError, match="index"):
        task.episode("test", 0, 50)


def test_subgoal_encode_roundtrip():
    s = "pick up the container at <93, 119> that hides the green cube"
    sub = sg.encode(s)
    assert int(sub.tid) == vocab.TEMPLATE_BY_TEXT["pick up the container at <> that hides the {color} cube"].tid
    assert sg.ACTIONS[int(sub.action)] == "pick"
    np.testing.assert_allclose(np.asarray(sub.yx)[0], [93, 119])
    assert sg.sentence(sub) == s
    assert sg.sentence(sub, with_coords=False) == "pick up the container at <> that hides the green cube"
    assert int(sg.encode("").tid) == sg.EMPTY and int(sg.encode(None).tid) == sg.EMPTY
    two = sg.encode("hook the cube at <10, 20> to the target at <30, 40> with the peg")
    assert int(two.n_coords) == 2 and np.asarray(two.yx).tolist() == [[10, 20], [30, 40]]
    with pytest.raises(vocab.VocabError):
        sg.encode("pick up the container at <> that hides the green cube")      # unfilled slot
    with pytest.raises(vocab.VocabError):
        sg.encode("fly to the moon")


def test_empty_np_matches_the_device_empty_subgoal():
    ref = jax.tree.map(np.asarray, sg.empty())
    one, many = sg.empty_np(), sg.empty_np(5)
    for r, a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(one), jax.tree.leaves(many)):
        assert a.dtype == r.dtype and a.shape == r.shape and (a == r).all()
        assert b.dtype == r.dtype and b.shape == (5,) + r.shape and (b == r[None]).all()
    one.yx[0, 0] = 7.0
    many.slots[2, 0] = 3                                   # fresh copies: the cached template is untouched
    assert float(sg.empty_np().yx[0, 0]) == 0.0 and int(sg.empty_np(5).slots[2, 0]) == -1


def _obs(nobj, pos, grasped, depth=(0.0,)):
    z = jnp.zeros
    return base.Obs(q=z(7), grip=jnp.float32(0.03), tcp_pos=z(3), tcp_quat=jnp.array([1.0, 0, 0, 0]),
                    obj_pos=jnp.asarray(pos, jnp.float32), obj_quat=jnp.tile(jnp.array([1.0, 0, 0, 0]), (nobj, 1)),
                    obj_vel=z((nobj, 6)), grasped=jnp.asarray(grasped), button_depth=jnp.asarray(depth, jnp.float32),
                    t=jnp.int32(0), stage=jnp.int32(0), status=jnp.int32(0), reason=jnp.int32(0))


def test_check_primitives_match_thresholds():
    pos = np.array([[0, 0, 0.051], [0, 0, 0.049], [0, 0, 0.151], [0.049, 0, 0.02], [0.051, 0, 0.02]], np.float32)
    g = np.array([True, True, False, False, False])
    o = _obs(5, pos, g, depth=(0.0051, 0.0049))
    assert [bool(base.picked(o, i)) for i in range(3)] == [True, False, False]
    assert bool(base.lifted(o, 2)) and not bool(base.lifted(o, 0))
    assert bool(base.near_xy(o.obj_pos[3], jnp.zeros(3))) and not bool(base.near_xy(o.obj_pos[4], jnp.zeros(3)))
    assert bool(base.pressed(o, 0)) and not bool(base.pressed(o, 1))
    fc = jnp.array([[True, True], [True, False], [True, True]])
    assert np.asarray(base.grasped(fc, jnp.float32(0.04))).tolist() == [True, False, True]
    assert not np.asarray(base.grasped(fc, jnp.float32(0.0))).any()      # fingers shut: nothing held


def test_check_latches_status_and_times_out():
    task = TASKS["VideoUnmask"]
    ep = task.episode("test", 0, 0)
    ts = task.init_state(ep, False)
    scene = task.scene
    pos = np.asarray(ep.obj_pos).copy()
    obs = _obs(scene.nobj, pos, np.zeros(scene.nobj, bool))
    check = jax.jit(task.check)
    ts1 = check(ep, ts.replace(t=jnp.int32(base.EPISODE_LIMIT)), obs, jnp.bool_(False))
    assert int(ts1.status) == base.TIMEOUT and task.reasons[int(ts1.reason)] == "timeout"
    ts2 = check(ep, ts.replace(t=jnp.int32(3)), obs, jnp.bool_(True))
    assert int(ts2.status) == base.ERROR and task.reasons[int(ts2.reason)] == "diverged"
    # a decided episode keeps its status
    ts3 = check(ep, ts2, obs, jnp.bool_(False))
    assert int(ts3.status) == base.ERROR
    # no checks during the demonstration
    ts4 = check(ep, task.init_state(ep, True).replace(t=jnp.int32(base.EPISODE_LIMIT)), obs, jnp.bool_(False))
    assert int(ts4.status) == base.RUNNING
