"""Physics backends: registry, cpu stepping vs direct C MuJoCo, batching, divergence, mjx parity."""
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sim_common
from envs import controller
from envs.physics import BACKENDS, check_state, enable_compilation_cache, make_physics, resolve_backend
from envs.scene import SceneSpec, build_scene, default_state, place_objects


def test_registry_and_errors():
    assert set(BACKENDS) == {"cpu", "mjx"}
    assert resolve_backend("auto") == ("mjx" if any(d.platform != "cpu" for d in jax.devices()) else "cpu")
    with pytest.raises(ValueError, match=r"backend: unknown physics backend 'mjxx'.*closest first: mjx"):
        make_physics(sim_common.small_scene(), "mjxx")
    with pytest.raises(ValueError, match="substeps"):
        make_physics(sim_common.small_scene(), "cpu", substeps=0)
    ph = sim_common.physics("cpu")
    q, mp, mq = sim_common.small_initial(ph.scene)
    with pytest.raises(ValueError, match="qpos: expected shape"):
        ph.reset(q[:-1], mp, mq)
    bad = q.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="qpos: contains NaN"):
        ph.reset(bad, mp, mq)
    st = ph.reset(q, mp, mq)
    with pytest.raises(ValueError, match="ctrl: expected shape"):
        ph.step(st, st.ctrl[:-1])
    with pytest.raises(ValueError, match=r"PhysicsState\.qvel"):
        check_state(st.replace(qvel=st.qvel.at[0].set(jnp.nan)))


def _c_reference(scene, q, mp, mq, ctrls, substeps):
    """Direct C MuJoCo: the same control sequence, one MjData, mj_step in a Python loop."""
    m = scene.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = q, mp, mq
    out = []
    for c in ctrls:
        d.ctrl[:] = c
        for _ in range(substeps):
            mujoco.mj_step(m, d)
        mujoco.mj_kinematics(m, d)
        out.append((d.qpos.copy(), d.xpos.copy()))
    return out


def test_cpu_matches_c_mujoco_batched_and_threaded():
    scene = sim_common.small_scene()
    q, mp, mq = sim_common.small_initial(scene)
    rng = np.random.default_rng(1)
    n_world, n_step = 3, 5
    ctrls = np.tile(np.r_[scene.home_q, 0.04], (n_world, n_step, 1)).astype(np.float32)
    ctrls[..., :7] += rng.normal(0, 0.2, (n_world, n_step, 7)).astype(np.float32)
    results = {}
    for nthread in (1, 2):
        ph = make_physics(scene, "cpu", nthread=nthread)
        st0 = jax.vmap(ph.reset)(*(jnp.asarray(np.repeat(a[None], n_world, 0)) for a in (q, mp, mq)))

        @jax.jit
        def run(st, cs):
            return jax.lax.scan(lambda s, c: (jax.vmap(ph.step)(s, c), (s.qpos, s.xpos)), st, cs.swapaxes(0, 1))
        final, _ = run(st0, jnp.asarray(ctrls))
        results[nthread] = final
    for w in range(n_world):
        ref = _c_reference(scene, q, mp, mq, ctrls[w], 10)
        # float32 state round trip each control step: 1e-4 rad/m over 5 steps
        np.testing.assert_allclose(np.asarray(results[2].qpos[w]), ref[-1][0], atol=1e-4)
        np.testing.assert_allclose(np.asarray(results[2].xpos[w]), ref[-1][1], atol=1e-4)
    np.testing.assert_array_equal(np.asarray(results[1].qpos), np.asarray(results[2].qpos))
    np.testing.assert_allclose(float(results[2].time[0]), 0.25, atol=1e-5)


