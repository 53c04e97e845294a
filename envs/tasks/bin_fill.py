"""BinFill (Counting): put the asked number of cubes of each colour into the bin, then press.

Scene (capacities): 12 cubes, 1 bin (board 0.2 m square with a 0.12 m square hole, 2 cm
high), 1 button. Easy: 1 colour, 4-6 cubes, put 1-3; medium: 2 colours, 8-10 cubes, put
2-4; hard: 3 colours, 10-12 cubes, put 3-5. Cube i has colour ``i mod n_colours`` of the
episode's colours; the n_put cubes to put are spread at random over the colours (never more
of a colour than the scene holds). Layout: the bin centre at x in [-0.10, -0.04], y = +-0.17
(the robot's left or right edge of the workspace, so the board takes little of the table);
x >= -0.21 for everything else; the button >= 17.5 cm from the bin; cubes >= 8.2 cm apart
(the open fingers reach 5.4 cm from the grasp centre and must not land on a neighbour),
>= 17.5 cm from the bin centre (nor on the board's frame) and >= 10 cm from the button;
cube yaw +-0.6 rad.

Dynamic cubes (live event, half of the episodes): up to 3 cubes lift 6 cm (PD wrench with
attitude hold, 8 ticks up, 6 held) and are then dropped (wrench off), every 90 ticks with a
random phase; a cube only lifts while it is on the table outside the bin, not held, and the
tool-centre point is more than 12 cm away (a lift in progress is dropped when the arm comes).

A cube is *in the bin* when it is not grasped and its centre is inside the hole's footprint
(so a cube counts as soon as it is released over the hole). Sub-checks (n_put + 1 stages):
stage k passes when at least k+1 of the asked cubes are in the bin (per colour, at most the
asked count of it counts); last: the button pressed with every colour's bin count equal to
its asked count. Failures: pressing with a count below the asked one (``early_press``) or
with a count above it / a colour that was not asked for in the bin (``wrong_count``).

Oracle: holding a cube -> "put it into the bin at <>"; else the next colour still short ->
"pick up the {idx} {c} cube at <>" (idx: which cube of that colour this is, the nearest one
to the bin outside it); all done -> "press the button at <> to stop".
Instruction: "put one red cube into the bin, then press the button to stop" (several
colours: "put two red cubes and one green cube into the bin, ...").
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.scene import objects
from envs.scene.builder import SceneSpec
from envs.tasks import base, events, perceptual
from envs.tasks import subgoal as sg
from envs.tasks.base import Live, Progress, Task

N_CUBES = 12
MAX_COLORS = 3
MAX_PUT = 5
PICK = "pick up the {idx} {color} cube at <>"
PUT_BIN = "put it into the bin at <>"
PRESS_STOP = "press the button at <> to stop"
BIN_Y = 0.17            # the bin sits at the robot's left or right edge of the workspace
BIN_CLEAR = 0.175       # cube centres this far from the bin centre: open fingers (5.4 cm) clear its frame
CUBE_GAP = 0.082        # cube spacing: open fingers do not land on a neighbour
DYN_PERIOD, DYN_RISE, DYN_HOLD, DYN_H, DYN_CLEAR = 90, 8, 6, 0.06, 0.12


class BinFill(Task):
    name = "BinFill"
    short = "Bin Fill"
    suite = "Counting"
    spec = SceneSpec(cube=N_CUBES, bin=1, button=1)
    FAIL_REASONS = ("early_press", "wrong_count")

    def sample(self, key, difficulty):
        scene = self.scene
        cubes, bin_, button = self.slots("cube"), self.slots("bin")[0], self.slots("button")[0]
        ks = jax.random.split(key, 9)
        n_colors = difficulty + 1
        lo = jnp.array([4, 8, 10])[difficulty]
        n_cubes = jax.random.randint(ks[0], (), lo, lo + 3)
        n_put = jax.random.randint(ks[1], (), difficulty + 1, difficulty + 4)
        pal = jnp.asarray(perceptual.CUBE_PALETTE)[jax.random.permutation(ks[2], len(perceptual.CUBE_PALETTE))[:3]]
        colors = jnp.where(jnp.arange(MAX_COLORS) < n_colors, pal, -1)
        cube_col = jnp.arange(N_CUBES) % n_colors                       # colour slot of each cube
        avail = jnp.array([jnp.sum((cube_col == c) & (jnp.arange(N_CUBES) < n_cubes)) for c in range(MAX_COLORS)])
        target = jnp.zeros(MAX_COLORS, jnp.int32)
        for u in range(MAX_PUT):
            ok = (target < avail) & (jnp.arange(MAX_COLORS) < n_colors)
            c = jax.random.categorical(jax.random.fold_in(ks[3], u), jnp.where(ok, 0.0, -jnp.inf))
            target = jnp.where(u < n_put, target.at[c].add(1), target)
        kb1, kb2 = jax.random.split(ks[4])
        bxy = jnp.stack([jax.random.uniform(kb1, (), minval=-0.10, maxval=-0.04),
                         jnp.where(jax.random.bernoulli(kb2), 1.0, -1.0) * BIN_Y])
        lo_ws, hi_ws = (-0.21, base.WORKSPACE_Y[0]), (base.WORKSPACE_X[1], base.WORKSPACE_Y[1])
        btn = perceptual.sample_layout(ks[5], 1, lo_ws, hi_ws, 0.0, bxy[None], jnp.array([BIN_CLEAR]))
        cxy = perceptual.sample_layout(ks[6], N_CUBES, lo_ws, hi_ws, CUBE_GAP, jnp.stack([bxy, btn[0]]),
                                       jnp.array([BIN_CLEAR, 0.10]), candidates=256)
        nobj = scene.nobj
        pos = jnp.zeros((nobj, 3)).at[bin_].set(perceptual.with_z(bxy, 0.0))
        pos = pos.at[button].set(perceptual.with_z(btn[0], 0.0)).at[cubes].set(perceptual.with_z(cxy, 0.02))
        yaw = jnp.zeros(nobj).at[cubes].set(jax.random.uniform(ks[7], (N_CUBES,), minval=-0.6, maxval=0.6))
        active = jnp.zeros(nobj, bool).at[bin_].set(True).at[button].set(True)
        active = active.at[cubes].set(jnp.arange(N_CUBES) < n_cubes)
        color = jnp.full(nobj, -1, jnp.int32).at[cubes].set(colors[cube_col])
        kd1, kd2, kd3 = jax.random.split(ks[8], 3)
        dynamic = jax.random.bernoulli(kd1)
        order = jax.random.permutation(kd2, N_CUBES)
        rank = jnp.argsort(jnp.where(jnp.arange(N_CUBES)[order] < n_cubes, jnp.arange(N_CUBES), N_CUBES + jnp.arange(N_CUBES)))
        dyn = jnp.zeros(N_CUBES, bool).at[order[rank[:3]]].set(True) & dynamic & (jnp.arange(N_CUBES) < n_cubes)
        phase = jax.random.randint(kd3, (N_CUBES,), 5, DYN_PERIOD)
        p = dict(colors=colors.astype(jnp.int32), target=target, cube_col=cube_col.astype(jnp.int32),
                 n_put=n_put.astype(jnp.int32), dynamic=dynamic, dyn=dyn, dyn_phase=phase.astype(jnp.int32))
        return self.new_episode(key, 0, difficulty, active, pos, yaw, color, n_put + 1, p)

    # ---- bin bookkeeping
    def in_bin(self, ep, obs):
        cubes, bin_ = self.slots("cube"), self.slots("bin")[0]
        d = jnp.abs(obs.obj_pos[cubes, :2] - obs.obj_pos[bin_, :2])
        return jnp.all(d < objects.BIN_HOLE, axis=-1) & ~obs.grasped[cubes] & ep.obj_active[cubes]

    def counts(self, ep, obs):
        inside = self.in_bin(ep, obs)
        return jnp.array([jnp.sum(inside & (ep.p["cube_col"] == c)) for c in range(MAX_COLORS)], jnp.int32)

    # ---- live events
    def events(self, ep, ts, obs):
        scene = self.scene
        cubes = self.slots("cube")
        u = (ts.t - ep.p["dyn_phase"]) % DYN_PERIOD
        up, dup = events.smooth(u / DYN_RISE)
        lifting = (u < DYN_RISE + DYN_HOLD) & (ts.t >= ep.p["dyn_phase"])
        far = jnp.linalg.norm(obs.obj_pos[cubes, :2] - obs.tcp_pos[:2], axis=-1) > DYN_CLEAR
        on_table = ~self.in_bin(ep, obs) & ~obs.grasped[cubes] & (obs.obj_pos[cubes, 2] < 0.02 + DYN_H + 0.02)
        on_c = ep.p["dyn"] & lifting & far & on_table & ~ts.in_demo
        base_z = jnp.float32(objects.CUBE_HALF)
        ref = jnp.concatenate([obs.obj_pos[cubes, :2], jnp.full((N_CUBES, 1), base_z) + DYN_H * up[:, None]], -1)
        vref = jnp.concatenate([jnp.zeros((N_CUBES, 2)), (DYN_H * dup / DYN_RISE / base.DT)[:, None]], -1)
        nobj = scene.nobj
        on = jnp.zeros(nobj, bool).at[cubes].set(on_c)
        ref_pos = jnp.zeros((nobj, 3)).at[cubes].set(ref)
        ref_vel = jnp.zeros((nobj, 3)).at[cubes].set(vref)
        from envs.tasks.geometry import quat_yaw
        wrench = events.pd_wrench(scene, obs, on, ref_pos, ref_vel, quat_yaw(obs.obj_quat))
        return Live(wrench, ep.obj_pos, ep.geom_rgba)

    # ---- checks
    def progress(self, ep, ts, obs):
        cnt = self.counts(ep, obs)
        tgt = ep.p["target"]
        good = jnp.sum(jnp.minimum(cnt, tgt))
        s = ts.stage
        press = perceptual.any_pressed(obs)
        exact = jnp.all(cnt == tgt)
        adv = jnp.where(s < ep.p["n_put"], good >= s + 1, press & exact)
        short = press & jnp.any(cnt < tgt)
        over = press & jnp.any(cnt > tgt)
        fail = short | over
        reason = jnp.where(short, self.reason_code("early_press"), self.reason_code("wrong_count"))
        return Progress(adv, fail, reason.astype(jnp.int32), ts.m)

    def oracle(self, ep, ts, obs):
        cubes, bin_, button = self.slots("cube"), self.slots("bin")[0], self.slots("button")[0]
        cnt = self.counts(ep, obs)
        tgt = ep.p["target"]
        short = cnt < tgt
        c = jnp.argmax(short)
        cand = (ep.p["cube_col"] == c) & ep.obj_active[cubes] & ~self.in_bin(ep, obs)
        d = jnp.linalg.norm(obs.obj_pos[cubes, :2] - obs.obj_pos[bin_, :2], axis=-1)
        pick = cubes[0] + jnp.argmin(jnp.where(cand, d, jnp.inf))
        held = jnp.any(jax.vmap(lambda c: perceptual.holding(obs, c))(jnp.asarray(cubes)))
        subs = [sg.by_template(PICK, obj=(pick, -1), idx=jnp.minimum(cnt[c], 11), color=ep.p["colors"][c]),
                sg.by_template(PUT_BIN, obj=(bin_, -1)),
                sg.by_template(PRESS_STOP, obj=(button, -1)),
                sg.by_template("remain static")]
        i = jnp.select([ts.status != base.RUNNING, held, jnp.any(short)], [3, 1, 0], 2)
        return jax.tree.map(lambda *xs: jnp.stack(xs)[i], *subs)

    # ---- host
    def instruction(self, ep):
        parts = []
        for c in range(MAX_COLORS):
            n = int(ep.p["target"][c])
            if n > 0:
                parts.append(f"{base.NUMBER_WORDS[n]} {base.color_name(ep.p['colors'][c])} cube{'s' if n > 1 else ''}")
        what = parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]
        return f"put {what} into the bin, then press the button to stop"

    def tracked(self, ep):
        return super().tracked(ep) + [base.Tracked(int(self.slots("bin")[0]), "bin (grey board with a square hole)"),
                                      base.Tracked(int(self.slots("button")[0]), "button (red button)")]


TASK = BinFill()
