"""VideoRepick (Reference): re-pick the cube the demonstration robot picked, N times.

Scene: 15 cube slots in a 3 x 5 grid of cells (0.10-0.11 m apart, +-1 cm) and a button
beside the workspace. Easy/medium 3 cubes of one random colour; hard 15 cubes, 5 of each of
3 colours. N = 1-3 (uniform).
Demonstration (330 ticks): the robot picks the target cube, puts it down and goes home
(scripted executor, privileged plan); 3 ticks after it is back, cube pairs swap places
(easy 1-2 swaps, medium 2-3, hard 1; the first swap always involves the target): both
cubes rise (7 cm / 13 cm, passing one above the other), move and come down in 50 ticks
(PD wrenches).
Task: N times (pick the target: z > 0.05 m and grasped; put it down: released, resting),
then press the button. Fail: picking any other cube, or pressing before the N put-downs.
Instruction: "watch the video carefully, then repeatedly pick up and put down the same block
that was previously picked up for {N} times, finally put it down and press the button to
stop" (N as a word: one, two, three).
"""
import jax
import jax.numpy as jnp
import numpy as np

from envs.scene.builder import SceneSpec
from envs.tasks import base, events
from envs.tasks import cubes as C
from envs.tasks import subgoal as sg
from envs.tasks.base import Live, Progress, Task, Tracked

NC = 15
MAX_SWAPS = 3
GRID_X, GRID_Y = [-0.20, -0.09, 0.02], [-0.22, -0.11, 0.0, 0.11, 0.22]