def test_diverged_world_flagged_and_frozen(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its instability warning to ./MUJOCO_LOG.TXT
    scene = sim_common.small_scene()
    ph = sim_common.physics("cpu")
    q, mp, mq = sim_common.small_initial(scene)
    st = jax.vmap(ph.reset)(*(jnp.asarray(np.repeat(a[None], 2, 0)) for a in (q, mp, mq)))
    xfrc = np.zeros((2, scene.mj_model.nbody, 6), np.float32)
    xfrc[0, scene.obj_body[0], :3] = 1e12  # world 0: absurd push on the cube
    step = jax.jit(jax.vmap(ph.step))
    s1 = step(st, st.ctrl, jnp.asarray(xfrc))
    assert bool(s1.diverged[0]) and not bool(s1.diverged[1])
    np.testing.assert_array_equal(np.asarray(s1.qpos[0]), np.asarray(st.qpos[0]))  # last good state kept
    s2 = step(s1, s1.ctrl, jnp.zeros_like(xfrc))
    assert bool(s2.diverged[0]) and np.array_equal(np.asarray(s2.qpos[0]), np.asarray(st.qpos[0]))
    assert float(s2.time[1]) > float(s1.time[1])
    assert np.all(np.isfinite(np.asarray(s2.qpos)))


def test_cpu_nested_vmap_and_unbatched_match_one_batch():
    """The custom call's batching rule folds every vmap level into one axis: a [2, 3] batch, a
    batch of 6 and six single-world calls give the same worlds."""
    scene = sim_common.small_scene()
    ph = sim_common.physics("cpu")
    q, mp, mq = sim_common.small_initial(scene)
    st = jax.vmap(ph.reset)(*(jnp.asarray(np.repeat(a[None], 6, 0)) for a in (q, mp, mq)))
    ctrl = np.asarray(st.ctrl).copy()
    ctrl[:, :7] += np.random.default_rng(1).normal(0, 0.2, (6, 7)).astype(np.float32)
    ctrl = jnp.asarray(ctrl)
    flat = jax.jit(jax.vmap(ph.step))(st, ctrl)
    nested = jax.jit(jax.vmap(jax.vmap(ph.step)))(jax.tree.map(lambda a: a.reshape((2, 3) + a.shape[1:]), st),
                                                  ctrl.reshape(2, 3, -1))
    one = [jax.jit(ph.step)(jax.tree.map(lambda a: a[i], st), ctrl[i]) for i in range(6)]
    # one world unbatched, the rest batched (in_batched False for ctrl's broadcast): same again
    bcast = jax.jit(jax.vmap(ph.step, in_axes=(0, None)))(st, ctrl[0])
    for i in range(6):
        np.testing.assert_array_equal(np.asarray(nested.qpos).reshape(6, -1)[i], np.asarray(flat.qpos[i]))
        np.testing.assert_array_equal(np.asarray(one[i].qpos), np.asarray(flat.qpos[i]))
    np.testing.assert_array_equal(np.asarray(bcast.qpos[0]), np.asarray(flat.qpos[0]))
    empty = jax.jit(jax.vmap(ph.step))(jax.tree.map(lambda a: a[:0], st), ctrl[:0])   # no worlds
    assert empty.qpos.shape == (0,) + st.qpos.shape[1:]
    assert not np.array_equal(np.asarray(flat.qpos[0]), np.asarray(flat.qpos[1]))   # the worlds differ


def test_cpu_stepping_error_is_flagged_then_raised(monkeypatch):
    """C MuJoCo failing inside the jitted program cannot unwind through XLA: the call's worlds are
    flagged diverged and the error is raised on the host by ``raise_pending_errors``."""
    scene = sim_common.small_scene()
    ph = sim_common.physics("cpu")
    q, mp, mq = sim_common.small_initial(scene)
    st = jax.vmap(ph.reset)(*(jnp.asarray(np.repeat(a[None], 2, 0)) for a in (q, mp, mq)))
    ph.raise_pending_errors()                                  # nothing pending
    stepper = ph.impl.stepper

    def boom(*a):
        raise mujoco.FatalError("mj_stackAlloc: out of memory (test)")
    monkeypatch.setattr(stepper, "_run_worlds", boom)
    s1 = jax.jit(jax.vmap(ph.step))(st, st.ctrl)
    assert np.asarray(s1.diverged).all()
    np.testing.assert_array_equal(np.asarray(s1.qpos), np.asarray(st.qpos))   # last good state kept
    with pytest.raises(RuntimeError, match="out of memory"):
        ph.raise_pending_errors()
    ph.raise_pending_errors()                                  # raised once


def test_cpu_call_for_a_model_not_in_this_process_is_raised():
    """A program naming a model no backend of this process was built for (e.g. a traced program
    loaded without its Env) cannot step anything: the error surfaces on the host, naming the model."""
    from envs.physics import cpu
    ph = sim_common.physics("cpu")
    args = [jnp.zeros(s, d) for s, d in ph.impl.stepper.in_shapes]
    jax.block_until_ready(jax.jit(cpu._call("0123456789abcdef01234567.2", 1, None, ph.impl.stepper))(*args))
    with pytest.raises(RuntimeError, match="no cpu physics backend for model 0123456789abcdef01234567"):
        ph.raise_pending_errors()


def test_cpu_backend_off_the_cpu_platform_is_a_named_error(monkeypatch):
    """The custom call is registered for the CPU platform only: on a process whose default device is
    an accelerator, building the cpu backend names the fix at once (the GPU machine's bench hit XLA's
    bare NOT_FOUND at run time); under ``jax.default_device(cpu)`` it builds and resets."""
    from envs.physics import cpu
    scene = sim_common.small_scene()
    q, mp, mq = sim_common.small_initial(scene)
    ref = jax.device_get(sim_common.physics("cpu").reset(q, mp, mq))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert cpu.default_platform() == "gpu"
    with pytest.raises(RuntimeError, match=r"backend 'cpu'.*default device here is 'gpu'.*JAX_PLATFORMS=cpu"):
        make_physics(scene, "cpu")
    with jax.default_device(jax.devices("cpu")[0]):
        assert cpu.default_platform() == "cpu"
        st = jax.device_get(make_physics(scene, "cpu").reset(q, mp, mq))
    for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(a, b)


_CACHE_PROBE = r"""
import json, sys
import jax, jax.numpy as jnp, numpy as np
from jax import monitoring
from envs.physics import enable_compilation_cache
from ledger_jax import export_cache as EC
import sim_common
hits, traced = [], [0]
monitoring.register_event_listener(lambda name, **kw: hits.append(name) if "cache_hits" in name else None)
enable_compilation_cache(sys.argv[1])
EC.set_directory(sys.argv[1] + "-traced")
scene = sim_common.small_scene()
ph = sim_common.physics("cpu")
q, mp, mq = sim_common.small_initial(scene)
st = jax.vmap(ph.reset)(*(jnp.asarray(np.repeat(a[None], 3, 0)) for a in (q, mp, mq)))
def roll(s):
    traced[0] += 1
    return jax.lax.scan(lambda c, _: (ph.step(c, c.ctrl), None), s, length=4)[0]
hits.clear()
out = EC.ExportedJit("roll", jax.vmap(roll), ("probe",))(st)
print(json.dumps({"hits": len(hits), "traced": traced[0], "qpos": np.asarray(out.qpos).tolist()}))
"""


def test_cpu_physics_program_is_cached_across_processes(tmp_path):
    """The cpu backend's programs hold no host callback, so JAX's persistent cache keeps them and
    ``jax.export`` stores their trace: a second process loads the rollout instead of tracing and
    compiling it, with the same worlds (pure_callback: never cached, not exportable)."""
    import json
    import subprocess
    import sys
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(os.path.dirname(__file__)),
                                                       os.path.dirname(__file__)]))
    runs = [json.loads(subprocess.run([sys.executable, "-c", _CACHE_PROBE, str(tmp_path / "cache")], env=env,
                                      check=True, capture_output=True, text=True).stdout.splitlines()[-1])
            for _ in range(2)]
    assert (runs[0]["traced"], runs[1]["traced"]) == (1, 0)
    assert runs[0]["hits"] == 0 and runs[1]["hits"] >= 1
    assert runs[0]["qpos"] == runs[1]["qpos"]
    assert any(f.startswith("roll-") for f in os.listdir(tmp_path / "cache-traced"))


