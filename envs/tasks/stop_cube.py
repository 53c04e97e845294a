"""StopCube (Counting): press the button so the sliding cube stops at its k-th arrival.

Scene (capacities): 1 cube, 1 target disc, 1 button. A 0.6 m line through the centre c
(x in [-0.10, -0.06], |y| <= 0.03), along the robot's left-right axis rotated by up to +-30
degrees; the target sits on the line at s_t in [-0.12, 0.12] from c. The button is at
(-0.22, 0.0) +- 1 cm, between the robot and the line (>= 12 cm from it at any rotation, so
the sliding cube never reaches it), and the press takes about the same time in every episode. Difficulty sets the pass time (one end to the other):
easy 120, medium 80, hard 60 control steps; k = 2-5 in every variant. No demonstration.

Live event: from the first rollout tick the cube slides along the line (triangle wave
between the ends, starting at a random end) driven by a PD wrench with gravity
compensation and attitude hold (``envs.tasks.events.pd_wrench``: a magnetic-drive-like
slide). The first press switches the drive off for good; table friction then stops the
cube within a few millimetres.

An *arrival* is the rising edge of |s - s_t| < 3 cube half-sizes (6 cm) along the line.
Sub-check (1 stage): the cube at rest (< 1 cm/s) within 6 cm of the target, after a press
made during the k-th arrival. Failures: a press outside the 6 cm window or during another
arrival (``off_target``); the k-th arrival ending without a press (``late_press``).

Oracle: the press is timed by the task, as RoboMME's ground-truth subgoals are. Until the press
the oracle defers (the empty subgoal): the executor's privileged expert (``expert``) then runs
"remain static" steps of ``REMAIN_TICKS`` and asks again after each, and "press the button at <>
to stop" from the tick the press must start. A planner's decisions come only at step boundaries
(a "remain static" step has no terminating event: ~30 ticks each), too coarse for the arrival
window (12 ticks wide at 60-tick passes): handing "remain static" blocks over from the planner
pressed late (``late_press``). The start time is the k-th centre crossing minus the press
duration of the scripted executor from its home pose (``PRESS_LEAD`` ticks, measured; see
docs/TASKS_RESULTS.md), with the dwell of a "remain static" step split evenly around it.
Instruction: "press the button to stop the cube just as it reaches the target for the
{k-th ordinal} time".
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.scene import objects
from envs.scene.builder import SceneSpec
from envs.tasks import base, events, perceptual
from envs.tasks import subgoal as sg
from envs.tasks.base import Live, Progress, Task

HALF_LINE = 0.3
WINDOW = 3 * objects.CUBE_HALF
PASS_TICKS = (120, 80, 60)
BUTTON_XY = (-0.22, 0.0)
PRESS_LEAD = 39           # ticks from issuing the press (arm at home) to depth > 5 mm
REMAIN_TICKS = 12         # a "remain static" step of the scripted executor lasts this long
PRESS_STOP = "press the button at <> to stop"


def slide_ref(t, pass_ticks, direction):
    """Signed position s (m, along the line) and speed (m/s) of the cube at tick t."""
    tt = jnp.asarray(t, jnp.float32)
    P = jnp.asarray(pass_ticks, jnp.float32)
    ph = (tt / P) % 2.0
    s = jnp.where(ph < 1.0, -HALF_LINE + 2 * HALF_LINE * ph, HALF_LINE - 2 * HALF_LINE * (ph - 1.0))
    v = jnp.where(ph < 1.0, 1.0, -1.0) * 2 * HALF_LINE / (P * base.DT)
    return s * direction, v * direction


def arrival_tick(k, s_t, pass_ticks, direction):
    """Tick at which the reference crosses the target centre for the k-th time (k >= 1)."""
    j = k - 1
    st = s_t * direction                               # in the frame where the slide starts at -H
    fwd = (st + HALF_LINE) / (2 * HALF_LINE)
    frac = jnp.where(j % 2 == 0, fwd, 1.0 - fwd)
    return (j + frac) * pass_ticks


class StopCube(Task):
    name = "StopCube"
    short = "Stop Cube"
    suite = "Counting"
    spec = SceneSpec(cube=1, target=1, button=1)
    FAIL_REASONS = ("off_target", "late_press")

    def sample(self, key, difficulty):
        scene = self.scene
        cube, target, button = self.slots("cube")[0], self.slots("target")[0], self.slots("button")[0]
        ks = jax.random.split(key, 6)
        c = jax.random.uniform(ks[0], (2,), minval=jnp.array([-0.10, -0.03]), maxval=jnp.array([-0.06, 0.03]))
        th = jax.random.uniform(ks[1], (), minval=-jnp.pi / 6, maxval=jnp.pi / 6)
        u = jnp.stack([-jnp.sin(th), jnp.cos(th)])
        s_t = jax.random.uniform(ks[2], (), minval=-0.12, maxval=0.12)
        k = jax.random.randint(ks[3], (), 2, 6)
        direction = jnp.where(jax.random.bernoulli(ks[4]), 1.0, -1.0)
        pass_ticks = jnp.asarray(PASS_TICKS)[difficulty]
        bxy = jnp.asarray(BUTTON_XY) + jax.random.uniform(ks[5], (2,), minval=-0.01, maxval=0.01)
        s0, _ = slide_ref(0, pass_ticks, direction)
        nobj = scene.nobj
        pos = jnp.zeros((nobj, 3)).at[cube].set(perceptual.with_z(c + u * s0, objects.CUBE_HALF))
        pos = pos.at[target].set(perceptual.with_z(c + u * s_t, 0.0)).at[button].set(perceptual.with_z(bxy, 0.0))
        yaw = jnp.zeros(nobj).at[cube].set(th)
        active = jnp.zeros(nobj, bool).at[jnp.array([cube, target, button])].set(True)
        color = jnp.full(nobj, -1, jnp.int32).at[cube].set(perceptual.colour_index("red"))
        color = color.at[target].set(perceptual.colour_index("purple"))
        p = dict(centre=c, u=u, yaw=th, s_t=s_t, k=k.astype(jnp.int32), direction=direction,
                 pass_ticks=pass_ticks.astype(jnp.int32))
        return self.new_episode(key, 0, difficulty, active, pos, yaw, color, 1, p)

    def init_memory(self, ep):
        return dict(in_win=jnp.bool_(False), arrivals=jnp.int32(0), press_t=jnp.int32(-1),
                    press_ok=jnp.bool_(False))

    def _s(self, ep, obs):
        cube = self.slots("cube")[0]
        return jnp.dot(obs.obj_pos[cube, :2] - ep.p["centre"], ep.p["u"])

    def events(self, ep, ts, obs):
        scene = self.scene
        cube = self.slots("cube")[0]
        s, v = slide_ref(ts.t + 1, ep.p["pass_ticks"], ep.p["direction"])
        ref = perceptual.with_z(ep.p["centre"] + ep.p["u"] * s, objects.CUBE_HALF)
        vref = perceptual.with_z(ep.p["u"] * v, 0.0)
        nobj = scene.nobj
        on = jnp.zeros(nobj, bool).at[cube].set(~ts.in_demo & (ts.m["press_t"] < 0))
        wrench = events.pd_wrench(scene, obs, on, jnp.zeros((nobj, 3)).at[cube].set(ref),
                                  jnp.zeros((nobj, 3)).at[cube].set(vref), jnp.full((nobj,), ep.p["yaw"]))
        return Live(wrench, ep.obj_pos, ep.geom_rgba)

    def progress(self, ep, ts, obs):
        cube = self.slots("cube")[0]
        m = dict(ts.m)
        in_win = jnp.abs(self._s(ep, obs) - ep.p["s_t"]) < WINDOW
        arrive = perceptual.rising(in_win, m["in_win"])
        left_win = m["in_win"] & ~in_win
        m["in_win"] = in_win
        m["arrivals"] = m["arrivals"] + arrive.astype(jnp.int32)
        k = ep.p["k"]
        first_press = perceptual.any_pressed(obs) & (m["press_t"] < 0)
        ok_now = in_win & (m["arrivals"] == k)
        m["press_ok"] = jnp.where(first_press, ok_now, m["press_ok"])
        m["press_t"] = jnp.where(first_press, ts.t, m["press_t"])
        pressed = m["press_t"] >= 0
        off = first_press & ~ok_now
        late = ~pressed & ((m["arrivals"] > k) | (left_win & (m["arrivals"] == k)))
        still = jnp.linalg.norm(obs.obj_vel[cube, :3]) < 0.01
        on_target = jnp.linalg.norm(obs.obj_pos[cube, :2] - obs.obj_pos[self.slots("target")[0], :2]) < WINDOW
        adv = pressed & m["press_ok"] & still & on_target
        fail = off | late
        reason = jnp.where(off, self.reason_code("off_target"), self.reason_code("late_press"))
        return Progress(adv, fail, reason.astype(jnp.int32), m)

    def press_tick(self, ep):
        """Tick at which the oracle starts the press."""
        t_c = arrival_tick(ep.p["k"], ep.p["s_t"], ep.p["pass_ticks"], ep.p["direction"])
        return t_c - PRESS_LEAD - REMAIN_TICKS / 2

    def oracle(self, ep, ts, obs):
        """Defers (the empty subgoal) until the press is made: ``expert`` times it."""
        waiting = (ts.m["press_t"] < 0) & (ts.status == base.RUNNING)
        subs = [sg.by_template("remain static"), sg.empty()]
        return jax.tree.map(lambda *xs: jnp.stack(xs)[waiting.astype(jnp.int32)], *subs)

    def expert(self, ep, ts, obs):
        button = self.slots("button")[0]
        go = (ts.t >= self.press_tick(ep)) & (ts.m["press_t"] < 0) & (ts.status == base.RUNNING)
        subs = [sg.by_template("remain static"), sg.by_template(PRESS_STOP, obj=(button, -1))]
        return jax.tree.map(lambda *xs: jnp.stack(xs)[go.astype(jnp.int32)], *subs)

    def instruction(self, ep):  # host
        k = int(ep.p["k"])
        return (f"press the button to stop the cube just as it reaches the target for the "
                f"{base.vocab.ORDINALS[k - 1]} time")

    def tracked(self, ep):  # host
        return [base.Tracked(int(self.slots("cube")[0]), "red cube (small red cube)"),
                base.Tracked(int(self.slots("target")[0]), "purple target (flat purple disc)"),
                base.Tracked(int(self.slots("button")[0]), "button (red button)")]


TASK = StopCube()