class VideoRepick(Task):
    name = "VideoRepick"
    short = "Video Repick"
    suite = "Reference"
    spec = SceneSpec(cube=NC, button=1)
    demo_steps = 330
    demo_plan_len = 3
    FAIL_REASONS = ("wrong_cube", "early_press")

    def sample(self, key, difficulty):
        ks = jax.random.split(key, 8)
        cubes, btn = self.slots("cube"), self.slots("button")
        nobj = self.scene.nobj
        hard = difficulty == 2
        n = jnp.where(hard, NC, 3)
        xy = C.cell_layout(ks[0], GRID_X, GRID_Y, NC)
        cols = C.distinct_colors(ks[1], 3)
        color_c = jnp.where(hard, cols[jnp.arange(NC) % 3], cols[0])
        active_c = jnp.arange(NC) < n
        target = jax.random.randint(ks[2], (), 0, n)
        n_swaps = jnp.select([difficulty == 0, difficulty == 1],
                             [jax.random.randint(ks[3], (), 1, 3), jax.random.randint(ks[3], (), 2, 4)], 1)
        # swap pairs (first involves the target) and the cube positions before each swap
        pos = jnp.concatenate([xy, jnp.full((NC, 1), 0.02)], -1)
        pairs, stages = [], [pos]
        for s in range(MAX_SWAPS):
            k = jax.random.fold_in(ks[4], s)
            a = jnp.where(s == 0, target, jax.random.randint(jax.random.fold_in(k, 0), (), 0, n))
            b = (a + jax.random.randint(jax.random.fold_in(k, 1), (), 1, n)) % n
            pairs.append(jnp.stack([a, b]))
            pos = jnp.where(s < n_swaps, pos.at[a].set(pos[b]).at[b].set(pos[a]), pos)
            stages.append(pos)
        N = jax.random.randint(ks[5], (), 1, 4)
        opos = jnp.zeros((nobj, 3)).at[cubes].set(stages[0])
        opos = opos.at[btn].set(jnp.append(C.button_xy(ks[6]), 0.0)[None])
        active = jnp.zeros(nobj, bool).at[cubes].set(active_c).at[btn].set(True)
        color = jnp.full(nobj, -1, jnp.int32).at[cubes].set(color_c)
        yaw = jnp.zeros(nobj).at[cubes].set(jax.random.uniform(ks[7], (NC,), minval=-0.4, maxval=0.4))
        p = dict(target=(cubes[0] + target).astype(jnp.int32), N=N.astype(jnp.int32), n_swaps=n_swaps.astype(jnp.int32),
                 pairs=(jnp.stack(pairs) + cubes[0]).astype(jnp.int32), stage_pos=jnp.stack(stages))
        return self.new_episode(key, 0, difficulty, active, opos, yaw, color, 2 * N + 1, p)

    def init_memory(self, ep):
        return dict(picked_demo=jnp.bool_(False), swap_t0=jnp.int32(10 ** 6), press_t=jnp.int32(-1))

    def demo_plan(self, ep):
        tgt = ep.p["target"]
        col = ep.obj_color[tgt]
        plan = [C.pick_by_slot(C.PICK_IDX, tgt, idx=0, color=col), C.pick_by_slot(C.PUT_DOWN_CUBE, -1), sg.home()]
        return sg.stack(plan), jnp.int32(3)

    def demo_finished(self, ep, ts, obs):
        return ts.demo_t >= ts.m["swap_t0"] + C.CUBE_SWAP_TICKS * ep.p["n_swaps"] + 6

    def events(self, ep, ts, obs):
        scene = self.scene
        cubes = jnp.asarray(self.slots("cube"))
        c0 = int(self.slots("cube")[0])
        u = ts.demo_t - ts.m["swap_t0"]
        s = jnp.clip(u // C.CUBE_SWAP_TICKS, 0, MAX_SWAPS - 1)
        in_swap = ts.in_demo & (u >= 0) & (u < C.CUBE_SWAP_TICKS * ep.p["n_swaps"])
        a, b = ep.p["pairs"][s, 0], ep.p["pairs"][s, 1]
        start = ep.p["stage_pos"][s]
        qa, va, qb, vb, _ = C.cube_swap_refs(ts.demo_t, ts.m["swap_t0"] + s * C.CUBE_SWAP_TICKS,
                                             start[a - c0], start[b - c0])
        nobj = scene.nobj
        ref = jnp.zeros((nobj, 3)).at[a].set(qa).at[b].set(qb)
        vel = jnp.zeros((nobj, 3)).at[a].set(va).at[b].set(vb)
        on = jnp.zeros(nobj, bool).at[a].set(in_swap).at[b].set(in_swap)
        from envs.tasks.geometry import quat_yaw
        yaw = quat_yaw(obs.obj_quat)
        return Live(events.pd_wrench(scene, obs, on, ref, vel, yaw), ep.obj_pos, ep.geom_rgba)

    def progress(self, ep, ts, obs):
        cubes = jnp.asarray(self.slots("cube"))
        tgt = ep.p["target"]
        m = dict(ts.m)
        # demonstration book-keeping: swaps start once the robot is back home
        m["picked_demo"] = m["picked_demo"] | (ts.in_demo & base.picked(obs, tgt))
        home = obs.tcp_pos[2] > 0.40
        start = ts.in_demo & m["picked_demo"] & base.resting(obs, self.scene, tgt) & home & (m["swap_t0"] >= 10 ** 6)
        m["swap_t0"] = jnp.where(start, ts.demo_t + 3, m["swap_t0"])
        pressed = base.pressed(obs, 0)
        k = ts.stage
        last = k == 2 * ep.p["N"]
        adv = jnp.select([last, k % 2 == 0], [pressed, base.picked(obs, tgt)], base.resting(obs, self.scene, tgt))
        up = jax.vmap(lambda c: base.picked(obs, c))(cubes) & ep.obj_active[cubes]
        wrong = jnp.any(up & (cubes != tgt))
        early = pressed & ~last
        reason = jnp.where(wrong, self.reason_code("wrong_cube"), self.reason_code("early_press"))
        return Progress(adv, wrong | early, reason.astype(jnp.int32), m)

    def oracle(self, ep, ts, obs):
        tgt = ep.p["target"]
        k = ts.stage
        pick = C.pick_by_slot(C.PICK_CORRECT, tgt, nth=C.ordinal_slot(k // 2 + 1))
        put = C.pick_by_slot(C.PUT_DOWN_CUBE, -1)
        press = C.pick_by_slot(C.PRESS_STOP, int(self.slots("button")[0]))
        remain = C.pick_by_slot(C.REMAIN, -1)
        i = jnp.select([ts.status != base.RUNNING, k == 2 * ep.p["N"], k % 2 == 0], [3, 2, 0], 1)
        return C.select(i, [pick, put, press, remain])

    def instruction(self, ep):
        n = C.number_word(int(ep.p["N"]))
        return ("watch the video carefully, then repeatedly pick up and put down the same block that was "
                f"previously picked up for {n} times, finally put it down and press the button to stop")

    def tracked(self, ep):
        return super().tracked(ep) + [Tracked(int(self.slots("button")[0]), "button (red round button)")]

    def scheduled_events(self, ep, T):
        return []


TASK = VideoRepick()
