"""Physics throughput: ``python -m ledger_jax.bench physics --backend {cpu,mjx,auto} --worlds N``.

Scene: RoboMME-size, the Panda + 12 objects (default: 12 cubes on the table in the workspace,
the BinFill-hard load; ``--scene binfill`` = 10 cubes + bin + button). Every world moves the
arm along its own sinusoid. Reports physics steps/s and control steps/s of the jitted
``lax.scan`` over ``vmap(physics.step)``, the compile time, and — in the same run on the same
model — raw single-thread C MuJoCo ``mj_step`` steps/s. The last line printed is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import mujoco
import numpy as np

# max_geom_pairs=16: MJX narrow phase on the 16 closest pairs per collision group (see
# envs.scene.builder.MJX_MAX_GEOM_PAIRS); in these scenes at most ~14 box pairs ever touch at
# once (a cube between the two finger pads and its neighbours). --max-geom-pairs -1 = every pair.
SCENES = {
    "cubes12": dict(cube=12, max_geom_pairs=16),
    "binfill": dict(cube=10, bin=1, button=1, max_geom_pairs=16),
    "cubes6": dict(cube=6, max_geom_pairs=16),
    "cubes12_nocc": dict(cube=12, object_contacts=False, max_geom_pairs=16),  # no cube-cube contacts
}


def _layout(scene):  # host
    """Objects on the table in front of the robot, 8 cm apart (cubes resting on the table, not touching)."""
    from envs.scene import default_state, place_objects
    q, mp, mq = default_state(scene)
    n = scene.nobj
    pos = np.zeros((n, 3), np.float32)
    j = 0
    for i, kind in enumerate(scene.obj_kind):
        if kind == "cube":
            pos[i] = (-0.25 + 0.08 * (j % 6), -0.2 + 0.08 * (j // 6), 0.02)
            j += 1
        elif kind == "bin":
            pos[i] = (0.05, 0.2, 0.0)
        else:
            pos[i] = (0.1, -0.25 + 0.1 * i / max(1, n), 0.0)
    quat = np.tile(np.array([1.0, 0, 0, 0], np.float32), (n, 1))
    q, mp, mq = place_objects(scene, q, mp, mq, pos, quat, np.ones(n, bool))
    return np.asarray(q), np.asarray(mp), np.asarray(mq)


def _arm_targets(scene, t, phase):
    """Per-world joint targets at control step t: a slow sinusoid around home."""
    import jax.numpy as jnp
    amp = jnp.array([0.4, 0.3, 0.3, 0.3, 0.5, 0.4, 0.6], jnp.float32)
    q = jnp.asarray(scene.home_q) + amp * jnp.sin(2 * jnp.pi * 0.5 * t * 0.05 + phase)
    ctrl = jnp.concatenate([q, jnp.full((1,), 0.04, jnp.float32)]) if scene.has_gripper else q
    return ctrl


def c_single_thread(scene, q, mp, mq, seconds=1.5):  # host
    """Raw C MuJoCo mj_step steps/s on one thread, same model, same start, same arm motion."""
    import mujoco
    m = scene.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = q, mp, mq
    amp = np.array([0.4, 0.3, 0.3, 0.3, 0.5, 0.4, 0.6])
    substeps = int(round(0.05 / m.opt.timestep))
    steps, t0, k = 0, time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        d.ctrl[:7] = scene.home_q + amp * np.sin(2 * np.pi * 0.5 * k * 0.05)
        if scene.has_gripper:
            d.ctrl[7] = 0.04
        for _ in range(substeps):
            mujoco.mj_step(m, d)
        steps += substeps
        k += 1
    return steps / (time.perf_counter() - t0), int(d.ncon)


def _mjx_contacts(scene) -> int:
    """MJX's static contact count per world (every one becomes solver rows each substep)."""
    from envs.physics import import_mjx
    import_mjx()
    from mujoco.mjx._src.collision_driver import make_condim
    return len(make_condim(scene.mj_model))


SOLVERS = {"newton": "mjSOL_NEWTON", "cg": "mjSOL_CG"}
CONES = {"pyramidal": "mjCONE_PYRAMIDAL", "elliptic": "mjCONE_ELLIPTIC"}
JACOBIANS = {"dense": "mjJAC_DENSE", "sparse": "mjJAC_SPARSE", "auto": "mjJAC_AUTO"}  # MJX: auto = sparse at nv >= 60


