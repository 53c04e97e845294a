"""PickHighlight (Reference): press the button, remember which cubes were highlighted.

Scene: 6 cube slots, 6 highlight patches (white target discs, r 5 cm, visual only), one
button beside the workspace (x = -0.10, y = +-0.32). Easy 3 cubes / 1 highlighted, medium 4 / 2, hard
6 / 3; cubes in random cells of a 3 x 4 grid (0.12-0.14 m apart, +-1 cm), distinct colours.
No demonstration. Live event: from 10 to 100 ticks after the first press a white patch lies
under each highlighted cube (mocap discs moved in under the cubes' current positions, parked
otherwise).
Task: press; then pick every highlighted cube (any order; z > 0.05 m and grasped), putting
each down (released, resting) before the next pick. Fail: picking a cube that was not
highlighted. Stages: press, pick, put down, pick, ... (2 x highlighted).
Instruction (RoboMME's, typo included): "first press the button, then pick up all cubes that
have been highlighteted with white areas on the table".
"""
import jax
import jax.numpy as jnp
import numpy as np

from envs.scene.builder import SceneSpec
from envs.tasks import base
from envs.tasks import cubes as C
from envs.tasks.base import Live, Progress, Task, Tracked

HL_START, HL_END = 10, 100


class PickHighlight(Task):
    name = "PickHighlight"
    short = "Pick HighL"
    suite = "Reference"
    spec = SceneSpec(cube=6, target=6, button=1)
    FAIL_REASONS = ("unhighlighted_cube",)

    def sample(self, key, difficulty):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        cubes, pats, btn = self.slots("cube"), self.slots("target"), self.slots("button")
        nobj = self.scene.nobj
        n = jnp.select([difficulty == 0, difficulty == 1], [3, 4], 6)
        nh = jnp.select([difficulty == 0, difficulty == 1], [1, 2], 3)
        xy = C.cell_layout(k1, [-0.20, -0.07, 0.06], [-0.20, -0.07, 0.07, 0.20], 6)
        active_c = jnp.arange(6) < n
        score = jnp.where(active_c, jax.random.uniform(k2, (6,)), 99.0)     # random highlighted subset
        hl = jnp.zeros(6, bool).at[jnp.argsort(score)[:3]].set(jnp.arange(3) < nh)
        pos = jnp.zeros((nobj, 3)).at[cubes].set(jnp.concatenate([xy, jnp.full((6, 1), 0.02)], -1))
        pos = pos.at[btn].set(jnp.append(C.button_xy(k3), 0.0)[None])
        active = jnp.zeros(nobj, bool).at[cubes].set(active_c).at[btn].set(True)
        color = jnp.full(nobj, -1, jnp.int32).at[cubes].set(C.distinct_colors(k4, 6))
        color = color.at[pats].set(base.vocab.COLORS.index("white"))
        yaw = jnp.zeros(nobj).at[cubes].set(jax.random.uniform(k4, (6,), minval=-0.4, maxval=0.4))
        p = dict(highlight=hl, n_highlight=nh.astype(jnp.int32))
        return self.new_episode(key, 0, difficulty, active, pos, yaw, color, 2 * nh, p)

    def init_memory(self, ep):
        return dict(press_t=jnp.int32(-1), picked=jnp.zeros(6, bool), last=jnp.int32(0))

    def window(self, ts):
        pt = ts.m["press_t"]
        return (pt >= 0) & (ts.t >= pt + HL_START) & (ts.t < pt + HL_END)

    def events(self, ep, ts, obs):
        cubes, pats = self.slots("cube"), self.slots("target")
        show = self.window(ts) & ep.p["highlight"]
        xy = obs.obj_pos[cubes].at[:, 2].set(0.0)
        park = jnp.asarray(self.scene.park_pos)[pats]
        mocap = ep.obj_pos.at[pats].set(jnp.where(show[:, None], xy, park))
        return Live(jnp.zeros((self.scene.nobj, 6)), mocap, ep.geom_rgba)

    def progress(self, ep, ts, obs):
        cubes = jnp.asarray(self.slots("cube"))
        m = dict(ts.m)
        m["press_t"] = jnp.where((m["press_t"] < 0) & base.pressed(obs, 0), ts.t, m["press_t"])
        k = ts.stage
        hl = ep.p["highlight"]
        act = ep.obj_active[cubes]
        up = jax.vmap(lambda c: base.picked(obs, c))(cubes) & act
        new = up & hl & ~m["picked"]
        pick_stage = (k % 2 == 1)
        adv_pick = pick_stage & jnp.any(new)
        m["last"] = jnp.where(adv_pick, jnp.argmax(new), m["last"]).astype(jnp.int32)
        m["picked"] = m["picked"] | (new & adv_pick)
        adv = jnp.select([k == 0, pick_stage], [m["press_t"] >= 0, adv_pick],
                         base.resting(obs, self.scene, cubes[m["last"]]))
        fail = jnp.any(up & ~hl)
        return Progress(adv, fail, jnp.int32(self.reason_code("unhighlighted_cube")), m)

    def oracle(self, ep, ts, obs):
        cubes = self.slots("cube")
        k = ts.stage
        todo = ep.p["highlight"] & ~ts.m["picked"]
        nxt = jnp.argmax(todo)
        n_done = jnp.sum(ts.m["picked"])
        press = C.pick_by_slot(C.PRESS, int(self.slots("button")[0]))
        pick = C.pick_by_slot(C.PICK_HIGHLIGHT, cubes[0] + nxt, idx=C.ordinal_slot(n_done + 1),
                              color=ep.obj_color[cubes[0] + nxt])
        put = C.pick_by_slot(C.PUT_DOWN_CUBE, -1)
        remain = C.pick_by_slot(C.REMAIN, -1)
        waiting = (ts.m["press_t"] >= 0) & (ts.t < ts.m["press_t"] + HL_END)
        i = jnp.select([ts.status != base.RUNNING, k == 0, waiting, k % 2 == 1], [3, 0, 3, 1], 2)
        return C.select(i, [press, pick, put, remain])

    def instruction(self, ep):
        return ("first press the button, then pick up all cubes that have been highlighteted with white "
                "areas on the table")

    def tracked(self, ep):
        out = super().tracked(ep)
        b = int(self.slots("button")[0])
        return out + [Tracked(b, "button (red round button)")]


TASK = PickHighlight()
