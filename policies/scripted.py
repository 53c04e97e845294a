"""The scripted executor (policy ``scripted``: ``ScriptedPolicy``, the ``policies.base`` protocol over
``Executor``): executes ONE subgoal at the pixel it is given.

Contract
- The host turns a sentence into a ``SubgoalArray`` (``envs.tasks.subgoal.encode``); on device
  ``begin`` back-projects each ``<y, x>`` through the front camera (``Renderer.pixel_ray`` +
  ``raycast``, robot and held object transparent) and latches whatever object slot the ray
  hits (or the table point). It never reads which object the task wants.
- ``act`` turns the current step into a joint action ``[q1..q7, g]``: a verb yields up to
  ``P`` Cartesian waypoints (tool-centre point, gripper command, dwell, tolerance, speed);
  the commanded TCP moves towards the current waypoint at the waypoint's speed, DLS IK
  (``envs.controller.ik``) gives the joint targets. Waypoints are recomputed every step from
  the latched object's live pose, so moving objects are followed.
- Completion is reported from proprioception only: ``ExecState.done`` becomes True when the
  last waypoint is reached and the verb's terminating event holds (pick: fingers stopped
  apart = something held; place/put down: fingers open; press: the TCP went below the cap
  top and came back up; remain: 10 still steps). A missed grasp is retried twice.
- Empty subgoal (tid -1), what ``on_defer`` says (:data:`ON_DEFER`): ``"oracle"`` (default) asks
  the task's privileged expert (the oracle) for each next step and flags ``privileged``
  (counted per episode in ``n_privileged``: such an episode is *assisted*); ``"hold"`` holds
  still instead (the arm keeps its pose, the gripper its state, the step never completes), so
  a deferral with no policy memory behind it does nothing, as it should.

Extension point (tasks-B, ``policies/scripted_motion.py``): ``register_verb(action, fn,
done=None)`` where ``fn(ex, est, obs) -> Waypoints`` and ``done(ex, est, obs) -> bool``;
``ex`` is the :class:`Executor` (scene tables, ``ex.slot_point``), ``est.slot``/``est.point``
hold the back-projected objects/points of the coordinate slots and ``est.aux`` [8] is free
scratch. Verb modules are imported when an executor is built (``VERB_MODULES``).
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Callable, Dict, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import controller
from envs.tasks import subgoal as sg
from envs.tasks.base import grasp_height
from envs.tasks.geometry import quat_mul, quat_yaw, yaw_quat
from ledger_jax.privilege import ON_DEFER      # what an empty subgoal starts: the expert, or holding still
from policies.base import Policy, unkeyed

P = 8                          # waypoint capacity of a verb
VMAX, VSLOW = 0.45, 0.18       # m/s transit / final approach
PHASE_TIMEOUT = 70             # control steps before a stuck waypoint is skipped
MAX_RETRIES = 2
PAD_BELOW_TCP = 0.0086         # finger pads reach this far below the tool-centre point
CAP_TOP = 0.027                # button cap top above the table (objects.BUTTON_BASE_H + CAP_H)
VERB_MODULES = ("policies.scripted_motion",)
DT = 0.05
HOLD_FLAG = 5                  # aux index: 1.0 while holding still on an empty subgoal (never done)


class Waypoints(NamedTuple):
    pos: jax.Array      # [P, 3] tool-centre targets (world)
    grip: jax.Array     # [P] gripper command (-1 close, 1 open)
    wait: jax.Array     # [P] int32 dwell steps once reached
    tol: jax.Array      # [P] reach tolerance (m)
    speed: jax.Array    # [P] m/s of the commanded TCP towards this waypoint
    n: jax.Array        # int32 waypoints used
    yaw: jax.Array      # gripper yaw about world z (rad, relative to the home grasp)


@struct.dataclass
class ExecState:
    sub: sg.SubgoalArray          # the subgoal as handed over
    cur: sg.SubgoalArray          # the step being executed (the expert's when sub is empty)
    phase: jax.Array
    phase_t: jax.Array
    t: jax.Array                  # steps since the current step began
    slot: jax.Array               # int32[2] object slot per coordinate (-1: table point)
    point: jax.Array              # f32[2, 3] back-projected world point per coordinate
    held: jax.Array               # int32 object slot held at step start (-1 none)
    anchor: jax.Array             # f32[3] latched position (grasp point, put-down spot)
    cmd_pos: jax.Array            # f32[3] commanded TCP (rate limited)
    q_cmd: jax.Array              # f32[7] last IK solution (warm start)
    grip_cmd: jax.Array
    retries: jax.Array
    done: jax.Array
    done_t: jax.Array
    privileged: jax.Array         # bool: the current step came from the privileged expert
    n_privileged: jax.Array       # int32: expert steps issued this episode
    aux: jax.Array                # f32[8] scratch for extension verbs


_VERBS: Dict[str, Callable] = {}
_DONE: Dict[str, Callable] = {}


def register_verb(action: str, fn: Callable, done: Optional[Callable] = None) -> None:
    """Register the waypoint generator (and completion test) of a step kind."""
    if action not in sg.ACTIONS:
        raise ValueError(f"action: {action!r} is not a step kind (valid: {', '.join(sg.ACTIONS)})")
    _VERBS[action] = fn
    if done is not None:
        _DONE[action] = done


def _wp(rows, yaw):
    """Waypoints from a list of (pos, grip, wait, tol, speed) rows (padded to P)."""
    n = len(rows)
    pad = [rows[-1]] * (P - n)
    rows = list(rows) + pad
    pos = jnp.stack([jnp.asarray(r[0], jnp.float32) for r in rows])
    f = lambda k, dt: jnp.stack([jnp.asarray(r[k], dt) for r in rows])  # noqa: E731
    return Waypoints(pos, f(1, jnp.float32), f(2, jnp.int32), f(3, jnp.float32), f(4, jnp.float32),
                     jnp.int32(n), jnp.asarray(yaw, jnp.float32))


def _grasp_yaw(obj_quat):
    """Yaw of the object's most horizontal body axis, folded into [-pi/4, pi/4] (a square
    object is grasped along either side; robust to a slightly tilted cube)."""
    from envs.tasks.geometry import quat_to_mat
    m = quat_to_mat(obj_quat)
    ax = jnp.where(jnp.abs(m[2, 0]) < jnp.abs(m[2, 1]), m[:, 0], m[:, 1])
    y = jnp.arctan2(ax[1], ax[0])
    return (y + jnp.pi / 4) % (jnp.pi / 2) - jnp.pi / 4


# ----------------------------------------------------------------------------- verbs
def _pick(ex, est, obs):
    s = jnp.maximum(est.slot[0], 0)
    live = obs.obj_pos[s] + jnp.array([0.0, 0.0, 1.0]) * jnp.asarray(ex.grasp_z)[s]
    g = jnp.where(est.phase >= 2, est.anchor, live)
    lift = jnp.asarray(ex.lift_z)[s]
    above = jnp.maximum(g[2] + 0.12, 0.18)
    yaw = jnp.where(est.phase >= 2, est.aux[0], _grasp_yaw(obs.obj_quat[s]))
    return _wp([
        (g.at[2].set(above), 1.0, 0, 0.012, VMAX),
        (g, 1.0, 2, 0.006, VSLOW),
        (g, -1.0, 10, 0.02, VSLOW),
        (g.at[2].set(lift), -1.0, 2, 0.02, VSLOW),
    ], yaw)


def _pick_done(ex, est, obs):
    return (obs.grip > 0.006) & (obs.grip < 0.075)


def _held_offset(ex, est, obs):
    """Height of the held object's bottom below the TCP (measured at step start)."""
    return est.aux[1]