def run(backend="auto", worlds=64, steps=20, substeps=10, scene_name="cubes12", nthread=None, repeats=3,
        max_geom_pairs=None, solver=None, iterations=None, ls_iterations=None, profile=None, jacobian=None, cone=None,
        max_contact_points=None, implicit="blocks"):
    """One timed rollout -> the JSON row. The ``cpu`` backend's programs run on the CPU device
    wherever the process's default device is (its custom call exists for the CPU platform only)."""
    import contextlib

    import jax

    from envs.physics import resolve_backend
    name = resolve_backend(backend)
    if implicit != "blocks" and name != "mjx":
        raise ValueError(f"--implicit {implicit}: only the mjx backend has this choice (backend {name})")
    pin = jax.default_device(jax.devices("cpu")[0]) if name == "cpu" else contextlib.nullcontext()
    with pin:
        return _run(name, worlds, steps, substeps, scene_name, nthread, repeats, max_geom_pairs, solver, iterations,
                    ls_iterations, profile, jacobian, cone, max_contact_points, implicit)


def _run(name, worlds, steps, substeps, scene_name, nthread, repeats, max_geom_pairs, solver, iterations,
         ls_iterations, profile, jacobian, cone, max_contact_points, implicit):
    import jax
    import jax.numpy as jnp

    from envs.physics import enable_compilation_cache, make_physics
    from envs.scene import SceneSpec, build_scene

    enable_compilation_cache()
    spec = dict(SCENES[scene_name])
    if max_geom_pairs is not None:
        spec["max_geom_pairs"] = max_geom_pairs
    if max_contact_points is not None:
        spec["max_contact_points"] = max_contact_points
    scene = build_scene(SceneSpec(**spec))
    opt = scene.mj_model.opt   # solver overrides apply to both the baseline and the backend
    for field, v, table, enum in (("solver", solver, SOLVERS, mujoco.mjtSolver), ("cone", cone, CONES, mujoco.mjtCone),
                                  ("jacobian", jacobian, JACOBIANS, mujoco.mjtJacobian)):
        if v is not None:
            if v.lower() not in table:
                raise ValueError(f"--{field}: expected one of {sorted(table)}, got {v!r}")
            setattr(opt, field, getattr(enum, table[v.lower()]))
    for field, v in (("iterations", iterations), ("ls_iterations", ls_iterations)):
        if v is not None:
            if v < 1:
                raise ValueError(f"--{field.replace('_', '-')}: must be >= 1, got {v}")
            setattr(opt, field, v)
    q, mp, mq = _layout(scene)
    c_rate, ncon = c_single_thread(scene, q, mp, mq)

    opts = {"nthread": nthread} if (name == "cpu" and nthread) else {}
    if name == "mjx":
        opts["implicit"] = implicit
    ph = make_physics(scene, name, substeps=substeps, **opts)
    # Initial state from the cpu backend's reset (identical pytree; avoids compiling an MJX
    # collision pass just for the reset), broadcast to every world. The cpu backend's custom call
    # exists for the CPU platform only, so the reset runs there and comes back as host arrays.
    with jax.default_device(jax.devices("cpu")[0]):
        st1 = jax.device_get(make_physics(scene, "cpu").reset(q, mp, mq))
    st0 = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (worlds,) + x.shape), st1)
    phase = jnp.linspace(0.0, 2 * jnp.pi, worlds, endpoint=False)

    def rollout(st):
        def body(s, t):
            ctrl = jax.vmap(lambda p: _arm_targets(scene, t, p))(phase)
            return jax.vmap(ph.step)(s, ctrl), None
        return jax.lax.scan(body, st, jnp.arange(steps, dtype=jnp.float32))[0]

    t0 = time.perf_counter()
    compiled = jax.jit(rollout).lower(st0).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(st0))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(st0))
        times.append(time.perf_counter() - t0)
    best = min(times)
    phys = worlds * steps * substeps / best
    prof = None
    if profile:
        from ledger_jax.bench.profiling import profile_calls
        prof = profile_calls(lambda: compiled(st0), profile, calls=1)
    # physical sanity of the solver settings: how far the resting cubes moved (a solver that is too
    # weak lets them sink into the table or pops them off it; the arm's sweep stays clear of them)
    cubes = [i for i, k in enumerate(scene.obj_kind) if k == "cube" and scene.obj_qpos_adr[i] >= 0]
    adr = np.asarray(scene.obj_qpos_adr)[cubes][:, None] + np.arange(3)[None, :]
    drift = (np.linalg.norm(np.asarray(out.qpos)[:, adr] - q[adr][None], axis=-1) * 1e3 if cubes
             else np.zeros((1, 1)))
    # what the contact-point cap dropped at the final state of every world: active contacts
    # (dist < margin) among the rows kept vs among every row MJX would emit without the cap
    kept_act = every_act = None
    if name == "mjx" and scene.spec.max_contact_points > 0:
        from envs.physics.mjx_backend import active_contacts
        kept, every = jax.jit(jax.vmap(lambda s: active_contacts(scene, s.qpos, s.mocap_pos, s.mocap_quat)))(out)
        kept_act, every_act = np.asarray(kept), np.asarray(every)
    dev = jax.devices("cpu")[0] if name == "cpu" else jax.devices()[0]   # where the rollout ran
    res = {
        "bench": "physics", "backend": name, "device": str(dev.device_kind),
        "platform": dev.platform, "scene": scene_name, "nobj": scene.nobj,
        "worlds": worlds, "control_steps": steps, "substeps": substeps,
        "timestep": float(scene.mj_model.opt.timestep),
        "solver_iterations": int(scene.mj_model.opt.iterations),
        "ls_iterations": int(scene.mj_model.opt.ls_iterations),
        "solver": mujoco.mjtSolver(scene.mj_model.opt.solver).name,
        "jacobian": mujoco.mjtJacobian(scene.mj_model.opt.jacobian).name, "nv": int(scene.mj_model.nv),
        "cone": mujoco.mjtCone(scene.mj_model.opt.cone).name,
        "implicit": getattr(ph.impl, "implicit", None),
        "implicit_block_dofs": (None if getattr(ph.impl, "block", None) is None else len(ph.impl.block[0])),
        "steps_per_s": phys, "control_steps_per_s": worlds * steps / best,
        "c_single_thread_steps_per_s": c_rate, "speedup_vs_c_single_thread": phys / c_rate,
        "compile_s": compile_s, "run_s": best, "nthread": getattr(getattr(ph.impl, "stepper", None), "nthread", None),
        "ncon_single_world": ncon, "max_geom_pairs": scene.spec.max_geom_pairs,
        "mjx_contacts": _mjx_contacts(scene), "max_contact_points": scene.spec.max_contact_points,
        "active_contacts_max": None if kept_act is None else int(every_act.max()),
        "active_contacts_dropped": None if kept_act is None else int((every_act - kept_act).sum()),
        "diverged_worlds": int(np.asarray(out.diverged).sum()),
        "cube_drift_mm_max": round(float(np.nanmax(drift)), 3), "cube_drift_mm_mean": round(float(np.nanmean(drift)), 3),
    }
    if prof is not None:
        res["profile"] = prof
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ledger_jax.bench physics", description=__doc__.splitlines()[0])
    p.add_argument("--backend", default="auto", help="cpu, mjx or auto (mjx on an accelerator)")
    p.add_argument("--worlds", type=int, default=64)
    p.add_argument("--steps", type=int, default=20, help="control steps per timed rollout")
    p.add_argument("--substeps", type=int, default=10)
    p.add_argument("--scene", default="cubes12", choices=sorted(SCENES))
    p.add_argument("--nthread", type=int, default=None, help="cpu backend threads (default: all cores)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--max-geom-pairs", type=int, default=None,
                   help="MJX narrow-phase pairs per collision group (-1 = every pair; default: the scene's)")
    p.add_argument("--max-contact-points", type=int, default=None,
                   help="MJX: keep only the K contacts with the smallest distance per condim group (-1 = off)")
    p.add_argument("--solver", default=None, help="override the scene's constraint solver: newton or cg")
    p.add_argument("--cone", default=None, help="override the friction cone: pyramidal or elliptic")
    p.add_argument("--jacobian", default=None, help="override the Jacobian/mass-matrix layout: dense, sparse or auto")
    p.add_argument("--iterations", type=int, default=None, help="override the solver's iterations")
    p.add_argument("--ls-iterations", type=int, default=None, help="override the line-search iterations")
    p.add_argument("--implicit", default="blocks", choices=("blocks", "full"),
                   help="mjx: the implicitfast solve per kinematic-tree block (default) or one dense nv x nv "
                        "Cholesky (the step before the block solve)")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="trace one timed rollout with jax.profiler into DIR and summarise the device kernels")
    p.add_argument("--json", action="store_true", help="print only the JSON line")
    a = p.parse_args(argv)
    if a.worlds < 1 or a.steps < 1:
        p.error("--worlds and --steps must be >= 1")
    try:
        res = run(a.backend, a.worlds, a.steps, a.substeps, a.scene, a.nthread, a.repeats, a.max_geom_pairs,
                  a.solver, a.iterations, a.ls_iterations, a.profile, a.jacobian, a.cone,
                  a.max_contact_points, a.implicit)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not a.json:
        print(f"{res['backend']} on {res['device']}: {res['worlds']} worlds x {res['control_steps']} control steps "
              f"x {res['substeps']} substeps, scene {res['scene']} ({res['nobj']} objects)")
        print(f"  physics steps/s   {res['steps_per_s']:,.0f}   control steps/s {res['control_steps_per_s']:,.0f}")
        print(f"  C single thread   {res['c_single_thread_steps_per_s']:,.0f} steps/s  "
              f"(x{res['speedup_vs_c_single_thread']:.2f})   compile {res['compile_s']:.1f} s")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
