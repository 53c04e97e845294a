"""The 8 perceptual-memory tasks (Counting, Imitation): registry, episodes, smoke, checks, demos.

Failure checks are exercised on real reset states with the fields a failure changes
(grasp flags, poses, button depth, tool tip) edited, then fed to the task's own
``progress``; the demonstration test runs the physically simulated PatternLock demo.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import vocab
from envs.tasks import base
from envs.tasks import subgoal as sg

OURS = {"BinFill": "Counting", "PickXtimes": "Counting", "SwingXtimes": "Counting", "StopCube": "Counting",
        "MoveCube": "Imitation", "InsertPeg": "Imitation", "PatternLock": "Imitation", "RouteStick": "Imitation"}
ALL16 = {"BinFill", "PickXtimes", "SwingXtimes", "StopCube", "VideoUnmask", "ButtonUnmask", "VideoUnmaskSwap",
         "ButtonUnmaskSwap", "PickHighlight", "VideoRepick", "VideoPlaceButton", "VideoPlaceOrder",
         "MoveCube", "InsertPeg", "PatternLock", "RouteStick"}

_ENVS = {}
_EPS = {}


def env_of(name):
    if name not in _ENVS:
        _ENVS[name] = envs.make(name, backend="cpu")
    return _ENVS[name]


def split50(name):
    """The 50 test episodes of ``name`` (numpy pytree, leading axis 50)."""
    if name not in _EPS:
        task = envs.TASKS[name]
        eps = jax.jit(jax.vmap(lambda i: task.episode("test", 0, i)))(jnp.arange(50))
        _EPS[name] = jax.tree.map(np.asarray, eps)
    return _EPS[name]


def one(eps, i):
    return jax.tree.map(lambda x: jnp.asarray(x[i]), eps)


def test_registry_has_our_tasks():
    names = set(envs.TASKS)
    for n, suite in OURS.items():
        assert n in names
        assert envs.TASKS[n].suite == suite
    assert names <= ALL16
    if len(names) == 16:
        assert names == ALL16
    with pytest.raises(KeyError, match="PickXtimes"):
        envs.TASKS["PickXtime"]


# ----------------------------------------------------------------------------- episodes
def _min_pair(xy):
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    d[np.eye(len(xy), dtype=bool)] = np.inf
    return d.min()


def test_episode_ranges_counting():
    ep = split50("PickXtimes")
    diff = ep.difficulty
    assert (diff == np.repeat([0, 1, 2], [26, 12, 12])).all()
    n = ep.p["n_rep"]
    assert n[diff < 2].min() >= 1 and n[diff < 2].max() <= 3 and set(n[diff == 2]) <= {4, 5}
    assert (ep.n_stages == 2 * n + 1).all()
    cubes = envs.TASKS["PickXtimes"].slots("cube")
    assert (ep.obj_active[:, cubes].sum(1) == np.where(diff == 0, 1, 3)).all()

    ep = split50("BinFill")
    task = envs.TASKS["BinFill"]
    cubes = task.slots("cube")
    n_cubes = ep.obj_active[:, cubes].sum(1)
    for d, (lo, hi, k) in enumerate([(4, 6, 1), (8, 10, 2), (10, 12, 3)]):
        sel = ep.difficulty == d
        assert n_cubes[sel].min() >= lo and n_cubes[sel].max() <= hi
        assert ((ep.p["colors"][sel] >= 0).sum(1) == k).all()
        assert ep.p["n_put"][sel].min() >= d + 1 and ep.p["n_put"][sel].max() <= d + 3
    assert (ep.p["target"].sum(1) == ep.p["n_put"]).all()
    for i in range(50):   # never more asked of a colour than the scene holds; cubes apart
        act = ep.obj_active[i, cubes]
        for c in range(3):
            assert ep.p["target"][i, c] <= np.sum(act & (ep.p["cube_col"][i] == c))
        assert _min_pair(ep.obj_pos[i, cubes][act][:, :2]) > 0.065
    assert 0.2 < ep.p["dynamic"].mean() < 0.8

    ep = split50("StopCube")
    assert set(ep.p["pass_ticks"][ep.difficulty == 2]) == {60} and set(ep.p["pass_ticks"][ep.difficulty == 0]) == {120}
    assert ep.p["k"].min() >= 2 and ep.p["k"].max() <= 5
    ang = np.degrees(np.arctan2(-ep.p["u"][:, 0], ep.p["u"][:, 1]))
    assert np.abs(ang).max() <= 30.0 + 1e-4


def test_episode_ranges_imitation():
    ep = split50("PatternLock")
    lo, hi = np.array([2, 3, 4])[ep.difficulty], np.array([4, 5, 8])[ep.difficulty]
    assert (ep.p["length"] >= 2).all() and (ep.p["length"] <= hi).all()
    assert (ep.p["length"] >= lo).mean() > 0.9           # a walk may be boxed in early, rarely
    for i in range(50):                                    # 8-connected, self-avoiding, inside the grid
        L, n = ep.p["length"][i], ep.p["n"][i]
        c = ep.p["cells"][i, :L]
        assert (c >= 0).all() and (c < n).all()
        assert (np.abs(np.diff(c, axis=0)).max(1) == 1).all()
        assert len({tuple(x) for x in c}) == L
    ep = split50("RouteStick")
    lo, hi = np.array([2, 4, 4])[ep.difficulty], np.array([3, 5, 7])[ep.difficulty]
    assert (ep.p["hops"] >= lo).all() and (ep.p["hops"] <= hi).all()
    for i in range(50):
        r = ep.p["route"][i, :ep.p["hops"][i] + 1]
        assert (np.abs(np.diff(r)) == 1).all() and r.min() >= 0 and r.max() <= 4
        if ep.difficulty[i] < 2:     # no backtracking: turns only at the ends of the line
            for k in range(1, len(r) - 1):
                if r[k + 1] == r[k - 1]:
                    assert r[k] in (0, 4)
    ep = split50("InsertPeg")
    pegs = envs.TASKS["InsertPeg"].slots("peg")
    for i in range(50):
        assert _min_pair(ep.obj_pos[i, pegs, :2]) > 0.115
    assert set(ep.p["end"]) == {0, 1} and set(ep.p["side"]) == {0, 1}


def test_same_seed_same_episode():
    task = envs.TASKS["BinFill"]
    a = jax.tree.map(np.asarray, task.episode("test", 0, 7))
    b = jax.tree.map(np.asarray, task.episode("test", 0, 7))
    c = jax.tree.map(np.asarray, task.episode("test", 1, 7))
    np.testing.assert_array_equal(a.obj_pos, b.obj_pos)
    assert not np.allclose(a.obj_pos, c.obj_pos)
    np.testing.assert_array_equal(a.obj_pos, split50("BinFill").obj_pos[7])   # batch size does not matter


# ----------------------------------------------------------------------------- smoke
@pytest.mark.parametrize("name", sorted(OURS))
def test_smoke(name):
    env = env_of(name)
    ep = one(split50(name), 30)
    s = env.reset(ep)
    hold = jnp.concatenate([s.obs.q, jnp.ones(1)])
    step = jax.jit(lambda s: env.step(ep, s, hold))
    for _ in range(3):
        s = step(s)
    nobj = env.scene.nobj
    assert s.obs.obj_pos.shape == (nobj, 3) and s.obs.q.shape == (7,)
    assert np.isfinite(np.asarray(s.obs.obj_pos)).all() and not bool(s.phys.diverged)
    assert int(s.task.status) == base.RUNNING
    sub = jax.tree.map(np.asarray, env.task.oracle(ep, s.task, s.obs))
    if int(sub.tid) == sg.EMPTY:          # the oracle defers: the expert it defers to says what runs
        sub = jax.tree.map(np.asarray, env.task.expert(ep, s.task, s.obs))
    text = sg.sentence(sub, with_coords=False)
    assert vocab.parse(text, filled=False).template.tid == int(sub.tid)
    assert env.task.instruction(jax.tree.map(np.asarray, ep))


# ----------------------------------------------------------------------------- failure checks
def _state(name, i):
    env = env_of(name)
    ep = one(split50(name), i)
    s = env.reset(ep, demo=False)
    return env, ep, s


def _check(env, ep, ts, obs):
    pr = env.task.progress(ep, ts, obs)
    return bool(pr.advance), bool(pr.fail), env.task.reasons[int(pr.reason)], pr


def _lift(obs, obj, z=0.12):
    return obs.replace(obj_pos=obs.obj_pos.at[obj, 2].set(z), grasped=obs.grasped.at[obj].set(True))


def test_pickxtimes_failures():
    env, ep, s = _state("PickXtimes", 30)          # medium: 3 cubes
    cubes = env.task.slots("cube")
    press = s.obs.replace(button_depth=s.obs.button_depth + 0.008)
    assert _check(env, ep, s.task, press)[1:3] == (True, "early_press")
    assert _check(env, ep, s.task, _lift(s.obs, cubes[1]))[1:3] == (True, "wrong_cube")
    adv, fail, _, _ = _check(env, ep, s.task, _lift(s.obs, cubes[0]))
    assert adv and not fail
    done = s.task.replace(stage=2 * ep.p["n_rep"])
    assert _check(env, ep, done, _lift(s.obs, cubes[0]))[1:3] == (True, "too_many")
    adv, fail, _, _ = _check(env, ep, done, press)
    assert adv and not fail


def test_swingxtimes_failures():
    env, ep, s = _state("SwingXtimes", 30)
    task = env.task
    c0, targets = task.slots("cube")[0], task.slots("target")
    n = int(ep.p["n_rep"])
    at = lambda k: _lift(s.obs, c0, 0.09).replace(  # noqa: E731
        obj_pos=s.obs.obj_pos.at[c0].set(s.obs.obj_pos[targets[k]].at[2].set(0.09)))
    ts = s.task.replace(stage=1)
    adv, fail, _, pr = _check(env, ep, ts, at(0))
    assert adv and not fail and int(pr.m["swings"]) == 1
    # the same side again is not a new swing; the other side after 2N swings is one too many
    adv, fail, _, pr2 = _check(env, ep, ts.replace(stage=2, m=pr.m), at(0))
    assert not adv and not fail and int(pr2.m["swings"]) == 1
    many = ts.replace(stage=2 * n + 1, m=dict(pr.m, swings=jnp.int32(2 * n), last=jnp.int32(1)))
    assert _check(env, ep, many, at(0))[1:3] == (True, "too_many_swings")
    press = s.obs.replace(button_depth=s.obs.button_depth + 0.008)
    assert _check(env, ep, ts, press)[1:3] == (True, "early_press")
    assert _check(env, ep, s.task, _lift(s.obs, task.slots("cube")[1]))[1:3] == (True, "wrong_cube")


def test_binfill_failures():
    env, ep, s = _state("BinFill", 40)               # hard: 3 colours
    task = env.task
    cubes, bin_ = task.slots("cube"), task.slots("bin")[0]
    press = s.obs.replace(button_depth=s.obs.button_depth + 0.008)
    assert _check(env, ep, s.task, press)[1:3] == (True, "early_press")
    # put exactly the asked cubes into the bin -> every stage passes, pressing succeeds
    pos = s.obs.obj_pos
    bxy = pos[bin_, :2]
    need = np.asarray(ep.p["target"]).copy()
    col = np.asarray(ep.p["cube_col"])
    act = np.asarray(ep.obj_active)[cubes]
    chosen = []
    for k in range(len(cubes)):
        if act[k] and need[col[k]] > 0:
            need[col[k]] -= 1
            chosen.append(k)
    for j, k in enumerate(chosen):
        pos = pos.at[cubes[k], :2].set(bxy + 0.02 * np.array([(j % 2) * 2 - 1, (j // 2 % 2) * 2 - 1]))
    full = s.obs.replace(obj_pos=pos)
    n_put = int(ep.p["n_put"])
    adv, fail, _, _ = _check(env, ep, s.task.replace(stage=n_put - 1), full)
    assert adv and not fail
    adv, fail, _, _ = _check(env, ep, s.task.replace(stage=n_put), full.replace(button_depth=press.button_depth))
    assert adv and not fail
    extra = next(k for k in range(len(cubes)) if act[k] and k not in chosen)
    over = full.replace(obj_pos=pos.at[cubes[extra], :2].set(bxy), button_depth=press.button_depth)
    assert _check(env, ep, s.task.replace(stage=n_put), over)[1:3] == (True, "wrong_count")


def test_stopcube_checks():
    env, ep, s = _state("StopCube", 45)
    task = env.task
    cube, target = task.slots("cube")[0], task.slots("target")[0]
    press = s.obs.replace(button_depth=s.obs.button_depth + 0.008)
    assert _check(env, ep, s.task, press)[1:3] == (True, "off_target")      # cube at the far end
    k = int(ep.p["k"])
    on = s.obs.replace(obj_pos=s.obs.obj_pos.at[cube, :2].set(s.obs.obj_pos[target, :2]))
    m = dict(s.task.m, arrivals=jnp.int32(k - 1), in_win=jnp.bool_(False))
    adv, fail, _, pr = _check(env, ep, s.task.replace(m=m), on.replace(button_depth=press.button_depth))
    assert not fail and int(pr.m["arrivals"]) == k and bool(pr.m["press_ok"])
    assert adv                      # at rest on the target after a press during the k-th arrival
    m_late = dict(s.task.m, arrivals=jnp.int32(k), in_win=jnp.bool_(True))
    assert _check(env, ep, s.task.replace(m=m_late), s.obs)[1:3] == (True, "late_press")
    # the oracle waits, then presses early enough for the k-th crossing
    t_press = float(task.press_tick(ep))
    from envs.tasks.stop_cube import arrival_tick
    t_c = float(arrival_tick(ep.p["k"], ep.p["s_t"], ep.p["pass_ticks"], ep.p["direction"]))
    assert 0 < t_press < t_c
    assert task.expert(ep, s.task, s.obs).tid == vocab.TEMPLATE_BY_TEXT["remain static"].tid
    late_ts = s.task.replace(t=jnp.int32(int(t_press) + 1))
    assert task.expert(ep, late_ts, s.obs).tid == vocab.TEMPLATE_BY_TEXT["press the button at <> to stop"].tid
    # the planner-facing oracle defers to that timing until the press is made, then says remain static
    assert int(task.oracle(ep, s.task, s.obs).tid) == sg.EMPTY == int(task.oracle(ep, late_ts, s.obs).tid)
    pressed = late_ts.replace(m=dict(late_ts.m, press_t=jnp.int32(int(t_press) + 1)))
    assert task.oracle(ep, pressed, s.obs).tid == vocab.TEMPLATE_BY_TEXT["remain static"].tid


def test_movecube_wrong_manner():
    env, _, _ = _state("MoveCube", 0)
    eps = split50("MoveCube")
    task = env.task
    cube, peg = task.slots("cube")[0], task.slots("peg")[0]
    for manner in range(3):
        i = int(np.nonzero(eps.p["manner"] == manner)[0][0])
        ep = one(eps, i)
        s = env.reset(ep, demo=False)
        grasp = _lift(s.obs, cube, 0.03)
        hook = s.obs.replace(grasped=s.obs.grasped.at[peg].set(True),
                             obj_pos=s.obs.obj_pos.at[peg, :2].set(s.obs.obj_pos[cube, :2] + 0.02))
        # push: nothing held, fingers closed, the TCP beside the cube and the cube sliding at 5 cm/s
        c = s.obs.obj_pos[cube]
        push = s.obs.replace(grip=jnp.float32(0.005), tcp_pos=c + jnp.array([0.03, 0.0, 0.02]),
                             obj_vel=s.obs.obj_vel.at[cube, :2].set(jnp.array([0.05, 0.0])))
        ev = [hook, push, grasp]
        for other in range(3):
            assert np.asarray(task.evidence(ep, ev[other])).tolist() == [k == other for k in range(3)]
            adv, fail, reason, pr = _check(env, ep, s.task, ev[other])
            assert fail == (other != manner) and (not fail or reason == "wrong_manner")
            assert bool(pr.m["used"][other])
        assert not _check(env, ep, s.task, s.obs)[1]          # no manner at all is no failure yet


def test_insertpeg_failures():
    env, ep, s = _state("InsertPeg", 10)
    task = env.task
    pegs, box = task.slots("peg"), task.slots("box_hole")[0]
    assert _check(env, ep, s.task, _lift(s.obs, pegs[1]))[1:3] == (True, "wrong_peg")
    from envs.tasks.insert_peg import peg_ends
    head, tail, _ = peg_ends(s.obs, pegs[0])
    good, bad = (head, tail) if int(ep.p["phys_end"]) == 1 else (tail, head)
    start = s.task.replace(m=dict(s.task.m, was_held=jnp.bool_(False)))
    lifted = _lift(s.obs, pegs[0])
    adv, fail, _, pr = _check(env, ep, start, lifted.replace(tcp_pos=jnp.append(good, 0.12)))
    assert adv and not fail
    assert _check(env, ep, start, lifted.replace(tcp_pos=jnp.append(bad, 0.12)))[1:3] == (True, "wrong_end")
    # released in the tunnel: the grasped end on the demonstrated side passes, the other fails
    hole = np.asarray(s.obs.obj_pos[box]) + [0, 0, 0.03]
    side = 1.0 if int(ep.p["side"]) == 0 else -1.0
    for sgn, ok in ((1.0, True), (-1.0, False)):
        yaw = np.pi / 2 if (sgn * side * int(ep.p["phys_end"])) > 0 else -np.pi / 2
        q = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], np.float32)
        obs = s.obs.replace(obj_pos=s.obs.obj_pos.at[pegs[0]].set(hole + [0, 0.02 * sgn * side, 0]),
                            obj_quat=s.obs.obj_quat.at[pegs[0]].set(q))
        adv, fail, reason, _ = _check(env, ep, s.task.replace(stage=1, m=pr.m), obs)
        assert (adv, fail) == ((True, False) if ok else (False, True)), (sgn, reason)


def test_insertpeg_grasp_flicker_keeps_end():
    """A pad-contact flicker of a bar still between the closed fingers is not a new grasp;
    a grasp after a real release (fingers open) is, and is checked for its end again."""
    env, ep, s = _state("InsertPeg", 10)
    pegs = env.task.slots("peg")
    from envs.tasks.insert_peg import peg_ends
    head, tail, _ = peg_ends(s.obs, pegs[0])
    good, bad = (head, tail) if int(ep.p["phys_end"]) == 1 else (tail, head)
    lifted = _lift(s.obs, pegs[0]).replace(grip=jnp.float32(0.017))          # closed on the 2 cm bar
    ts = s.task.replace(m=dict(s.task.m, was_held=jnp.bool_(False)))
    m = _check(env, ep, ts, lifted.replace(tcp_pos=jnp.append(good, 0.12)))[3].m
    flicker = lifted.replace(tcp_pos=jnp.append(good, 0.12), grasped=lifted.grasped.at[pegs[0]].set(False))
    m = _check(env, ep, ts.replace(m=m), flicker)[3].m
    slid = lifted.replace(tcp_pos=jnp.append(bad, 0.12))                      # contact back, bar slid
    assert not _check(env, ep, ts.replace(m=m), slid)[1]
    released = flicker.replace(grip=jnp.float32(0.08))
    m = _check(env, ep, ts.replace(m=m), released)[3].m
    assert _check(env, ep, ts.replace(m=m), slid)[1:3] == (True, "wrong_end")


def test_insertpeg_oracle_names_the_demonstrated_end_in_the_current_pose():
    env, ep, s = _state("InsertPeg", 10)
    p0 = env.task.slots("peg")[0]
    k = sg.SLOT_NAMES.index("end")
    end = int(env.task.oracle(ep, s.task, s.obs).slots[k])
    assert end == int(ep.p["end"])                       # the initial layout: the sampled word
    q = np.asarray(s.obs.obj_quat[p0])                   # the peg turned 180 degrees about z
    turned = np.array([-q[3], -q[2], q[1], q[0]], np.float32)   # (0, 0, 0, 1) * q
    obs = s.obs.replace(obj_quat=s.obs.obj_quat.at[p0].set(turned))
    assert int(env.task.oracle(ep, s.task, obs).slots[k]) == 1 - end


def test_pd_wrench_principal_damps_the_world_angular_velocity():
    """The free joint's angular velocity is body-local; the damping torque must oppose the
    world one: -1.6 / tau_r * R diag(I) R^T w_world (NumPy reference, peg rolled 90 deg)."""
    from envs.tasks import perceptual
    env, ep, s = _state("InsertPeg", 10)
    scene = env.scene
    p0 = int(env.task.slots("peg")[0])
    roll = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0], np.float32)       # 90 deg about x
    w_local = np.array([0.0, 0.3, 1.0], np.float32)
    obs = s.obs.replace(obj_quat=s.obs.obj_quat.at[p0].set(roll))
    spin = obs.replace(obj_vel=obs.obj_vel.at[p0, 3:].set(w_local))
    on = jnp.zeros(scene.nobj, bool).at[p0].set(True)
    args = (on, obs.obj_pos, jnp.zeros((scene.nobj, 3)), jnp.zeros(scene.nobj))
    damping = np.asarray(perceptual.pd_wrench_principal(scene, spin, *args) -
                         perceptual.pd_wrench_principal(scene, obs, *args))[p0, 3:]

    def mat(q):
        w, x, y, z = q
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    m = scene.mj_model
    b = scene.obj_body[p0]
    R_body = mat(roll)
    R = R_body @ mat(m.body_iquat[b])
    w_world = R_body @ w_local
    assert not np.allclose(w_world, w_local, atol=0.1)   # the frames differ: the test can fail
    want = R @ np.diag(m.body_inertia[b]) @ R.T @ (-1.6 * w_world / 0.2)
    np.testing.assert_allclose(damping, want, rtol=1e-3, atol=1e-9)


def test_peg_turn_stays_in_joint7_range():
    from types import SimpleNamespace
    from policies.scripted_motion import Q7_LIMIT, _turn
    at = lambda q7: SimpleNamespace(q=jnp.zeros(7).at[6].set(q7))  # noqa: E731
    assert abs(float(_turn(at(0.0), jnp.float32(-2.0))) + 2.0) < 1e-6            # short way fits
    alt = float(_turn(at(2.5), jnp.float32(-2.0)))                                 # 2.5 + 2 > limit
    assert abs(alt - (-2.0 + 2 * np.pi)) < 1e-5 and abs(2.5 - alt) <= Q7_LIMIT
    assert abs(float(_turn(at(2.0), jnp.float32(-1.0))) + 1.0) < 1e-6             # neither fits: unchanged


def test_patternlock_wrong_target():
    env, ep, s = _state("PatternLock", 45)
    task = env.task
    targets = task.slots("target")
    cells = np.asarray(ep.p["cell_slot"])
    L = int(ep.p["length"])
    tip = lambda slot: s.obs.replace(tcp_pos=s.obs.obj_pos[slot].at[2].set(0.03))  # noqa: E731
    adv, fail, _, _ = _check(env, ep, s.task.replace(stage=1), tip(cells[1]))
    assert adv and not fail
    adv, fail, _, _ = _check(env, ep, s.task.replace(stage=1), tip(cells[0]))       # still on the current one
    assert not adv and not fail
    active = np.nonzero(np.asarray(ep.obj_active)[targets])[0] + targets[0]
    other = next(t for t in active if t not in cells[:L])
    assert _check(env, ep, s.task.replace(stage=1), tip(other))[1:3] == (True, "wrong_target")
    high = s.obs.replace(tcp_pos=s.obs.obj_pos[other].at[2].set(0.15))              # above z = 0.1: no visit
    assert not _check(env, ep, s.task.replace(stage=1), high)[1]


def test_routestick_winding():
    """Arc around the stick between the first two route targets: the demonstrated winding
    advances, the other fails, and so does arriving at another target."""
    env, ep, s = _state("RouteStick", 30)
    task = env.task
    targets, sticks = task.slots("target"), task.slots("stick")
    r0, r1 = int(ep.p["route"][0]), int(ep.p["route"][1])
    a, b = np.asarray(s.obs.obj_pos[targets[2 * r0], :2]), np.asarray(s.obs.obj_pos[targets[2 * r1], :2])
    c = np.asarray(s.obs.obj_pos[sticks[min(r0, r1)], :2])
    ccw = int(ep.p["wind"][0]) == 1

    def run(sign):
        th0 = np.arctan2(*(a - c)[::-1])
        ts = s.task.replace(stage=1, m=dict(s.task.m, cur=jnp.int32(r0), last_xy=jnp.asarray(a), started=True))
        adv, fail, reason = False, False, "none"
        for f in np.linspace(0, 1, 13)[1:]:
            th = th0 + sign * np.pi * f
            p = c + np.linalg.norm(a - c) * np.array([np.cos(th), np.sin(th)])
            obs = s.obs.replace(tcp_pos=jnp.array([p[0], p[1], 0.03]))
            pr = task.progress(ep, ts, obs)
            ts = ts.replace(m=pr.m)
            adv = adv or bool(pr.advance)
            if bool(pr.fail) and not fail:
                fail, reason = True, task.reasons[int(pr.reason)]
        return adv, fail, reason

    good = 1.0 if ccw else -1.0
    assert np.allclose(c + (c - a), b, atol=1e-5)
    assert run(good)[:2] == (True, False)
    assert run(-good) == (False, True, "wrong_winding")
    other = [k for k in range(5) if abs(k - r0) == 1 and k != r1]
    if other:
        p = np.asarray(s.obs.obj_pos[targets[2 * other[0]], :2])
        ts = s.task.replace(stage=1, m=dict(s.task.m, cur=jnp.int32(r0), last_xy=jnp.asarray(p), started=True))
        obs = s.obs.replace(tcp_pos=jnp.array([p[0], p[1], 0.03]))
        assert _check(env, ep, ts, obs)[1:3] == (True, "wrong_target")


# ----------------------------------------------------------------------------- demonstrations
def test_patternlock_demo_reproducible_and_traced():
    """The demonstration is physically simulated: the tip really visits the pattern's cells
    in order (within 1 cm, z < 0.1) and returns to the start; the same seed gives the same
    demonstration, another seed another one."""
    from policies.scripted import Executor
    env = env_of("PatternLock")
    task = env.task
    ex = Executor(env)
    a = task.episode("test", 0, 3)
    b = task.episode("test", 1, 3)
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), a, a, b)

    @jax.jit
    def demo(batch):
        def one_demo(ep):
            s = env.reset(ep)
            s, rec = env.demo(ep, s, ex)
            return s.obs.tcp_pos, rec.tcp_pos, rec.length
        return jax.vmap(one_demo)(batch)

    end_tip, path, length = (np.asarray(x) for x in demo(batch))
    np.testing.assert_array_equal(path[0], path[1])
    assert not np.allclose(path[0], path[2])
    ep = jax.tree.map(np.asarray, a)
    cells = ep.p["cell_slot"][:int(ep.p["length"])]
    xy = ep.obj_pos[cells, :2]
    seq = []
    for p in path[0][:int(length[0])]:
        d = np.linalg.norm(xy - p[:2], axis=-1)
        k = int(np.argmin(d))
        if d[k] < 0.01 and p[2] < 0.1 and (not seq or seq[-1] != k):
            seq.append(k)
    assert seq[:len(cells)] == list(range(len(cells)))
    assert np.linalg.norm(end_tip[0][:2] - xy[0]) < 0.01 and end_tip[0][2] < 0.1