def test_compilation_cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("LEDGER_JAX_CACHE_DIR", str(tmp_path / "c"))
    old = jax.config.jax_compilation_cache_dir
    old_min = jax.config.jax_persistent_cache_min_compile_time_secs
    try:
        assert enable_compilation_cache() == str(tmp_path / "c") and os.path.isdir(tmp_path / "c")
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0     # quick programs cached too
        monkeypatch.setenv("LEDGER_JAX_CACHE_MIN_S", "2.5")
        assert enable_compilation_cache(str(tmp_path / "d")) == str(tmp_path / "d")
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 2.5
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", old_min)


def test_scene_over_capacity_names_field():
    with pytest.raises(ValueError, match="SceneSpec.*MAX_OBJECTS"):
        build_scene(SceneSpec(cube=20, container=20))


def test_cpu_and_mjx_agree():
    """Same scene, same start, same ctrl (an IK solution 10 cm away): 12 control steps.

    Tolerance: 2 mm on every body position and on the tcp, 5e-3 on qpos (rad or m); the
    arm saturates its torque limits on the way, the cube rests on the table in contact.
    """
    scene = sim_common.small_scene()
    q, mp, mq = sim_common.small_initial(scene)
    st0 = sim_common.physics("cpu").reset(q, mp, mq)
    target = np.asarray(st0.tcp_pos) + np.array([0.1, 0.05, -0.1], np.float32)
    q7 = controller.ik(scene, jnp.asarray(scene.home_q), target, st0.tcp_quat)
    ctrl = controller.joint_action_to_ctrl(scene, jnp.concatenate([q7, jnp.ones(1)]))
    out = {b: sim_common.rollout_fn(b)(st0, ctrl) for b in ("cpu", "mjx")}
    a, b = out["cpu"][0], out["mjx"][0]
    np.testing.assert_allclose(np.asarray(a.xpos), np.asarray(b.xpos), atol=2e-3)
    np.testing.assert_allclose(np.asarray(out["cpu"][1]), np.asarray(out["mjx"][1]), atol=2e-3)
    np.testing.assert_allclose(np.asarray(a.qpos), np.asarray(b.qpos), atol=5e-3)
    np.testing.assert_array_equal(np.asarray(a.finger_contact), np.asarray(b.finger_contact))
    np.testing.assert_allclose(float(a.gripper), float(b.gripper), atol=1e-4)
    assert not bool(a.diverged) and not bool(b.diverged)
    # and it got there: the motion is real, not both backends standing still
    assert np.linalg.norm(np.asarray(b.tcp_pos) - target) < 5e-3


