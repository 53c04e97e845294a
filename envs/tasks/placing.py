"""Shared machinery of VideoPlaceButton and VideoPlaceOrder (Reference).

Scene: 3 cube slots, 4 targets (purple discs r 5 cm, visual only, mocap), one button. Targets
and cubes take distinct random cells of a 2 x 4 grid (x -0.18 / -0.03, y -0.21..0.21,
0.14-0.15 m apart, +-1 cm); the button sits beside the workspace. Easy: 1 cube; medium/hard:
3 cubes of distinct colours (the first is the one the demonstration moves).
Demonstration: the robot picks the cube and places it on ``seq[0]``, ``seq[1]``, ... (distinct
targets), pressing the button once between two placements (after placement ``press_after``),
then goes home (scripted executor, privileged plan).
Hard: two targets (the answer and another one) swap places at the start of the rollout
(ticks 5-55, mocap paths bowing 6 cm apart).
Task: pick the cube again (z > 0.05 m, grasped), then place it on the answer target (within
5 cm of its current centre, released, resting). Fail: the cube, once picked in the rollout,
comes to rest on any other target.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.scene.builder import SceneSpec
from envs.tasks import base, events
from envs.tasks import cubes as C
from envs.tasks import subgoal as sg
from envs.tasks.base import Live, Progress, Task, Tracked

NT, NCUBE, MAX_PLACE = 4, 3, 4
GRID_X, GRID_Y = [-0.18, -0.03], [-0.21, -0.07, 0.07, 0.21]
SWAP_T0, SWAP_TICKS = 5, 50


class PlacingTask(Task):
    suite = "Reference"
    spec = SceneSpec(cube=NCUBE, target=NT, button=1)
    demo_plan_len = 2 * MAX_PLACE + 2
    FAIL_REASONS = ("wrong_target",)

    # subclasses: sequence(key, difficulty) -> (n_targets, seq[MAX_PLACE], n_place, press_after, answer_k, extra p)
    def assemble(self, key, difficulty, n_targets, seq, n_place, press_after, answer, extra):
        ks = jax.random.split(key, 6)
        cubes, tg, btn = self.slots("cube"), self.slots("target"), self.slots("button")
        nobj = self.scene.nobj
        xy = C.cell_layout(ks[0], GRID_X, GRID_Y, NT + NCUBE)
        n_cubes = jnp.where(difficulty == 0, 1, 3)
        pos = jnp.zeros((nobj, 3))
        pos = pos.at[tg].set(jnp.concatenate([xy[:NT], jnp.zeros((NT, 1))], -1))
        pos = pos.at[cubes].set(jnp.concatenate([xy[NT:], jnp.full((NCUBE, 1), 0.02)], -1))
        pos = pos.at[btn].set(jnp.append(C.button_xy(ks[1]), 0.0)[None])
        active = jnp.zeros(nobj, bool).at[cubes].set(jnp.arange(NCUBE) < n_cubes)
        active = active.at[tg].set(jnp.arange(NT) < n_targets).at[btn].set(True)
        color = jnp.full(nobj, -1, jnp.int32).at[cubes].set(C.distinct_colors(ks[2], NCUBE))
        yaw = jnp.zeros(nobj).at[cubes].set(jax.random.uniform(ks[3], (NCUBE,), minval=-0.4, maxval=0.4))
        other = (answer + jax.random.randint(ks[4], (), 1, n_targets)) % n_targets
        p = dict(seq=(seq + tg[0]).astype(jnp.int32), n_place=jnp.asarray(n_place, jnp.int32),
                 press_after=jnp.asarray(press_after, jnp.int32), answer=(tg[0] + answer).astype(jnp.int32),
                 swap=jnp.stack([tg[0] + answer, tg[0] + other]).astype(jnp.int32),
                 do_swap=difficulty == 2, n_targets=jnp.asarray(n_targets, jnp.int32), **extra)
        return self.new_episode(key, 0, difficulty, active, pos, yaw, color, 2, p)

    def init_memory(self, ep):
        return dict(picked=jnp.bool_(False))

    def demo_plan(self, ep):
        cube = int(self.slots("cube")[0])
        col = ep.obj_color[cube]
        items, valid = [], []
        for j in range(MAX_PLACE):
            on = j < ep.p["n_place"]
            items += [C.pick_by_slot(C.PICK_IDX, cube, idx=0, color=col),
                      C.pick_by_slot(C.PLACE_ON, ep.p["seq"][j], color=col),
                      C.pick_by_slot(C.PRESS, int(self.slots("button")[0]))]
            valid += [on, on, on & (ep.p["press_after"] == j + 1)]
        items.append(sg.home())
        valid.append(jnp.bool_(True))
        valid = jnp.stack(valid)
        order = jnp.argsort(jnp.where(valid, 0, 1) * 100 + jnp.arange(len(items)))   # stable compaction
        plan = jax.tree.map(lambda x: x[order][:self.demo_plan_len], sg.stack(items))
        return plan, jnp.sum(valid).astype(jnp.int32)

    def target_xy(self, ep, ts):
        """Live target positions [NT, 3] (hard: the swapped pair on its path)."""
        tg = self.slots("target")
        base_pos = ep.obj_pos[tg]
        a, b = ep.p["swap"][0] - tg[0], ep.p["swap"][1] - tg[0]
        qa, _, qb, _, _ = events.swap_paths(ts.t, SWAP_T0, SWAP_TICKS, base_pos[a], base_pos[b], 0.06)
        after = ts.t >= SWAP_T0 + SWAP_TICKS
        qa = jnp.where(after, base_pos[b], jnp.where(ts.t >= SWAP_T0, qa, base_pos[a]))
        qb = jnp.where(after, base_pos[a], jnp.where(ts.t >= SWAP_T0, qb, base_pos[b]))
        moved = base_pos.at[a].set(qa).at[b].set(qb)
        use = ep.p["do_swap"] & ~ts.in_demo
        return jnp.where(use, moved, base_pos)

    def events(self, ep, ts, obs):
        tg = self.slots("target")
        mocap = ep.obj_pos.at[tg].set(self.target_xy(ep, ts))
        return Live(jnp.zeros((self.scene.nobj, 6)), mocap, ep.geom_rgba)

    def swapping(self, ep, ts):
        return ep.p["do_swap"] & ~ts.in_demo & (ts.t < SWAP_T0 + SWAP_TICKS + 3)

    def progress(self, ep, ts, obs):
        cube = int(self.slots("cube")[0])
        tg = jnp.asarray(self.slots("target"))
        m = dict(ts.m)
        m["picked"] = m["picked"] | (~ts.in_demo & base.picked(obs, cube))
        tpos = obs.obj_pos[tg]
        rest = base.resting(obs, self.scene, cube)
        on = jax.vmap(lambda p: base.near_xy(obs.obj_pos[cube], p))(tpos) & ep.obj_active[tg]
        correct = on & (tg == ep.p["answer"])
        adv = jnp.where(ts.stage == 0, m["picked"], m["picked"] & rest & jnp.any(correct))
        wrong = m["picked"] & rest & jnp.any(on & (tg != ep.p["answer"])) & ~base.picked(obs, cube)
        return Progress(adv, wrong & (ts.stage >= 1), jnp.int32(self.reason_code("wrong_target")), m)

    def oracle(self, ep, ts, obs):
        cube = int(self.slots("cube")[0])
        col = ep.obj_color[cube]
        pick = C.pick_by_slot(C.PICK_IDX, cube, idx=0, color=col)
        place = C.pick_by_slot(C.PLACE_ON, ep.p["answer"], color=col)
        remain = C.pick_by_slot(C.REMAIN, -1)
        # re-pick when the cube slipped out of the gripper before it was placed
        holding = obs.grasped[cube]
        i = jnp.select([(ts.status != base.RUNNING) | self.swapping(ep, ts), (ts.stage == 0) | ~holding], [2, 0], 1)
        return C.select(i, [pick, place, remain])

    def tracked(self, ep):
        out = super().tracked(ep)
        for j in self.slots("target"):
            if bool(ep.obj_active[j]):
                out.append(Tracked(int(j), "target (flat purple disc)"))
        return out + [Tracked(int(self.slots("button")[0]), "button (red round button)")]
