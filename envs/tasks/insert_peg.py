"""InsertPeg (Imitation): grasp the same end of the same peg and insert it from the same side.

Scene (capacities): 3 identical two-tone pegs (10 cm bars, 2 cm square section, an orange
"head" half and a blue "tail" half), 1 box with a square tunnel along the world y axis
(centre x in [-0.08, 0.0], |y| <= 0.03). "Near" / "far" end: the end closer to / farther
from the robot base; "left" / "right" side: the robot's left (+y) / right (-y). Pegs lie
>= 12 cm apart, >= 12 cm from the box and outside the box's insertion lanes (|x - box_x|
>= 7 cm wherever |y - box_y| < 0.26); peg heading relative to the base direction: easy
+-30, medium +-55, hard +-70 degrees (either end first), so near and far always differ by
>= 3.4 cm. Peg slot 0 is the demonstrated one.

Demonstration (``DEMO_STEPS`` ticks): the scripted robot picks peg 0 by the sampled end
(near/far), inserts it from the sampled side (left/right), releases it and goes home; then
the scene is reset to the same initial layout physically: a PD wrench pulls the peg out of
the tunnel along its axis, carries it back (lift, across, down) and turns it to its initial
heading. The physical end (head/tail) that was near/far is therefore the same again.

Sub-checks (2 stages): peg 0 picked (grasped, z > 5 cm) by the demonstrated end (the end
nearer the TCP when the grasp began; a grasp begins when the fingers close on a peg that was
not in hand, ``perceptual.holding_peg``, so a pad-contact flicker does not re-latch it); peg 0 released with its centre within 5 cm of the
tunnel centre, axis along the tunnel (|cos| > 0.8) and its grasped end on the demonstrated
side. Failures: another peg picked (``wrong_peg``), peg 0 picked by the other end
(``wrong_end``), peg 0 within 5 cm of the tunnel with the grasped end on the other side
(``wrong_side``).

Oracle: "pick up the peg by grasping the {near|far} end at <>" (peg 0; near/far of the
demonstrated physical end in the peg's current pose), then "insert the peg from the
{left|right} side at <>" (the box); a dropped peg is picked again.
Instruction: "watch the video carefully, then grasp the same end of the same peg you've
picked before and insert it into the same side of the box".
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.scene import objects
from envs.scene.builder import SceneSpec
from envs.tasks import base, events, perceptual
from envs.tasks import subgoal as sg
from envs.tasks.base import Live, Progress, Task
from envs.tasks.geometry import quat_to_mat, quat_yaw

N_PEGS = 3
PICK_PEG = "pick up the peg by grasping the {end} end at <>"
INSERT = "insert the peg from the {side} side at <>"
INSERT_R = 0.05
BASE_XY = jnp.array([-0.615, 0.0])
OUT_TICKS, RISE, TRAVEL, FALL, H = 14, 10, 24, 10, 0.10
RESET_TICKS = OUT_TICKS + RISE + TRAVEL + FALL + 8


def peg_ends(obs, peg):
    """(head xy, tail xy, axis xy) of a peg (head = local +x half)."""
    c = obs.obj_pos[peg, :2]
    a = quat_to_mat(obs.obj_quat[peg])[:2, 0]
    return c + a * objects.PEG_HALF_LEN, c - a * objects.PEG_HALF_LEN, a


class InsertPeg(Task):
    name = "InsertPeg"
    short = "Insert Peg"
    suite = "Imitation"
    spec = SceneSpec(peg=N_PEGS, box_hole=1)
    demo_steps = 640
    demo_plan_len = 3
    FAIL_REASONS = ("wrong_peg", "wrong_end", "wrong_side")

    def sample(self, key, difficulty):
        scene = self.scene
        pegs, box = self.slots("peg"), self.slots("box_hole")[0]
        ks = jax.random.split(key, 6)
        bxy = jax.random.uniform(ks[0], (2,), minval=jnp.array([-0.08, -0.03]), maxval=jnp.array([0.0, 0.03]))
        # forbidden: the box and its two insertion lanes (points along y through the box)
        lane = jnp.stack([bxy + jnp.array([0.0, dy]) for dy in (-0.22, -0.15, -0.08, 0.08, 0.15, 0.22)])
        fixed = jnp.concatenate([bxy[None], lane])
        clear = jnp.array([0.13] + [0.09] * 6)
        xy = perceptual.sample_layout(ks[1], N_PEGS, (-0.22, -0.24), (0.08, 0.24), 0.12, fixed, clear)
        spread = jnp.deg2rad(jnp.array([30.0, 55.0, 70.0]))[difficulty]
        rel = jax.random.uniform(ks[2], (N_PEGS,), minval=-spread, maxval=spread)
        flip = jnp.where(jax.random.bernoulli(ks[3], 0.5, (N_PEGS,)), jnp.pi, 0.0)
        to_base = jnp.arctan2(xy[:, 1] - BASE_XY[1], xy[:, 0] - BASE_XY[0])
        yaw = perceptual.wrap_angle(to_base + rel + flip)
        end = jax.random.randint(ks[4], (), 0, 2)              # 0 near, 1 far
        side = jax.random.randint(ks[5], (), 0, 2)             # 0 left, 1 right
        # physical end (+1 head, -1 tail) that is near/far in this layout
        a0 = jnp.stack([jnp.cos(yaw[0]), jnp.sin(yaw[0])])
        head_near = jnp.linalg.norm(xy[0] + a0 * 0.05 - BASE_XY) < jnp.linalg.norm(xy[0] - a0 * 0.05 - BASE_XY)
        phys_end = jnp.where(head_near == (end == 0), 1, -1)
        nobj = scene.nobj
        pos = jnp.zeros((nobj, 3)).at[pegs].set(perceptual.with_z(xy, objects.PEG_HALF))
        pos = pos.at[box].set(perceptual.with_z(bxy, 0.0))
        yaws = jnp.zeros(nobj).at[pegs].set(yaw)
        active = jnp.zeros(nobj, bool).at[pegs].set(True).at[box].set(True)
        color = jnp.full(nobj, -1, jnp.int32)
        p = dict(end=end.astype(jnp.int32), side=side.astype(jnp.int32), phys_end=phys_end.astype(jnp.int32))
        return self.new_episode(key, 0, difficulty, active, pos, yaws, color, 2, p)

    # ---- demonstration
    def demo_plan(self, ep):
        peg, box = int(self.slots("peg")[0]), int(self.slots("box_hole")[0])
        plan = sg.stack([sg.by_template(PICK_PEG, obj=(peg, -1), end=ep.p["end"]),
                         sg.by_template(INSERT, obj=(box, -1), side=ep.p["side"]), sg.home()])
        return plan, jnp.int32(3)

    def init_memory(self, ep):
        peg = self.slots("peg")[0]
        return dict(reset_t0=jnp.int32(10 ** 6), peg_from=ep.obj_pos[peg], yaw_from=quat_yaw(ep.obj_quat[peg]),
                    grasp_end=jnp.int32(0), was_held=jnp.bool_(False))

    def after_demo(self, ep, ts, obs):
        return dict(ts.m, grasp_end=jnp.int32(0), was_held=jnp.bool_(False))

    def demo_finished(self, ep, ts, obs):
        return ts.demo_t >= ts.m["reset_t0"] + RESET_TICKS

    def events(self, ep, ts, obs):
        scene = self.scene
        peg, box = self.slots("peg")[0], self.slots("box_hole")[0]
        m = ts.m
        u = ts.demo_t - m["reset_t0"]
        # 1) out of the tunnel along its axis (world y), away from the box centre
        start = m["peg_from"]
        out_dir = jnp.sign(start[1] - obs.obj_pos[box, 1] + 1e-6)
        out_pt = start + jnp.array([0.0, 1.0, 0.0]) * out_dir * 0.12
        f, df = events.smooth(u / OUT_TICKS)
        p_out = start + (out_pt - start) * f
        v_out = (out_pt - start) * df / OUT_TICKS / base.DT
        # 2) carry back to the initial pose
        p_c, v_c, _ = perceptual.carry_path(ts.demo_t, m["reset_t0"] + OUT_TICKS, out_pt, ep.obj_pos[peg], H,
                                            RISE, TRAVEL, FALL)
        first = u < OUT_TICKS
        ref = jnp.where(first, p_out, p_c)
        vref = jnp.where(first, v_out, v_c)
        g, _ = events.smooth((u - OUT_TICKS - RISE) / TRAVEL)
        yaw0 = quat_yaw(ep.obj_quat[peg])
        yaw = perceptual.wrap_angle(m["yaw_from"] + g * perceptual.wrap_angle(yaw0 - m["yaw_from"]))
        on = jnp.zeros(scene.nobj, bool).at[peg].set(ts.in_demo & (u >= 0) & (u < RESET_TICKS))
        nobj = scene.nobj
        wrench = perceptual.pd_wrench_principal(scene, obs, on, jnp.zeros((nobj, 3)).at[peg].set(ref),
                                  jnp.zeros((nobj, 3)).at[peg].set(vref), jnp.zeros(nobj).at[peg].set(yaw))
        return Live(wrench, ep.obj_pos, ep.geom_rgba)

    # ---- checks
    def progress(self, ep, ts, obs):
        scene = self.scene
        pegs, box = self.slots("peg"), self.slots("box_hole")[0]
        p0 = pegs[0]
        m = dict(ts.m)
        home = perceptual.robot_home_after(obs, ts.demo_t)
        trig = ts.in_demo & home & (m["reset_t0"] >= 10 ** 6)
        m["reset_t0"] = jnp.where(trig, ts.demo_t, m["reset_t0"])
        m["peg_from"] = jnp.where(trig, obs.obj_pos[p0], m["peg_from"])
        m["yaw_from"] = jnp.where(trig, quat_yaw(obs.obj_quat[p0]), m["yaw_from"])
        head, tail, axis = peg_ends(obs, p0)
        held = obs.grasped[p0]
        start = held & ~m["was_held"]
        near_head = jnp.linalg.norm(obs.tcp_pos[:2] - head) < jnp.linalg.norm(obs.tcp_pos[:2] - tail)
        m["grasp_end"] = jnp.where(start, jnp.where(near_head, 1, -1), m["grasp_end"])
        # a grasp begins when the fingers close on a peg that was not in hand: a one-step pad
        # contact flicker of a bar still between the closed fingers is not a new grasp
        m["was_held"] = perceptual.holding_peg(obs, p0)
        right_end = m["grasp_end"] == ep.p["phys_end"]
        picked = base.picked(obs, p0)
        hole = obs.obj_pos[box] + jnp.array([0.0, 0.0, objects.BOXHOLE_H / 2])
        in_box = (jnp.linalg.norm(obs.obj_pos[p0] - hole) < INSERT_R) & (jnp.abs(axis[1]) > 0.8)
        grasped_pt = jnp.where(m["grasp_end"] > 0, head, tail)
        side_sign = jnp.where(ep.p["side"] == 0, 1.0, -1.0)
        good_side = (grasped_pt[1] - hole[1]) * side_sign > 0
        adv = jnp.where(ts.stage == 0, picked & right_end, in_box & good_side & ~held)
        peg_mask = jnp.zeros(scene.nobj, bool).at[pegs].set(True)
        wrong_peg = perceptual.any_other_picked(obs, peg_mask, p0)
        wrong_end = picked & ~right_end
        wrong_side = in_box & ~good_side & (m["grasp_end"] != 0)
        fail = wrong_peg | wrong_end | wrong_side
        reason = jnp.select([wrong_peg, wrong_end, wrong_side],
                            [self.reason_code(r) for r in ("wrong_peg", "wrong_end", "wrong_side")], 0)
        return Progress(adv, fail, reason.astype(jnp.int32), m)

    def oracle(self, ep, ts, obs):
        p0, box = self.slots("peg")[0], self.slots("box_hole")[0]
        # "near"/"far" of the demonstrated physical end in the peg's *current* pose (a peg
        # dropped and picked again may lie turned; the check is on the physical end)
        head, tail, _ = peg_ends(obs, p0)
        head_near = jnp.linalg.norm(head - BASE_XY) < jnp.linalg.norm(tail - BASE_XY)
        end_now = jnp.where(head_near == (ep.p["phys_end"] > 0), 0, 1)
        subs = [sg.by_template(PICK_PEG, obj=(p0, -1), end=end_now),
                sg.by_template(INSERT, obj=(box, -1), side=ep.p["side"]),
                sg.by_template("remain static")]
        i = jnp.where(perceptual.holding_peg(obs, p0), 1, 0)
        i = jnp.where((ts.status != base.RUNNING) | ((ts.stage >= 1) & ~obs.grasped[p0] &
                                                     (jnp.linalg.norm(obs.obj_vel[p0, :3]) > 0.02)), 2, i)
        return jax.tree.map(lambda *xs: jnp.stack(xs)[i], *subs)

    def instruction(self, ep):  # host
        return ("watch the video carefully, then grasp the same end of the same peg you've picked before "
                "and insert it into the same side of the box")

    def tracked(self, ep):  # host
        out = [base.Tracked(int(p), "peg (orange and blue bar)") for p in self.slots("peg")]
        return out + [base.Tracked(int(self.slots("box_hole")[0]), "box (blue box with a hole)")]


TASK = InsertPeg()
