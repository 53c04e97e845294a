"""Record proprioceptive traces of the scripted executor in the simulator (test fixture).

``python tests/data/make_boundary_traces.py`` writes ``tests/data/boundary_traces.npz``:
PickXtimes episodes driven by oracle subgoals (picks, places, a press) through the scripted
executor on the CPU physics backend. Saved per episode e: ``grip_e`` f32[T] (finger
aperture, m), ``tcp_e`` f32[T, 3], ``grasped_e`` bool[T] (any object held by finger
contact), ``depth_e`` f32[T] (max button depth, m), ``action_e`` int32[T] (index in
``envs.vocab.ACTIONS`` of the step being executed, -1 none).
"""
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

STEPS = 520
EPISODES = (0, 1, 30)


def record(task_name="PickXtimes", index=0):
    import envs
    from envs import vocab
    from policies.scripted import Executor
    env = envs.make(task_name, backend="cpu")
    ex = Executor(env)
    ep = env.episode("test", 0, index)
    s = env.reset(ep)
    est = ex.init(s)
    actions = jnp.asarray([vocab.ACTIONS.index(t.action) for t in vocab.TEMPLATES], jnp.int32)

    def body(carry, _):
        s, est = carry
        sub, _ = env.oracle(ep, s)
        est = jax.tree.map(lambda a, b: jnp.where(est.done, a, b), ex.begin(est, sub, s), est)
        action, est = ex.act(est, s)
        s = env.step(ep, s, action)
        o = s.obs
        tid = est.cur.tid
        return (s, est), dict(grip=o.grip, tcp=o.tcp_pos, grasped=o.grasped.any(),
                              depth=o.button_depth.max() if o.button_depth.size else jnp.float32(0),
                              action=jnp.where(tid >= 0, actions[jnp.maximum(tid, 0)], -1), status=o.status)

    _, rec = jax.jit(lambda s, e: jax.lax.scan(body, (s, e), None, length=STEPS))(s, est)
    return jax.tree.map(np.asarray, rec)


def main():
    out = {}
    for e in EPISODES:
        r = record(index=e)
        for k in ("grip", "tcp", "grasped", "depth", "action"):
            out[f"{k}_{e}"] = r[k]
        print(f"episode {e}: final status {int(r['status'][-1])}, grasps {int(np.sum(np.diff(r['grasped'].astype(int)) > 0))}",
              file=sys.stderr)
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "boundary_traces.npz")
    np.savez_compressed(path, episodes=np.array(EPISODES), **out)
    print(path)


if __name__ == "__main__":
    main()