def _place(ex, est, obs):
    tgt = est.point[0]
    s = est.slot[0]
    surface = jnp.where(s >= 0, jnp.asarray(ex.top_z)[jnp.maximum(s, 0)] + obs.obj_pos[jnp.maximum(s, 0), 2] -
                        jnp.asarray(ex.rest_z)[jnp.maximum(s, 0)], 0.0)
    return _lower_release(ex, est, obs, tgt, surface)


def _put_down(ex, est, obs):
    return _lower_release(ex, est, obs, est.anchor, jnp.float32(0.0))


def _lower_release(ex, est, obs, xy, surface):
    down = surface + _held_offset(ex, est, obs) + 0.006
    carry = jnp.maximum(jnp.maximum(est.aux[2], down + 0.08), 0.16)
    p = jnp.array([xy[0], xy[1], 0.0])
    yaw = est.aux[0]
    return _wp([
        (p.at[2].set(carry), -1.0, 0, 0.015, VMAX),
        (p.at[2].set(down), -1.0, 3, 0.006, VSLOW),
        (p.at[2].set(down), 1.0, 8, 0.03, VSLOW),
        (p.at[2].set(down + 0.10), 1.0, 0, 0.02, VSLOW),
    ], yaw)


def _release_done(ex, est, obs):
    return obs.grip > 0.06