def test_mjx_implicit_block_solve_equals_the_full_solve():
    """The mjx step's implicitfast solve per kinematic-tree block (the default) against one dense
    nv x nv Cholesky of M - dt qDeriv (``implicit="full"``, the step before the block solve) and against
    C MuJoCo's own implicitfast step: the small scene from a state with random velocities and
    controls (some actuators at their force limits), forwarded by C MuJoCo (``mjx.put_data``), M in
    MJX's sparse layout (the one the 12-cube scene gets) and dense. And the block's layout: the arm
    and gripper's tree only (9 dofs) on the 12-cube scene, plus the button's tree (damped cap) on
    binfill."""
    from mujoco import mjx

    from envs.physics import mjx_backend as mb
    arm = list(range(9))
    cubes = build_scene(SceneSpec(cube=12, max_geom_pairs=16)).mj_model
    assert mb.implicit_block(cubes)[0].tolist() == arm and cubes.nv == 81
    binfill = build_scene(SceneSpec(cube=10, bin=1, button=1)).mj_model
    dofs = mb.implicit_block(binfill)[0].tolist()
    assert dofs[:9] == arm and len(dofs) > 9 and set(binfill.dof_treeid[dofs[9:]]) == {binfill.dof_treeid[-1]}
    with pytest.raises(ValueError, match="implicit: expected one of blocks, full, got 'dense'"):
        mb.MjxBackend(sim_common.small_scene(), implicit="dense")

    for jac in (mujoco.mjtJacobian.mjJAC_SPARSE, mujoco.mjtJacobian.mjJAC_DENSE):
        mm = sim_common.small_scene().mj_model.__copy__()
        mm.opt.jacobian = jac
        m = mjx.put_model(mm, impl="jax")
        d0 = mujoco.MjData(mm)
        rng = np.random.default_rng(0)
        d0.qvel[:] = rng.normal(0.0, 0.3, mm.nv)
        d0.ctrl[:] = rng.uniform(mm.actuator_ctrlrange[:, 0], mm.actuator_ctrlrange[:, 1])
        mujoco.mj_forward(mm, d0)
        assert np.any(np.abs(d0.actuator_force) >= mm.actuator_forcerange[:, 1] - 1e-6)
        d = mjx.put_data(mm, d0, impl="jax")
        blocks = jax.jit(lambda d: mb._implicit_qacc(m, d, mb.implicit_block(mm)))(d)
        full = jax.jit(lambda d: mb._implicit_qacc(m, d))(d)
        c = mujoco.MjData(mm)
        c.qpos[:], c.qvel[:], c.ctrl[:] = d0.qpos, d0.qvel, d0.ctrl
        mujoco.mj_step(mm, c)                          # C: forward + implicitfast from the same state
        qacc_c = (c.qvel - d0.qvel) / mm.opt.timestep
        scale = np.abs(qacc_c).max()
        assert scale > 10.0                             # the step accelerates the arm
        np.testing.assert_allclose(np.asarray(blocks), np.asarray(full), atol=1e-5 * scale)
        np.testing.assert_allclose(np.asarray(blocks), qacc_c, atol=1e-4 * scale)


