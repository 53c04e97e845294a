"""RouteStick (Imitation): follow the demonstrated route around the sticks, same windings.

Scene (capacities): the Panda holding a stick (tool tip = TCP), 9 target discs on a line
0.075 m apart (centre x in [-0.10, -0.06], |y| <= 0.02; the line runs along the robot's
left-right axis rotated by up to +-30 degrees), upright sticks (12 cm) on the targets at odd
indices 1, 3, 5, 7. The tip stands on even-index targets; a *hop* goes to the neighbouring
even target (index +-2) around the stick between, clockwise or counter-clockwise (seen from
above). Hops: easy 2-3, medium 4-5, hard 4-7, each with a random winding. Easy/medium go
one way and turn back only at the end of the line; hard also turns back mid-line
(backtracking, probability 0.35 per hop). "Left" = towards +y (the robot's left).

Demonstration (``DEMO_STEPS`` ticks): the robot lowers the tip onto the start target, does
the hops ("move to the nearest {side} target by circling around the stick {winding}"),
and returns the tip to the start target over the sticks, where the rollout begins.

Checks: the tip's swept angle around every stick is integrated since the last arrival
(``perceptual.swept_angle``); an *arrival* is the tip within 2 cm (xy), z < 0.1 m, of an
even target other than the current one. Sub-checks (hops + 1 stages): start target, then
each hop arriving at the route's next target with the demonstrated winding (sign of the
angle swept around the stick between, |angle| > 90 degrees). Failures: arriving at another
target (``wrong_target``) or with the other winding (``wrong_winding``).

Oracle: the hop's sentence; "remain static" before the first and after the last hop.
Instruction: "watch the video carefully, then use the stick attached to the robot to
navigate around the sticks on the table, following the same path".
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.scene.builder import SceneSpec
from envs.tasks import base, perceptual
from envs.tasks import subgoal as sg
from envs.tasks.base import Progress, Task

N_TARGETS, N_STICKS, MAX_HOPS = 9, 4, 7
SPACING = 0.075
ARRIVE_R, ARRIVE_Z = 0.02, 0.1
MOVE_TOP = "move to the top of the {side}-side target at <> for the {nth} time"
ROUTE = "move to the nearest {side} target by circling around the stick {winding}"


def sample_route(key, difficulty):
    """Even-target positions (0..4) of the route int32[MAX_HOPS + 1], hop count, windings
    int32[MAX_HOPS] (0 clockwise, 1 counter-clockwise)."""
    k0, k1, k2, k3, k4 = jax.random.split(key, 5)
    lo = jnp.array([2, 4, 4])[difficulty]
    hi = jnp.array([3, 5, 7])[difficulty]
    hops = jax.random.randint(k0, (), lo, hi + 1)
    start = jax.random.randint(k1, (), 0, 5)
    step = jnp.where(jax.random.bernoulli(k2), 1, -1)
    pos = [start]
    cur = start
    for h in range(MAX_HOPS):
        back = jax.random.bernoulli(jax.random.fold_in(k3, h), 0.35) & (difficulty == 2) & (h > 0)
        step = jnp.where(back, -step, step)
        step = jnp.where((cur + step < 0) | (cur + step > 4), -step, step)
        cur = cur + step
        pos.append(cur)
    wind = jax.random.randint(k4, (MAX_HOPS,), 0, 2)
    return jnp.stack(pos).astype(jnp.int32), hops.astype(jnp.int32), wind.astype(jnp.int32)


class RouteStick(Task):
    name = "RouteStick"
    short = "Route Stick"
    suite = "Imitation"
    spec = SceneSpec(target=N_TARGETS, stick=N_STICKS, tool="stick")
    demo_steps = 440
    demo_plan_len = MAX_HOPS + 2
    FAIL_REASONS = ("wrong_target", "wrong_winding")

    def sample(self, key, difficulty):
        scene = self.scene
        targets, sticks = self.slots("target"), self.slots("stick")
        k1, k2, k3 = jax.random.split(key, 3)
        centre = jax.random.uniform(k1, (2,), minval=jnp.array([-0.10, -0.02]), maxval=jnp.array([-0.06, 0.02]))
        th = jax.random.uniform(k2, (), minval=-jnp.pi / 6, maxval=jnp.pi / 6)
        u = jnp.stack([-jnp.sin(th), jnp.cos(th)])
        xy = centre + (jnp.arange(N_TARGETS) - 4.0)[:, None] * SPACING * u
        route, hops, wind = sample_route(k3, difficulty)
        nobj = scene.nobj
        pos = jnp.zeros((nobj, 3)).at[targets].set(perceptual.with_z(xy, 0.0))
        pos = pos.at[sticks].set(perceptual.with_z(xy[1::2], 0.0))
        active = jnp.zeros(nobj, bool).at[targets].set(True).at[sticks].set(True)
        color = jnp.full(nobj, -1, jnp.int32).at[targets].set(perceptual.colour_index("grey"))
        side = (route[1:] > route[:-1]).astype(jnp.int32)      # +index = +y = left (SLOT "side": 0 left)
        side = 1 - side
        p = dict(u=u, route=route, hops=hops, wind=wind, side=side.astype(jnp.int32))
        return self.new_episode(key, 0, difficulty, active, pos, jnp.zeros(nobj), color, hops + 1, p)

    def demo_plan(self, ep):
        targets = self.slots("target")
        start = targets[0] + 2 * ep.p["route"][0]
        go = sg.by_template(MOVE_TOP, obj=(start, -1), side="left", nth="first")
        hops = [sg.by_template(ROUTE, side=ep.p["side"][h], winding=ep.p["wind"][h]) for h in range(MAX_HOPS)]
        plan = sg.stack([go] + hops + [go])
        n = ep.p["hops"]
        idx = jnp.arange(self.demo_plan_len)
        order = jnp.where(idx <= n, idx, jnp.where(idx == n + 1, MAX_HOPS + 1, idx))
        return jax.tree.map(lambda x: x[order], plan), n + 2

    def init_memory(self, ep):
        return dict(cur=ep.p["route"][0], swept=jnp.zeros((N_STICKS,), jnp.float32),
                    last_xy=jnp.zeros((2,), jnp.float32), started=jnp.bool_(False))

    def after_demo(self, ep, ts, obs):
        return dict(ts.m, cur=ep.p["route"][0], swept=jnp.zeros((N_STICKS,), jnp.float32),
                    last_xy=obs.tcp_pos[:2], started=jnp.bool_(True))

    def progress(self, ep, ts, obs):
        targets, sticks = self.slots("target"), self.slots("stick")
        m = dict(ts.m)
        tip = obs.tcp_pos[:2]
        inc = perceptual.swept_angle(m["last_xy"], tip, obs.obj_pos[sticks, :2])
        swept = m["swept"] + jnp.where(m["started"], inc, 0.0)
        even = obs.obj_pos[targets[0::2], :2]
        near = (jnp.linalg.norm(even - tip, axis=-1) < ARRIVE_R) & (obs.tcp_pos[2] < ARRIVE_Z)
        j = jnp.argmax(near)
        arrive = jnp.any(near) & (j != m["cur"])
        s = ts.stage
        h = jnp.clip(s - 1, 0, MAX_HOPS - 1)
        want = ep.p["route"][jnp.minimum(s, MAX_HOPS)]
        stick = jnp.minimum(j, m["cur"])           # stick k (target 2k+1) sits between even k and k+1
        ang = swept[jnp.clip(stick, 0, N_STICKS - 1)]
        wind_ok = jnp.where(ep.p["wind"][h] == 1, ang > jnp.pi / 2, ang < -jnp.pi / 2)
        at_start = near[ep.p["route"][0]]
        hop_ok = arrive & (j == want)
        adv = jnp.where(s == 0, at_start, hop_ok & wind_ok)
        wrong_t = (s >= 1) & arrive & (j != want)
        wrong_w = (s >= 1) & hop_ok & ~wind_ok
        m["cur"] = jnp.where(arrive, j, m["cur"]).astype(jnp.int32)
        m["swept"] = jnp.where(arrive, 0.0, swept)
        m["last_xy"] = tip
        m["started"] = jnp.bool_(True) | m["started"]
        reason = jnp.where(wrong_t, self.reason_code("wrong_target"), self.reason_code("wrong_winding"))
        return Progress(adv, wrong_t | wrong_w, reason.astype(jnp.int32), m)

    def oracle(self, ep, ts, obs):
        s = ts.stage
        h = jnp.clip(s - 1, 0, MAX_HOPS - 1)
        subs = [sg.by_template(ROUTE, side=ep.p["side"][h], winding=ep.p["wind"][h]),
                sg.by_template("remain static")]
        idle = (s == 0) | (s >= ep.n_stages) | (ts.status != base.RUNNING)
        return jax.tree.map(lambda *xs: jnp.stack(xs)[idle.astype(jnp.int32)], *subs)

    def instruction(self, ep):  # host
        return ("watch the video carefully, then use the stick attached to the robot to navigate around the "
                "sticks on the table, following the same path")

    def tracked(self, ep):  # host
        t, st = self.slots("target"), self.slots("stick")
        return ([base.Tracked(int(t[i]), f"grey target (flat grey disc, number {i + 1} on the line)")
                 for i in range(N_TARGETS)] + [base.Tracked(int(s), "stick (upright brown stick)") for s in st])


TASK = RouteStick()