def _press(ex, est, obs):
    b = jnp.maximum(est.slot[0], 0)
    xy = jnp.where(est.slot[0] >= 0, obs.obj_pos[b], est.point[0])
    p = jnp.array([xy[0], xy[1], 0.0])
    return _wp([
        (p.at[2].set(0.14), -1.0, 0, 0.012, VMAX),
        (p.at[2].set(CAP_TOP + PAD_BELOW_TCP + 0.008), -1.0, 0, 0.006, VSLOW),
        (p.at[2].set(CAP_TOP + PAD_BELOW_TCP - 0.010), -1.0, 3, 0.004, 0.08),
        (p.at[2].set(0.14), -1.0, 0, 0.02, VSLOW),
    ], jnp.float32(0.0))


def _press_done(ex, est, obs):
    return est.aux[3] > 0.5


def _remain(ex, est, obs):
    return _wp([(est.anchor, est.grip_cmd, 10, 1.0, VSLOW)], est.aux[0])


def _home(ex, est, obs):
    return _wp([(jnp.asarray(ex.home_tcp).at[2].set(0.30), 1.0, 0, 0.02, VMAX),
                (jnp.asarray(ex.home_tcp), 1.0, 3, 0.02, VMAX)], jnp.float32(0.0))


register_verb("pick", _pick, _pick_done)
register_verb("place", _place, _release_done)
register_verb("put down", _put_down, _release_done)
register_verb("press", _press, _press_done)
register_verb("remain", _remain)
register_verb("home", _home)


def _unsupported(ex, est, obs):
    return _remain(ex, est, obs)


