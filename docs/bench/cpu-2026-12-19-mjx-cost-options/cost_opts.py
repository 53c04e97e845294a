"""Flops / bytes (XLA cost analysis, CPU) of one MJX substep, cubes12, cap 64, 2/4 iterations: options."""
import json, sys
sys.path.insert(0, ".")  # run from the repo root
import jax, jax.numpy as jnp, numpy as np, mujoco
from mujoco import mjx
from envs.scene import SceneSpec, build_scene
from envs.physics.mjx_backend import _step
from ledger_jax.bench.physics import _layout, SCENES
B = 64
def cost(f, *a):
    c = jax.jit(jax.vmap(f)).lower(*a).compile().cost_analysis()
    c = c[0] if isinstance(c, list) else c
    return round(c.get("flops", 0) / B / 1e6, 2), round(c.get("bytes accessed", 0) / B / 1e6, 2)
for name in sys.argv[1:]:
    sc = build_scene(SceneSpec(**dict(SCENES["cubes12"], max_contact_points=64)))
    mm = sc.mj_model; mm.opt.iterations = 2; mm.opt.ls_iterations = 4
    if name == "elliptic": mm.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    if name == "noeulerdamp": mm.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    if name == "dense": mm.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    if name == "nowarm": mm.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_WARMSTART
    m = mjx.put_model(mm, impl="jax")
    q, mp, mq = _layout(sc)
    d0 = mjx.make_data(m).replace(qpos=jnp.asarray(q), mocap_pos=jnp.asarray(mp), mocap_quat=jnp.asarray(mq))
    d0 = jax.jit(lambda d: mjx.forward(m, d))(d0)
    db = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), d0)
    print(json.dumps({"opt": name, "nefc": int(d0._impl.efc_J.shape[0]), "step MFLOP,MB per world": cost(lambda d: _step(m, d), db)}), flush=True)
