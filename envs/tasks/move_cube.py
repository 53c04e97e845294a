"""MoveCube (Imitation): move the cube to the target in the manner the demonstration used.

Scene (capacities): 1 red cube, 1 target disc, 1 peg (the hooking tool). Manner (uniform):
hook with the peg, push with the closed gripper, or grasp and place. Two layouts per
episode (demonstration, then rollout), each: cube and target on a line through a midpoint
(x in [-0.12, -0.02], |y| <= 0.10) at a random heading, cube-target distance easy
0.12-0.16 m, medium 0.16-0.20 m, hard 0.20-0.24 m; the peg (random yaw) >= 13 cm from the
cube, the target and the midpoint.

Demonstration (``DEMO_STEPS`` ticks): the scripted robot performs the manner on layout A
(hook: pick the peg by its far end, hook; push: push; grasp: pick, place), returns home,
then the scene is reset to layout B physically: cube and peg are carried (lift 7 cm and
17 cm, so their paths cannot meet in the air; across; down) by PD wrenches and the target
disc slides (mocap) to its new place.

Manner evidence (rollout): grasp = the cube grasped; hook = the peg grasped while touching
the cube (cube centre within 3.2 cm of the peg's axis segment); push = nothing grasped,
fingers closed (aperture < 1 cm), the TCP within 4.5 cm (xy) and 6 cm (z) of the cube and
the cube moving (> 3 cm/s). Sub-check (1 stage): the demonstrated manner was used, the cube
is within 0.048 m (xy) of the target, not grasped, and the gripper is open (aperture > 6
cm). Failure: evidence of another manner (``wrong_manner``).

Oracle: grasp: "pick up the first red cube at <>" / "place the red cube onto the target at
<>"; push: "close the gripper and push the cube at <> to the target at <>" (repeated if the
cube stopped short); hook: "pick up the peg by grasping the far end at <>" / "hook the cube
at <> to the target at <> with the peg".
Instruction: "watch the video carefully, then move the cube to the target in the same
manner as before".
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

HOOK, PUSH, GRASP = 0, 1, 2
MANNERS = ("hook", "push", "grasp")
SUCCESS_R = 0.048
PICK_CUBE = "pick up the {idx} {color} cube at <>"
PLACE = "place the {color} cube onto the target at <>"
PUSH_T = "close the gripper and push the cube at <> to the target at <>"
HOOK_T = "hook the cube at <> to the target at <> with the peg"
PICK_PEG = "pick up the peg by grasping the {end} end at <>"
RESET_RISE, RESET_TRAVEL, RESET_FALL, RESET_H, RESET_H_PEG = 10, 24, 10, 0.07, 0.17
RESET_TICKS = RESET_RISE + RESET_TRAVEL + RESET_FALL + 8


def sample_move_layout(key, difficulty):
    """(cube xy, target xy, peg xy, peg yaw) of one layout."""
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    mid = jax.random.uniform(k1, (2,), minval=jnp.array([-0.12, -0.10]), maxval=jnp.array([-0.02, 0.10]))
    lo = jnp.array([0.12, 0.16, 0.20])[difficulty]
    dist = jax.random.uniform(k2, (), minval=lo, maxval=lo + 0.04)
    ang = jax.random.uniform(k3, (), minval=-jnp.pi, maxval=jnp.pi)
    d = jnp.stack([jnp.cos(ang), jnp.sin(ang)])
    cube, target = mid - d * dist / 2, mid + d * dist / 2
    peg = perceptual.sample_layout(k4, 1, (base.WORKSPACE_X[0] + 0.03, base.WORKSPACE_Y[0] + 0.04),
                                   (base.WORKSPACE_X[1] - 0.03, base.WORKSPACE_Y[1] - 0.04), 0.0,
                                   jnp.stack([cube, target, mid]), jnp.array([0.13, 0.13, 0.13]))[0]
    yaw = jax.random.uniform(k5, (), minval=-jnp.pi, maxval=jnp.pi)
    return cube, target, peg, yaw


def peg_axis_distance(obs, peg, point):
    """Distance (xy) from ``point`` to the peg's axis segment."""
    c = obs.obj_pos[peg, :2]
    a = quat_to_mat(obs.obj_quat[peg])[:2, 0]
    s = jnp.clip(jnp.dot(point - c, a), -objects.PEG_HALF_LEN, objects.PEG_HALF_LEN)
    return jnp.linalg.norm(point - (c + a * s))