# ----------------------------------------------------------------------------- executor
class Executor:
    """Scripted low-level policy bound to one ``envs.Env`` (static tables, renderer)."""

    def __init__(self, env, ik_iters: int = 12, on_defer: str = "oracle"):
        if on_defer not in ON_DEFER:
            import difflib
            close = difflib.get_close_matches(str(on_defer), ON_DEFER, n=1, cutoff=0.0)
            raise ValueError(f"on_defer: unknown value {on_defer!r}; valid: {', '.join(ON_DEFER)}"
                             + (f" (did you mean {close[0]!r}?)" if close else ""))
        self.on_defer = on_defer
        for mod in VERB_MODULES:
            try:
                importlib.import_module(mod)
            except ModuleNotFoundError as e:   # verbs of tasks not built yet fall back to "remain"
                if e.name != mod:
                    raise
        self.env = env
        self.scene = scene = env.scene
        self.ik_iters = ik_iters
        kinds = scene.obj_kind
        from envs.scene import objects
        self.grasp_z = np.array([grasp_height(k) for k in kinds], np.float32)
        self.rest_z = np.array(scene.obj_rest_z, np.float32)
        top = {"cube": 2 * objects.CUBE_HALF, "container": 0.091, "button": CAP_TOP, "target": 0.001,
               "bin": objects.BIN_H, "peg": 2 * objects.PEG_HALF, "box_hole": objects.BOXHOLE_H,
               "stick": objects.STICK_H}
        # top_z: height of the object's top above its resting *bottom*.
        self.top_z = np.array([top[k] for k in kinds], np.float32)
        self.lift_z = np.array([0.30 if k == "container" else 0.20 for k in kinds], np.float32)
        self.home_q = np.asarray(scene.home_q, np.float32)
        with jax.ensure_compile_time_eval():
            tcp, quat = controller.arm_fk(scene, jnp.asarray(self.home_q))
        self.home_tcp = np.asarray(tcp, np.float32)
        self.down_quat = np.asarray(quat, np.float32)
        # One switch branch per distinct verb function (unsupported kinds share "remain").
        always = lambda ex, est, obs: jnp.bool_(True)  # noqa: E731
        fns = [(_VERBS.get(a, _unsupported), _DONE.get(a, always)) for a in sg.ACTIONS]
        uniq = list(dict.fromkeys(fns))
        self.verbs = uniq
        self.verb_index = np.array([uniq.index(f) for f in fns], np.int32)
        robot = np.isin(scene.geom_entity, scene.robot_entities)
        self._robot_geom = robot

    # ---- back-projection
    def resolve(self, state, yx, exclude):
        """``<y, x>`` -> (object slot or -1, world point). Robot links and ``exclude`` (the held
        object) are transparent; a miss of every object gives the table point."""
        r = self.env.renderer
        phys = state.phys
        o, d = r.pixel_ray("front", yx, phys.xpos, phys.xquat)
        rgba = jnp.asarray(self.scene.geom_rgba)
        hide = jnp.asarray(self._robot_geom)
        geom_obj = jnp.asarray(self.env.geom_obj)
        hide = hide | ((geom_obj == exclude) & (exclude >= 0))
        rgba = rgba.at[:, 3].set(jnp.where(hide, 0.0, 1.0))
        dist, ent, point = r.raycast(o, d, phys.xpos, phys.xquat, rgba)
        ent_obj = jnp.asarray(self.env.entity_obj)
        slot = jnp.where(ent >= 0, ent_obj[jnp.maximum(ent, 0)], -1)
        return slot.astype(jnp.int32), point

    # ---- lifecycle
    def init(self, state) -> ExecState:
        obs = state.obs
        z = jnp.int32(0)
        return ExecState(sub=sg.empty(), cur=sg.by_template("remain static"), phase=z, phase_t=z, t=z,
                         slot=jnp.full((2,), -1, jnp.int32), point=jnp.zeros((2, 3)), held=jnp.int32(-1),
                         anchor=obs.tcp_pos, cmd_pos=obs.tcp_pos, q_cmd=obs.q, grip_cmd=jnp.float32(1.0),
                         retries=z, done=jnp.bool_(True), done_t=z, privileged=jnp.bool_(False),
                         n_privileged=z, aux=jnp.zeros(8))

    def begin(self, est: ExecState, sub: sg.SubgoalArray, state, ep=None) -> ExecState:
        """Hand over a new subgoal. The empty one starts the privileged expert (``on_defer="oracle"``,
        needs ``ep``) or holds still (``on_defer="hold"``)."""
        empty = sub.tid == sg.EMPTY
        if self.on_defer == "hold":
            cur = jax.tree.map(lambda h, s: jnp.where(empty, h, s), sg.by_template("remain static"), sub)
            est = self._start(est.replace(sub=sub, privileged=jnp.bool_(False)), cur, state)
            return est.replace(aux=est.aux.at[HOLD_FLAG].set(empty.astype(jnp.float32)))
        est = est.replace(sub=sub, privileged=empty)
        cur = jax.tree.map(lambda e, s: jnp.where(empty, e, s), self._expert(ep, state), sub) if ep is not None else sub
        est = est.replace(n_privileged=est.n_privileged + empty)
        return self._start(est, cur, state)

    def _expert(self, ep, state):
        sub, _ = self.env.expert(ep, state)
        return sub

    def _start(self, est, cur, state):
        obs = state.obs
        held_any = jnp.any(obs.grasped)
        held = jnp.where(held_any, jnp.argmax(obs.grasped), -1).astype(jnp.int32)
        s_pix, p_pix = self.resolve(state, cur.yx, held)               # both coordinate slots at once
        priv = cur.obj >= 0
        p_obj = obs.obj_pos[jnp.maximum(cur.obj, 0)]
        use = jnp.arange(sg.MAX_COORDS) < cur.n_coords
        slot = jnp.where(priv, cur.obj, jnp.where(use, s_pix, -1)).astype(jnp.int32)
        point = jnp.where(priv[:, None], p_obj, p_pix)
        hs = jnp.maximum(held, 0)
        bottom = obs.obj_pos[hs, 2] - jnp.asarray(self.rest_z)[hs]
        offset = jnp.where(held >= 0, obs.tcp_pos[2] - bottom, PAD_BELOW_TCP + 0.02)
        yaw_now = quat_yaw(quat_mul(obs.tcp_quat, jnp.asarray(self.down_quat) * jnp.array([1.0, -1, -1, -1])))
        aux = jnp.zeros(8).at[0].set(yaw_now).at[1].set(offset).at[2].set(obs.tcp_pos[2])
        # A put-down / remain step latches the current spot; others latch on their grasp.
        anchor = jnp.where(held >= 0, obs.obj_pos[hs], obs.tcp_pos)
        # A put-down lowers the held object straight below where the hand was *commanded*: the
        # IK's error grows with height (~1.5 cm at a 0.3 m container lift), so the measured spot
        # set a lifted container down 1.5 cm off, onto the cube it had hidden.
        ik_err = jnp.where(est.t > 0, est.cmd_pos - obs.tcp_pos, 0.0).at[2].set(0.0)
        anchor = jnp.where((cur.action == sg.A["put down"]) & (held >= 0), anchor + ik_err, anchor)
        anchor = jnp.where(cur.action == sg.A["remain"], obs.tcp_pos, anchor)
        return est.replace(cur=cur, phase=jnp.int32(0), phase_t=jnp.int32(0), t=jnp.int32(0), slot=slot,
                           point=point, held=held, anchor=anchor, cmd_pos=obs.tcp_pos, retries=jnp.int32(0),
                           done=jnp.bool_(False), aux=aux)

    def waypoints(self, est, obs) -> Waypoints:
        branches = [lambda e, o, f=f: f(self, e, o) for f, _ in self.verbs]
        return jax.lax.switch(self._branch(est), branches, est, obs)

    def _branch(self, est):
        return jnp.asarray(self.verb_index)[jnp.clip(est.cur.action, 0, len(sg.ACTIONS) - 1)]

    def _done_check(self, est, obs):
        branches = [lambda e, o, f=f: jnp.asarray(f(self, e, o), bool) for _, f in self.verbs]
        return jax.lax.switch(self._branch(est), branches, est, obs)

    def act(self, est: ExecState, state, ep=None):
        """One control step -> (action f32[8], new ExecState)."""
        obs = state.obs
        # The privileged expert continues with its next step once one completes.
        if ep is not None:
            nxt = jax.tree.map(lambda n, c: jnp.where(est.privileged & est.done, n, c),
                               self._start(est.replace(n_privileged=est.n_privileged + 1),
                                           self._expert(ep, state), state), est)
            est = nxt
        wp = self.waypoints(est, obs)
        k = jnp.minimum(est.phase, P - 1)
        target = wp.pos[k]
        delta = target - est.cmd_pos
        dist = jnp.linalg.norm(delta)
        step = wp.speed[k] * DT
        cmd = jnp.where(dist <= step, target, est.cmd_pos + delta * step / jnp.maximum(dist, 1e-9))
        grip = wp.grip[k]
        reached = (jnp.linalg.norm(obs.tcp_pos - target) < wp.tol[k]) & (dist <= step)
        phase_t = jnp.where(reached | (est.phase_t > 0), est.phase_t + 1, 0)
        timeout = est.t > 0
        stuck = phase_t == 0
        advance = ((phase_t > wp.wait[k]) | ((est.t - est.done_t) > 10 ** 6)) & ~est.done
        # press bookkeeping: cap went down (TCP low enough) -> aux[3]
        low = obs.tcp_pos[2] < CAP_TOP + PAD_BELOW_TCP - 0.004
        aux = est.aux.at[3].set(jnp.where((est.cur.action == sg.A["press"]) & low, 1.0, est.aux[3]))
        # grasp-yaw latch when the gripper starts closing on a pick (phase 2)
        entering2 = advance & (est.phase == 1) & (est.cur.action == sg.A["pick"])
        aux = aux.at[0].set(jnp.where(entering2, wp.yaw, aux[0]))
        anchor = jnp.where(entering2, target, est.anchor)
        phase_stuck = (est.phase_t == 0) & (est.t - est.aux[4] > PHASE_TIMEOUT)
        advance = advance | (phase_stuck & ~est.done)
        phase = jnp.where(advance, est.phase + 1, est.phase)
        aux = aux.at[4].set(jnp.where(advance, est.t.astype(jnp.float32), aux[4]))
        phase_t = jnp.where(advance, 0, phase_t)
        finished = (phase >= wp.n) & ~est.done
        ok = self._done_check(est.replace(aux=aux), obs)
        retry = finished & ~ok & (est.cur.action == sg.A["pick"]) & (est.retries < MAX_RETRIES)
        phase = jnp.where(retry, 0, jnp.minimum(phase, wp.n))
        done = est.done | (finished & ~retry & (aux[HOLD_FLAG] < 0.5))
        quat = quat_mul(yaw_quat(wp.yaw), jnp.asarray(self.down_quat))
        q = controller.ik(self.scene, est.q_cmd, cmd, quat, iters=self.ik_iters)
        action = jnp.concatenate([q, grip[None]])
        est = est.replace(phase=phase, phase_t=phase_t, t=est.t + 1, cmd_pos=cmd, q_cmd=q, grip_cmd=grip,
                          retries=est.retries + retry, done=done, anchor=anchor,
                          done_t=jnp.where(done & ~est.done, est.t + 1, est.done_t), aux=aux)
        del timeout, stuck
        return action, est


