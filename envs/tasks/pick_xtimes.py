"""PickXtimes (Counting): pick the named cube and place it on the target N times, then press.

Scene (capacities): 3 cubes, 1 purple target disc, 1 button. Easy: 1 cube, N = 1-3;
medium: 3 cubes (distinct colours), N = 1-3; hard: 3 cubes, N = 4-5. Cube 0 is the named
one. Layout: cubes >= 9 cm apart, the target >= 11 cm from every cube and the button
>= 12 cm from everything, all inside the camera-visible workspace; cube yaw +-0.6 rad.
No demonstration, no live events.

Sub-checks, in order (2N + 1 stages): for n = 1..N: picked (cube 0 grasped and z > 5 cm),
then placed on the target (within 5 cm, released, resting); finally the button pressed
(depth > 5 mm). Failures: any other cube picked (``wrong_cube``); the button pressed before
the N-th placement (``early_press``); a pick after the N-th placement (``too_many``).

Oracle: "pick up the {c} cube at <> for the {nth} time" / "place the {c} cube onto the
target at <>" / "press the button at <> to stop"; while the cube, just released, is still
settling near the target it says "remain static"; if it was dropped elsewhere, it repeats
the current pick (same ordinal).
Instruction: "pick up the {c} cube and place it on the target, repeating this action
{n} times, then press the button to stop" (n as a word, "one time" for 1).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.scene.builder import SceneSpec
from envs.tasks import base, perceptual
from envs.tasks import subgoal as sg
from envs.tasks.base import Progress, Task

PICK = "pick up the {color} cube at <> for the {nth} time"
PLACE = "place the {color} cube onto the target at <>"
PRESS_STOP = "press the button at <> to stop"
REMAIN = "remain static"


class PickXtimes(Task):
    name = "PickXtimes"
    short = "Pick Xtimes"
    suite = "Counting"
    spec = SceneSpec(cube=3, target=1, button=1)
    FAIL_REASONS = ("wrong_cube", "early_press", "too_many")

    def sample(self, key, difficulty):
        scene = self.scene
        cubes, target, button = self.slots("cube"), self.slots("target")[0], self.slots("button")[0]
        k_n, k_col, k_lay, k_yaw = jax.random.split(key, 4)
        n_lo = jnp.where(difficulty == 2, 4, 1)
        n_hi = jnp.where(difficulty == 2, 5, 3)
        n_rep = jax.random.randint(k_n, (), n_lo, n_hi + 1)
        n_cubes = jnp.where(difficulty == 0, 1, 3)
        cols = jnp.asarray(perceptual.CUBE_PALETTE)[jax.random.permutation(k_col, len(perceptual.CUBE_PALETTE))[:3]]
        lo, hi = (base.WORKSPACE_X[0] + 0.02, base.WORKSPACE_Y[0] + 0.04), (base.WORKSPACE_X[1] - 0.02,
                                                                             base.WORKSPACE_Y[1] - 0.04)
        # order: target, button, cubes (clearances: the new object's own radius)
        xy = perceptual.sample_layout(k_lay, 5, lo, hi, jnp.array([0.0, 0.13, 0.11, 0.09, 0.09]))
        nobj = scene.nobj
        pos = jnp.zeros((nobj, 3))
        pos = pos.at[target].set(perceptual.with_z(xy[0], 0.0)).at[button].set(perceptual.with_z(xy[1], 0.0))
        pos = pos.at[cubes].set(perceptual.with_z(xy[2:], 0.02))
        yaw = jnp.zeros(nobj).at[cubes].set(jax.random.uniform(k_yaw, (3,), minval=-0.6, maxval=0.6))
        active = jnp.zeros(nobj, bool).at[target].set(True).at[button].set(True)
        active = active.at[cubes].set(jnp.arange(3) < n_cubes)
        color = jnp.full(nobj, -1, jnp.int32).at[cubes].set(cols).at[target].set(perceptual.colour_index("purple"))
        p = dict(n_rep=n_rep.astype(jnp.int32))
        return self.new_episode(key, 0, difficulty, active, pos, yaw, color, 2 * n_rep + 1, p)

    def init_memory(self, ep):
        return dict(was_picked=jnp.bool_(False), picks=jnp.int32(0))

    def progress(self, ep, ts, obs):
        scene = self.scene
        cubes, target = self.slots("cube"), self.slots("target")[0]
        c0 = cubes[0]
        n = ep.p["n_rep"]
        s = ts.stage
        m = dict(ts.m)
        now = base.picked(obs, c0)
        new_pick = perceptual.rising(now, m["was_picked"])
        m["was_picked"] = now
        m["picks"] = m["picks"] + new_pick.astype(jnp.int32)
        on_target = base.placed_on(obs, scene, c0, obs.obj_pos[target])
        press = perceptual.any_pressed(obs)
        adv = jnp.where(s < 2 * n, jnp.where(s % 2 == 0, now, on_target), press)
        wrong = perceptual.any_other_picked(obs, ep.obj_active & (jnp.arange(scene.nobj) >= cubes[0])
                                            & (jnp.arange(scene.nobj) <= cubes[-1]), c0)
        early = press & (s < 2 * n)
        too_many = new_pick & (s >= 2 * n)
        fail = wrong | early | too_many
        reason = jnp.select([wrong, early, too_many],
                            [self.reason_code("wrong_cube"), self.reason_code("early_press"),
                             self.reason_code("too_many")], 0)
        return Progress(adv, fail, reason.astype(jnp.int32), m)

    def oracle(self, ep, ts, obs):
        cubes, target, button = self.slots("cube"), self.slots("target")[0], self.slots("button")[0]
        c0 = cubes[0]
        n = ep.p["n_rep"]
        s = ts.stage
        color = ep.obj_color[c0]
        nth = jnp.minimum(s // 2, len(base.vocab.ORDINALS) - 1)
        held = perceptual.holding(obs, c0)
        settling = base.near_xy(obs.obj_pos[c0], obs.obj_pos[target]) & ~held
        subs = [sg.by_template(PICK, obj=(c0, -1), color=color, nth=nth),
                sg.by_template(PLACE, obj=(target, -1), color=color),
                sg.by_template(PRESS_STOP, obj=(button, -1)),
                sg.by_template(REMAIN)]
        odd = s % 2 == 1
        i = jnp.select([s >= 2 * n, odd & held, odd & settling, odd, ts.status != base.RUNNING],
                       [2, 1, 3, 0, 3], 0)
        i = jnp.where(ts.status != base.RUNNING, 3, i)
        return jax.tree.map(lambda *xs: jnp.stack(xs)[i], *subs)

    def instruction(self, ep):  # host
        c = base.color_name(ep.obj_color[self.slots("cube")[0]])
        n = int(ep.p["n_rep"])
        return (f"pick up the {c} cube and place it on the target, repeating this action "
                f"{perceptual.TIMES_WORDS[n]}, then press the button to stop")

    def tracked(self, ep):  # host
        out = super().tracked(ep)
        out.append(base.Tracked(int(self.slots("target")[0]), "purple target (flat purple disc)"))
        out.append(base.Tracked(int(self.slots("button")[0]), "button (red button)"))
        return out


TASK = PickXtimes()