class MoveCube(Task):
    name = "MoveCube"
    short = "Move Cube"
    suite = "Imitation"
    spec = SceneSpec(cube=1, target=1, peg=1)
    demo_steps = 480
    demo_plan_len = 3
    FAIL_REASONS = ("wrong_manner",)

    def sample(self, key, difficulty):
        scene = self.scene
        cube, target, peg = self.slots("cube")[0], self.slots("target")[0], self.slots("peg")[0]
        km, ka, kb = jax.random.split(key, 3)
        manner = jax.random.randint(km, (), 0, 3)
        ca, ta, pa, ya = sample_move_layout(ka, difficulty)
        cb, tb, pb, yb = sample_move_layout(kb, difficulty)
        nobj = scene.nobj
        pos = jnp.zeros((nobj, 3)).at[cube].set(perceptual.with_z(ca, objects.CUBE_HALF))
        pos = pos.at[target].set(perceptual.with_z(ta, 0.0)).at[peg].set(perceptual.with_z(pa, objects.PEG_HALF))
        yaw = jnp.zeros(nobj).at[peg].set(ya)
        active = jnp.zeros(nobj, bool).at[jnp.array([cube, target, peg])].set(True)
        color = jnp.full(nobj, -1, jnp.int32).at[cube].set(perceptual.colour_index("red"))
        color = color.at[target].set(perceptual.colour_index("purple"))
        p = dict(manner=manner.astype(jnp.int32), cube_b=perceptual.with_z(cb, objects.CUBE_HALF),
                 target_b=perceptual.with_z(tb, 0.0), peg_b=perceptual.with_z(pb, objects.PEG_HALF), peg_yaw_b=yb)
        return self.new_episode(key, 0, difficulty, active, pos, yaw, color, 1, p)

    # ---- demonstration
    def demo_plan(self, ep):
        cube, target, peg = (int(self.slots(k)[0]) for k in ("cube", "target", "peg"))
        red = perceptual.colour_index("red")
        home = sg.home()
        plans = [
            [sg.by_template(PICK_PEG, obj=(peg, -1), end="far"), sg.by_template(HOOK_T, obj=(cube, target)), home],
            [sg.by_template(PUSH_T, obj=(cube, target)), home, home],
            [sg.by_template(PICK_CUBE, obj=(cube, -1), idx="first", color=red),
             sg.by_template(PLACE, obj=(target, -1), color=red), home],
        ]
        stacked = [sg.stack(pl) for pl in plans]
        m = ep.p["manner"]
        plan = jax.tree.map(lambda *xs: jnp.stack(xs)[m], *stacked)
        return plan, jnp.array([3, 2, 3], jnp.int32)[m]

    def init_memory(self, ep):
        cube, target, peg = self.slots("cube")[0], self.slots("target")[0], self.slots("peg")[0]
        return dict(reset_t0=jnp.int32(10 ** 6), cube_from=ep.obj_pos[cube], peg_from=ep.obj_pos[peg],
                    target_from=ep.obj_pos[target], used=jnp.zeros((3,), bool))

    def after_demo(self, ep, ts, obs):
        return dict(ts.m, used=jnp.zeros((3,), bool))

    def demo_finished(self, ep, ts, obs):
        return ts.demo_t >= ts.m["reset_t0"] + RESET_TICKS

    def events(self, ep, ts, obs):
        scene = self.scene
        cube, target, peg = self.slots("cube")[0], self.slots("target")[0], self.slots("peg")[0]
        m = ts.m
        t = ts.demo_t
        pc, vc, on_c = perceptual.carry_path(t, m["reset_t0"], m["cube_from"], ep.p["cube_b"], RESET_H,
                                             RESET_RISE, RESET_TRAVEL, RESET_FALL)
        pp, vp, _ = perceptual.carry_path(t, m["reset_t0"], m["peg_from"], ep.p["peg_b"], RESET_H_PEG,
                                          RESET_RISE, RESET_TRAVEL, RESET_FALL)
        on = jnp.zeros(scene.nobj, bool).at[jnp.array([cube, peg])].set(on_c & ts.in_demo)
        ref = jnp.zeros((scene.nobj, 3)).at[cube].set(pc).at[peg].set(pp)
        vref = jnp.zeros((scene.nobj, 3)).at[cube].set(vc).at[peg].set(vp)
        u = (t - m["reset_t0"]).astype(jnp.float32)
        f, _ = events.smooth((u - RESET_RISE) / RESET_TRAVEL)
        yaw_from = quat_yaw(ep.obj_quat[peg])
        yaw_peg = jnp.where(u >= 0, perceptual.wrap_angle(yaw_from + f * perceptual.wrap_angle(
            ep.p["peg_yaw_b"] - yaw_from)), yaw_from)
        yaws = quat_yaw(obs.obj_quat).at[peg].set(yaw_peg)
        wrench = perceptual.pd_wrench_principal(scene, obs, on, ref, vref, yaws)
        # the target disc slides to its rollout place (mocap), and stays there afterwards
        tgt = m["target_from"] + (ep.p["target_b"] - m["target_from"]) * f
        moved = (u >= 0) | ~ts.in_demo
        mocap = ep.obj_pos.at[target].set(jnp.where(moved, tgt, ep.obj_pos[target]))
        return Live(wrench, mocap, ep.geom_rgba)

    # ---- checks
    def evidence(self, ep, obs):
        cube, peg = self.slots("cube")[0], self.slots("peg")[0]
        c = obs.obj_pos[cube]
        grasp = obs.grasped[cube]
        touch = peg_axis_distance(obs, peg, c[:2]) < objects.CUBE_HALF + objects.PEG_HALF + 0.002
        hook = obs.grasped[peg] & touch & (c[2] < 0.05)
        near = (jnp.linalg.norm(obs.tcp_pos[:2] - c[:2]) < 0.045) & (obs.tcp_pos[2] - c[2] < 0.06)
        moving = jnp.linalg.norm(obs.obj_vel[cube, :2]) > 0.03
        push = ~jnp.any(obs.grasped) & (obs.grip < 0.01) & near & moving
        return jnp.stack([hook, push, grasp])

    def progress(self, ep, ts, obs):
        cube, target = self.slots("cube")[0], self.slots("target")[0]
        m = dict(ts.m)
        ev = self.evidence(ep, obs)
        m["used"] = m["used"] | ev
        home = perceptual.robot_home_after(obs, ts.demo_t)
        trig = ts.in_demo & home & (m["reset_t0"] >= 10 ** 6)
        m["reset_t0"] = jnp.where(trig, ts.demo_t, m["reset_t0"])
        m["cube_from"] = jnp.where(trig, obs.obj_pos[cube], m["cube_from"])
        m["peg_from"] = jnp.where(trig, obs.obj_pos[self.slots("peg")[0]], m["peg_from"])
        m["target_from"] = jnp.where(trig, obs.obj_pos[target], m["target_from"])
        manner = ep.p["manner"]
        on = jnp.linalg.norm(obs.obj_pos[cube, :2] - obs.obj_pos[target, :2]) < SUCCESS_R
        adv = m["used"][manner] & on & ~obs.grasped[cube] & (obs.grip > 0.06)
        wrong = jnp.any(ev & (jnp.arange(3) != manner))
        return Progress(adv, wrong, jnp.int32(self.reason_code("wrong_manner")), m)

    def oracle(self, ep, ts, obs):
        cube, target, peg = self.slots("cube")[0], self.slots("target")[0], self.slots("peg")[0]
        red = perceptual.colour_index("red")
        subs = [sg.by_template(PICK_PEG, obj=(peg, -1), end="far"),
                sg.by_template(HOOK_T, obj=(cube, target)),
                sg.by_template(PUSH_T, obj=(cube, target)),
                sg.by_template(PICK_CUBE, obj=(cube, -1), idx="first", color=red),
                sg.by_template(PLACE, obj=(target, -1), color=red),
                sg.by_template("remain static")]
        manner = ep.p["manner"]
        i = jnp.select([manner == HOOK, manner == PUSH], [jnp.where(perceptual.holding_peg(obs, peg), 1, 0), 2],
                       jnp.where(perceptual.holding(obs, cube), 4, 3))
        i = jnp.where(ts.status != base.RUNNING, 5, i)
        return jax.tree.map(lambda *xs: jnp.stack(xs)[i], *subs)

    def instruction(self, ep):  # host
        return "watch the video carefully, then move the cube to the target in the same manner as before"

    def tracked(self, ep):  # host
        return [base.Tracked(int(self.slots("cube")[0]), "red cube (small red cube)"),
                base.Tracked(int(self.slots("target")[0]), "purple target (flat purple disc)"),
                base.Tracked(int(self.slots("peg")[0]), "peg (orange and blue bar)")]


TASK = MoveCube()