# ----------------------------------------------------------------------------- policy
@dataclasses.dataclass(frozen=True)
class ScriptedPolicy(Policy):
    """Policy ``scripted`` (``policies.base`` protocol): the executor above, one subgoal at a time;
    ``done`` is its completion from proprioception. It is its own demonstration robot
    (``executor``), so a Video* task's rollout starts from the state the demonstration left."""
    name = "scripted"
    ik_iters: int = 12
    on_defer: str = "oracle"
    executor: Optional[Executor] = unkeyed()

    def bind(self, env, task, split, mesh) -> "ScriptedPolicy":
        return dataclasses.replace(self, executor=Executor(env, ik_iters=self.ik_iters, on_defer=self.on_defer))

    def init(self, ep, s) -> ExecState:
        return self.executor.init(s)

    def begin(self, state: ExecState, subgoal: sg.SubgoalArray, s, ep) -> ExecState:
        return self.executor.begin(state, subgoal, s, ep)

    def act(self, state: ExecState, s, ep):
        action, state = self.executor.act(state, s, ep)
        return action, state, state.done

    def privileged_steps(self, state: ExecState):
        return state.n_privileged

    def target_slot(self, state: ExecState):
        return state.slot[0]

    def with_on_defer(self, on_defer: str) -> "ScriptedPolicy":
        return self if on_defer == self.on_defer else dataclasses.replace(self, on_defer=on_defer)