def _mjx_active_contacts(scene, qpos):
    """(geom pairs, dist) of MJX's contacts with dist < 0 after one collision pass (sorted)."""
    from mujoco import mjx
    m = mjx.put_model(scene.mj_model, impl="jax")
    d = mjx.make_data(m).replace(qpos=jnp.asarray(qpos, jnp.float32))
    d = jax.jit(lambda d: mjx.collision(m, mjx.kinematics(m, d)))(d)
    c = d._impl.contact
    geom, dist = np.asarray(c.geom), np.asarray(c.dist)
    act = dist < -1e-6
    pairs = [tuple(sorted(g)) for g in geom[act]]
    return sorted(zip(pairs, np.round(dist[act], 5))), len(dist)


def test_mjx_max_contact_points_keeps_active_contacts():
    """SceneSpec.max_contact_points (MJX's cap on contact rows per condim group, smallest distance
    first): a tower of 3 cubes + 1 cube settled by C MuJoCo has 16 active contacts (4 cubes x 4
    table / cube-below corners). A cap of 24 keeps all 16 (the diagnostic counts none dropped) and
    MJX emits 24 rows instead of 146; a cap of 12 must drop 4, and the diagnostic says so."""
    from mujoco.mjx._src.collision_driver import make_condim

    from envs.physics.mjx_backend import active_contacts
    pos = np.array([[-0.1, 0.1, 0.0199], [-0.1, 0.1, 0.0598], [-0.1, 0.1, 0.0997], [0.1, -0.2, 0.0199]], np.float32)
    got = {}
    for cap in (24, 12):
        scene = build_scene(SceneSpec(cube=4, max_geom_pairs=16, max_contact_points=cap))
        q, mp, mq = default_state(scene)
        q, mp, mq = place_objects(scene, q, mp, mq, pos, np.tile([1.0, 0, 0, 0], (4, 1)).astype(np.float32),
                                  np.ones(4, bool))
        m = scene.mj_model
        d = mujoco.MjData(m)
        d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = q, mp, mq
        d.ctrl[:7] = scene.home_q
        for _ in range(100):   # settle (C MuJoCo ignores the cap)
            mujoco.mj_step(m, d)
        c_active = sum(1 for c in d.contact[:d.ncon] if c.dist < 0)
        assert len(make_condim(m)) == cap
        kept, every = jax.jit(lambda q: active_contacts(scene, q, mp, mq))(d.qpos.astype(np.float32))
        got[cap] = (int(kept), int(every), c_active)
    assert got[24] == (16, 16, 16)
    assert got[12] == (12, 16, 16)
    with pytest.raises(ValueError, match="SceneSpec.max_contact_points"):
        build_scene(SceneSpec(cube=1, max_contact_points=0))


def test_mjx_max_geom_pairs_keeps_touching_pairs():
    """SceneSpec.max_geom_pairs (MJX's narrow-phase budget per collision group): a tower of 3
    cubes has 2 touching cube-cube pairs among 6 cube-cube + 8 finger-pad-cube box pairs. With a
    budget of 2, MJX's touching pairs equal C MuJoCo's (which ignores the budget) while MJX emits
    far fewer contact rows than with every pair."""
    from mujoco.mjx._src.collision_driver import make_condim
    scene = build_scene(SceneSpec(cube=4, max_geom_pairs=2))
    q, mp, mq = default_state(scene)
    pos = np.array([[-0.1, 0.1, 0.0199], [-0.1, 0.1, 0.0598], [-0.1, 0.1, 0.0997], [0.1, -0.2, 0.0199]], np.float32)
    q, mp, mq = place_objects(scene, q, mp, mq, pos, np.tile([1.0, 0, 0, 0], (4, 1)).astype(np.float32),
                              np.ones(4, bool))
    got, nrows = _mjx_active_contacts(scene, q)
    d = mujoco.MjData(scene.mj_model)
    d.qpos[:] = q
    mujoco.mj_forward(scene.mj_model, d)
    c_pairs = {tuple(sorted((int(c.geom1), int(c.geom2)))) for c in d.contact[:d.ncon] if c.dist < -1e-6}
    cube_geoms = set(np.concatenate([scene.obj_geoms[i] for i in range(4)]).tolist())
    assert sum(all(g in cube_geoms for g in p) for p in c_pairs) == 2     # the two stacked pairs
    assert {p for p, _ in got} == c_pairs
    assert nrows == len(make_condim(scene.mj_model))
    assert nrows < len(make_condim(build_scene(SceneSpec(cube=4, max_geom_pairs=-1)).mj_model))
