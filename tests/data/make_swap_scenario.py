"""Record the tracker's observations of VideoUnmaskSwap demonstrations (test fixture).

``python tests/data/make_swap_scenario.py`` writes ``tests/data/swap_scenario.npz``: the
first test episodes with 3 containers and 2 swaps (the paper appendix's scenario: three
cubes covered by containers, two container swaps), simulated on the CPU physics backend
with the real renderer's projection and visibility query (``ledger_jax.ledger.tracker.
observe``) at every demonstration tick. Per episode e: ``xy_e`` f32[T, nobj, 2], ``frac_e``,
``occluder_e``, ``appear_e`` (the ``TrackObs`` fields), ``cand_e`` bool[nobj] (the task's
tracked cubes), ``cube_e``/``cont_e`` int32 slots, ``swaps_e`` int32[S, 3] (tick, container
a, container b), ``low_e`` (tick the containers are down), ``desc_e`` descriptions.
"""
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

WANT = 2           # episodes to keep


def record(env, ep):
    from ledger_jax.ledger.tracker import observe
    from policies.scripted import Executor
    task = env.task
    ex = Executor(env)
    s = env.reset(ep)
    ref = s.rgba
    est = ex.init(s)

    def obs_of(s):
        return observe(env.renderer, env.scene, s.phys.xpos, s.phys.xquat, s.rgba, ref)

    def body(carry, _):
        s, est = carry
        action, est = ex.act(est, s)
        s = env.step(ep, s, action)
        return (s, est), obs_of(s)

    o0 = obs_of(s)
    _, obs = jax.lax.scan(body, (s, est), None, length=task.demo_steps - 1)
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), o0, obs)


def main():
    import envs
    from envs.tasks.containers import REVEAL_HOLD, REVEAL_FALL
    env = envs.make("VideoUnmaskSwap", backend="cpu")
    task = env.task
    conts = np.asarray(task.slots("container"))
    out, kept = {}, []
    rec = jax.jit(lambda ep: record(env, ep))
    for index in range(50):
        ep = jax.device_get(env.episode("test", 0, index))
        if int(ep.p["n_active"]) != 3 or int(ep.p["n_swaps"]) != 2:
            continue
        obs = jax.tree.map(np.asarray, rec(jax.tree.map(jnp.asarray, ep)))
        tracked = task.tracked(ep)
        cand = np.zeros(env.scene.nobj, bool)
        cand[[t.slot for t in tracked]] = True
        events = task.scheduled_events(ep, task.demo_steps)
        swaps = [(e["t"], e["obj"], e["onto"]) for e in events if e["kind"] == "swap"]
        e = index
        out.update({f"xy_{e}": obs.xy, f"frac_{e}": obs.frac, f"occluder_{e}": obs.occluder,
                    f"appear_{e}": obs.appear, f"cand_{e}": cand,
                    f"cube_{e}": np.array([t.slot for t in tracked], np.int32), f"cont_{e}": conts[:3].astype(np.int32),
                    f"swaps_{e}": np.array(swaps, np.int32), f"low_{e}": np.int32(REVEAL_HOLD + REVEAL_FALL),
                    f"desc_{e}": np.array([t.description for t in tracked])})
        kept.append(index)
        print(f"episode {index}: swaps {swaps}", file=sys.stderr)
        if len(kept) == WANT:
            break
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "swap_scenario.npz")
    np.savez_compressed(path, episodes=np.array(kept), entity_obj=_entity_obj(env.scene),
                        entity_is_arm=_is_arm(env.scene), **out)
    print(path)


def _entity_obj(scene):
    e = np.full(len(scene.entity_names), -1, np.int32)
    e[np.asarray(scene.obj_entity)] = np.arange(len(scene.obj_entity))
    return e


def _is_arm(scene):
    a = np.zeros(len(scene.entity_names), bool)
    a[np.asarray(scene.robot_entities)] = True
    return a


if __name__ == "__main__":
    main()
