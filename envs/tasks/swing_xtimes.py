"""SwingXtimes (Counting): carry the named cube right-left N times, put it down, press.

Scene (capacities): 3 cubes, 2 grey targets, 1 button. "Right" / "left" are in the robot's
frame (right = -y, left = +y; see ``envs.tasks.perceptual``): the right-side target sits at
y in [-0.20, -0.14], the left one at y in [0.14, 0.20], both at x in [-0.16, -0.04]. Cubes
(easy 1, medium 2, hard 3; distinct colours, cube 0 the named one) lie between and in front
of them, >= 9 cm apart and >= 9 cm from the targets; the button >= 12 cm from everything.
N: easy 1-3, medium 1-2, hard 3. No demonstration, no live events.

A *swing arrival* is cube 0 grasped, within 3 cm (xy) of a target's centre and below
z = 0.12 m, at the other target than the previous arrival (re-entering the same side is no
new swing, so a flickering contact cannot count twice). Sub-checks (2N + 3 stages): picked (grasped, z > 5 cm); for
n = 1..N an arrival at the right target then one at the left target (an arrival at the
other target does not advance but still counts as a swing); put down (released, resting on
the table); the button pressed. Failures: more than 2N arrivals (``too_many_swings``),
another cube picked (``wrong_cube``), the button pressed before the put-down
(``early_press``).

Oracle: "pick up the first {c} cube at <>", "move to the top of the right-side target at <>
for the {nth} time" / "...left-side...", "put down the cube", "press the button at <> to
stop" (a dropped cube is picked again).
Instruction: "pick up the {c} cube, move it to the top of the right-side target, then move it
to the top of the left-side target, repeating this back-and-forth motion {n} times, finally
press the button to stop".
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.scene.builder import SceneSpec
from envs.tasks import base, perceptual
from envs.tasks import subgoal as sg
from envs.tasks.base import Progress, Task

PICK = "pick up the {idx} {color} cube at <>"
MOVE_TOP = "move to the top of the {side}-side target at <> for the {nth} time"
PUT_DOWN = "put down the cube"
PRESS_STOP = "press the button at <> to stop"
ABOVE_XY, ABOVE_Z = 0.03, 0.12


class SwingXtimes(Task):
    name = "SwingXtimes"
    short = "Swing Xtimes"
    suite = "Counting"
    spec = SceneSpec(cube=3, target=2, button=1)
    FAIL_REASONS = ("too_many_swings", "wrong_cube", "early_press")

    def sample(self, key, difficulty):
        scene = self.scene
        cubes, targets, button = self.slots("cube"), self.slots("target"), self.slots("button")[0]
        k_n, k_col, k_t, k_lay, k_yaw = jax.random.split(key, 5)
        n_rep = jnp.select([difficulty == 0, difficulty == 1],
                           [jax.random.randint(k_n, (), 1, 4), jax.random.randint(k_n, (), 1, 3)], 3)
        n_cubes = difficulty + 1
        cols = jnp.asarray(perceptual.CUBE_PALETTE)[jax.random.permutation(k_col, len(perceptual.CUBE_PALETTE))[:3]]
        kt1, kt2 = jax.random.split(k_t)
        right = jax.random.uniform(kt1, (2,), minval=jnp.array([-0.16, -0.20]), maxval=jnp.array([-0.04, -0.14]))
        left = jax.random.uniform(kt2, (2,), minval=jnp.array([-0.16, 0.14]), maxval=jnp.array([-0.04, 0.20]))
        fixed = jnp.stack([right, left])
        # button first (clear of targets), then the cubes (clear of targets and button)
        bxy = perceptual.sample_layout(jax.random.fold_in(k_lay, 0), 1, (-0.22, -0.24), (0.08, 0.24), 0.0,
                                       fixed, jnp.array([0.13, 0.13]))
        fixed2 = jnp.concatenate([fixed, bxy])
        cxy = perceptual.sample_layout(jax.random.fold_in(k_lay, 1), 3, (-0.20, -0.12), (0.06, 0.12), 0.09,
                                       fixed2, jnp.array([0.09, 0.09, 0.11]))
        nobj = scene.nobj
        pos = jnp.zeros((nobj, 3)).at[targets].set(perceptual.with_z(fixed, 0.0))
        pos = pos.at[button].set(perceptual.with_z(bxy[0], 0.0)).at[cubes].set(perceptual.with_z(cxy, 0.02))
        yaw = jnp.zeros(nobj).at[cubes].set(jax.random.uniform(k_yaw, (3,), minval=-0.6, maxval=0.6))
        active = jnp.zeros(nobj, bool).at[targets].set(True).at[button].set(True)
        active = active.at[cubes].set(jnp.arange(3) < n_cubes)
        color = jnp.full(nobj, -1, jnp.int32).at[cubes].set(cols).at[targets].set(perceptual.colour_index("grey"))
        p = dict(n_rep=n_rep.astype(jnp.int32))
        return self.new_episode(key, 0, difficulty, active, pos, yaw, color, 2 * n_rep + 3, p)

    def init_memory(self, ep):
        return dict(last=jnp.int32(-1), swings=jnp.int32(0))

    def _above(self, obs, c0):
        targets = self.slots("target")
        near = jnp.linalg.norm(obs.obj_pos[targets, :2] - obs.obj_pos[c0, :2], axis=-1) < ABOVE_XY
        return near & obs.grasped[c0] & (obs.obj_pos[c0, 2] < ABOVE_Z)        # [right, left]

    def progress(self, ep, ts, obs):
        scene = self.scene
        cubes = self.slots("cube")
        c0 = cubes[0]
        n = ep.p["n_rep"]
        s = ts.stage
        m = dict(ts.m)
        at = self._above(obs, c0)
        arrive = at & (jnp.arange(2) != m["last"])      # alternation: re-entering the same side is no swing
        side = jnp.where(arrive[0], 0, jnp.where(arrive[1], 1, m["last"]))
        m["last"] = side.astype(jnp.int32)
        m["swings"] = m["swings"] + jnp.any(arrive).astype(jnp.int32)
        want = jnp.where(s % 2 == 1, 0, 1)                 # stage 1, 3, .. right; 2, 4, .. left
        press = perceptual.any_pressed(obs)
        adv = jnp.select([s == 0, s <= 2 * n, s == 2 * n + 1],
                         [base.picked(obs, c0), arrive[want], base.resting(obs, scene, c0)], press)
        cube_mask = ep.obj_active & (jnp.arange(scene.nobj) >= cubes[0]) & (jnp.arange(scene.nobj) <= cubes[-1])
        wrong = perceptual.any_other_picked(obs, cube_mask, c0)
        too_many = m["swings"] > 2 * n
        early = press & (s < 2 * n + 2)
        fail = wrong | too_many | early
        reason = jnp.select([too_many, wrong, early], [self.reason_code("too_many_swings"),
                                                       self.reason_code("wrong_cube"),
                                                       self.reason_code("early_press")], 0)
        return Progress(adv, fail, reason.astype(jnp.int32), m)

    def oracle(self, ep, ts, obs):
        cubes, targets, button = self.slots("cube"), self.slots("target"), self.slots("button")[0]
        c0 = cubes[0]
        n = ep.p["n_rep"]
        s = ts.stage
        color = ep.obj_color[c0]
        nth = jnp.clip((s + 1) // 2 - 1, 0, len(base.vocab.ORDINALS) - 1)
        held = perceptual.holding(obs, c0)
        subs = [sg.by_template(PICK, obj=(c0, -1), idx="first", color=color),
                sg.by_template(MOVE_TOP, obj=(targets[0], -1), side="right", nth=nth),
                sg.by_template(MOVE_TOP, obj=(targets[1], -1), side="left", nth=nth),
                sg.by_template(PUT_DOWN),
                sg.by_template(PRESS_STOP, obj=(button, -1)),
                sg.by_template("remain static")]
        swinging = (s >= 1) & (s <= 2 * n)
        i = jnp.select([s == 0, swinging & ~held, swinging & (s % 2 == 1), swinging,
                        (s == 2 * n + 1) & held, s == 2 * n + 1],
                       [0, 0, 1, 2, 3, 5], 4)
        i = jnp.where(ts.status != base.RUNNING, 5, i)
        return jax.tree.map(lambda *xs: jnp.stack(xs)[i], *subs)

    def instruction(self, ep):  # host
        c = base.color_name(ep.obj_color[self.slots("cube")[0]])
        n = int(ep.p["n_rep"])
        return (f"pick up the {c} cube, move it to the top of the right-side target, then move it to the top "
                f"of the left-side target, repeating this back-and-forth motion {perceptual.TIMES_WORDS[n]}, "
                f"finally press the button to stop")

    def tracked(self, ep):  # host
        t = self.slots("target")
        return super().tracked(ep) + [base.Tracked(int(t[0]), "right-side target (flat grey disc)"),
                                      base.Tracked(int(t[1]), "left-side target (flat grey disc)"),
                                      base.Tracked(int(self.slots("button")[0]), "button (red button)")]


TASK = SwingXtimes()
