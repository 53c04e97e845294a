"""Flops / bytes (XLA cost analysis, CPU compile) of the parts of one MJX substep, cubes12 scene."""
import json, sys
import jax, jax.numpy as jnp, numpy as np
from mujoco import mjx
from mujoco.mjx._src import smooth, collision_driver, constraint, solver, passive, forward as fw
from envs.scene import SceneSpec, build_scene
from envs.physics.mjx_backend import _step
from ledger_jax.bench.physics import _layout, SCENES

B = 64
def cost(f, *a):
    c = jax.jit(jax.vmap(f)).lower(*a).compile().cost_analysis()
    c = c[0] if isinstance(c, list) else c
    return round(c.get("flops", 0) / B / 1e6, 2), round(c.get("bytes accessed", 0) / B / 1e6, 2)

for cap, it in ((-1, 4), (64, 4), (64, 2)):
    sc = build_scene(SceneSpec(**dict(SCENES["cubes12"], max_contact_points=cap)))
    mm = sc.mj_model; mm.opt.iterations = it; mm.opt.ls_iterations = 2 * it
    m = mjx.put_model(mm, impl="jax")
    q, mp, mq = _layout(sc)
    d0 = mjx.make_data(m).replace(qpos=jnp.asarray(q), mocap_pos=jnp.asarray(mp), mocap_quat=jnp.asarray(mq))
    d0 = jax.jit(lambda d: mjx.forward(m, d))(d0)
    db = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), d0)
    parts = {
        "step": lambda d: _step(m, d),
        "kinematics+com": lambda d: smooth.com_pos(m, smooth.kinematics(m, d)),
        "collision": lambda d: collision_driver.collision(m, d),
        "crb+factor": lambda d: smooth.factor_m(m, smooth.crb(m, d)),
        "make_constraint": lambda d: constraint.make_constraint(m, d),
        "solve": lambda d: solver.solve(m, d),
    }
    out = {k: cost(f, db) for k, f in parts.items()}
    print(json.dumps({"cap": cap, "iterations": it, "nefc": int(d0._impl.efc_J.shape[0]), "MFLOP,MB per world": out}))
    sys.stdout.flush()
