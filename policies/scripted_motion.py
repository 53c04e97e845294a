"""Motion verbs of the scripted executor for the Counting and Imitation tasks (tasks-B).

Registered on import through ``policies.scripted.register_verb``; every verb is a pure
function ``(ex, est, obs) -> Waypoints`` recomputed each control step from the live
observation, the step's latched data (``est.anchor``: TCP or held object at step start,
``est.slot``/``est.point``: back-projected coordinate slots, ``est.aux[0]``: hand yaw at
step start) and the phase index. Like the core verbs they act on what the pixels hit and
what the scene shows (targets, sticks, the held object's pose); none reads the task.

Verbs
- ``move`` "move to the top of the {side}-side target at <> for the {nth} time": carry the
  held cube to ``HOVER_Z`` above the target (SwingXtimes: within 3 cm, z < 0.12). With the
  stick tool (no gripper) the same sentence means: lift, go over the target, lower the tip
  to ``TRACE_Z`` (the demonstration robot uses it to reach a pattern's or route's start).
- ``move`` "move {direction}": the stick tip moves one grid cell (``GRID_STEP`` per axis,
  robot frame: forward +x, left +y) at ``TRACE_Z``, snapped onto a target disc centre
  within ``SNAP_R`` of the nominal end point (so errors do not accumulate).
- ``route`` "move to the nearest {side} target by circling around the stick {winding}":
  the nearest target on that side without a stick on it, reached along an arc around the
  stick between (counter-clockwise = positive turn seen from above).
- ``hook`` "hook the cube at <> to the target at <> with the peg": the held peg is turned
  perpendicular to the cube->target direction, lowered behind the cube and dragged until
  the cube centre is on the target; then the peg is backed off and released (gripper open).
- ``push`` "close the gripper and push the cube at <> to the target at <>": the closed
  fingers push the cube's back face along the cube->target line; then back off and open.
- ``insert`` "insert the peg from the {side} side at <>": the held peg is turned so its
  free end points into the box tunnel from that side, its leading end brought level with
  the tunnel, pushed in until its centre is ``INSERT_DEPTH`` from the box centre (the
  finger pads stay outside the box face), and released.
- ``pick`` of a peg ("pick up the peg by grasping the {near|far} end at <>"): the fingers
  close across the peg ``PEG_GRASP_OFF`` from its centre towards the named end (near = the
  end closer to the robot base). Other picks keep the core verb.
- With a peg in hand (hook, insert, peg pick) the motions are gentler than the core verbs'
  (``PEG_LIFT_V``, ``PEG_CARRY_V``, ``PEG_ROT_RATE``: the arm's 20 Hz joint steps jolt a 24 g
  bar held by friction), the hand yaw is turned from the *current* yaw, rate limited, the
  way round that keeps joint 7 in range (``_turn``), and the hand is not lowered until it
  has turned (``ALIGN_TOL``); the peg's live pose sets every target; a peg lost from the
  fingers ends the verb with the gripper open (``_peg_lost``).
- ``place`` "put it into the bin at <>": released 1 cm above the bin's frame over the
  freest of four spots of its hole (cubes already inside are seen), so cubes do not stack.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import vocab
from envs.scene import objects
from envs.tasks import subgoal as sg
from envs.tasks.geometry import quat_mul, quat_to_mat, quat_yaw
from envs.tasks.perceptual import DIRECTION_TABLE
from policies import scripted
from policies.scripted import VMAX, VSLOW, _wp

HOVER_Z = 0.085          # TCP height (= held cube centre) above a target for "move to the top"
TRACE_Z = 0.03           # stick-tip height while tracing / routing
SAFE_Z = 0.16            # stick-tip height for transfers over the scene
GRID_STEP = 0.1          # metres per "move {direction}" (the pattern grid)
SNAP_R = 0.035
PEG_GRASP_OFF = 0.02     # grasp point from the peg centre towards the named end (pads stay on that half)
INSERT_DEPTH = 0.035     # peg centre this far from the box centre, on the entry side (checked: < 5 cm)
CARRY_V = 0.22           # m/s while swinging a held cube (fast stops shake it loose)
ROT_RATE = 0.10          # rad per control step of commanded hand yaw
PEG_ROT_RATE = 0.06      # the same with a peg in hand (a 10 cm bar held off its centre)
ALIGN_TOL = 0.08         # rad: a held peg is turned this close before it is lowered (hook, insert)
PEG_LIFT_V = 0.08       # m/s lifting / lowering a held peg (the arm's joint steps jolt it)
PEG_CARRY_V = 0.12       # m/s transit with a peg in hand (VMAX swings shook it out of the pads)
BASE_XY = np.array([-0.615, 0.0], np.float32)

_TID = {t.text: t.tid for t in vocab.TEMPLATES}
TID_MOVE_TOP = _TID["move to the top of the {side}-side target at <> for the {nth} time"]
TID_MOVE_DIR = _TID["move {direction}"]
TID_PEG_PICK = _TID["pick up the peg by grasping the {end} end at <>"]
TID_BIN = _TID["put it into the bin at <>"]
_SLOT = {k: i for i, k in enumerate(sg.SLOT_NAMES)}

_CORE_PICK = scripted._VERBS["pick"]
_CORE_PLACE = scripted._VERBS["place"]


# ----------------------------------------------------------------------------- helpers
def _select(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def _slot_value(est, name):
    return est.cur.slots[_SLOT[name]]


def _kind_mask(ex, kind):
    return jnp.asarray(np.array([k == kind for k in ex.scene.obj_kind], bool))


def _visible(obs):
    """Objects on the table (unused slots are parked ~2 m away)."""
    return jnp.linalg.norm(obs.obj_pos[:, :2], axis=-1) < 1.2


def _unit(v):
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def _angle(v):
    return jnp.arctan2(v[..., 1], v[..., 0])


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _hand_yaw(ex, obs):
    """Current hand yaw relative to the home grasp orientation (the executor's convention)."""
    return quat_yaw(quat_mul(obs.tcp_quat, jnp.asarray(ex.down_quat) * jnp.array([1.0, -1, -1, -1])))


def _ramp_yaw(est, goal, rate=ROT_RATE):
    """Commanded yaw moving from the step-start yaw towards ``goal`` at ``rate`` rad/step."""
    d = _wrap(goal - est.aux[0])
    return est.aux[0] + jnp.clip(d, -rate * est.t, rate * est.t)


Q7_LIMIT = 2.75          # |joint 7| the hand may turn to (range +-2.897, minus a margin)


def _turn(obs, d):
    """Signed hand-yaw turn for a wanted turn ``d`` (wrapped): the other way round (d -+ 2 pi)
    when turning by ``d`` would take joint 7 past its range (hand yaw = -q7 + const) and the
    other way does not; the IK would otherwise stop at the limit with the peg askew."""
    q7 = obs.q[6]
    alt = d - jnp.sign(d) * 2 * jnp.pi
    bad = jnp.abs(q7 - d) > Q7_LIMIT
    return jnp.where(bad & (jnp.abs(q7 - alt) <= Q7_LIMIT), alt, d)


def _yaw_step(ex, obs, d, rate):
    """Commanded yaw: the current hand yaw plus the limit-aware turn ``d``, rate limited."""
    return _hand_yaw(ex, obs) + jnp.clip(_turn(obs, d), -rate, rate)


def _xyz(xy, z):
    return jnp.array([xy[0], xy[1], z])


def _slot_xy(est, obs, i):
    s = est.slot[i]
    return jnp.where(s >= 0, obs.obj_pos[jnp.maximum(s, 0), :2], est.point[i, :2])


def _held_slot(ex, est, obs):
    """The held slot latched at step start, else the peg nearest the TCP."""
    pegs = _kind_mask(ex, "peg")
    d = jnp.where(pegs, jnp.linalg.norm(obs.obj_pos - obs.tcp_pos, axis=-1), jnp.inf)
    return jnp.where(est.held >= 0, est.held, jnp.argmin(d))


def _held_geometry(ex, est, obs):
    """Held peg relative to the TCP: (free-end direction xy = the peg's axis pointing away
    from the TCP, distance of its centre along that axis, dz). The axis, not the direction
    to the centre: with the grasp 1-2 cm from the centre a few mm of lateral offset turned
    that direction by up to 30 degrees and the peg met the tunnel askew. The held slot is
    the one latched at step start, else the peg nearest the TCP."""
    h = _held_slot(ex, est, obs)
    rel = obs.obj_pos[h] - obs.tcp_pos
    ax = _unit(quat_to_mat(obs.obj_quat[h])[:2, 0])
    along = jnp.dot(rel[:2], ax)
    f = ax * jnp.where(along >= 0, 1.0, -1.0)
    r = jnp.abs(along)
    # clamped to what a bar held between the pads can be: a live offset from a dropped peg
    # (z = target height - dz) would otherwise drive the TCP up without end
    return f, jnp.minimum(r, objects.PEG_HALF_LEN), jnp.clip(rel[2], -0.03, 0.01)


def _peg_lost(ex, est, obs):
    """The held peg is no longer between the fingers (its axis segment > 3 cm from the TCP)."""
    h = _held_slot(ex, est, obs)
    c = obs.obj_pos[h]
    a = quat_to_mat(obs.obj_quat[h])[:, 0]
    s = jnp.clip(jnp.dot(obs.tcp_pos - c, a), -objects.PEG_HALF_LEN, objects.PEG_HALF_LEN)
    return jnp.linalg.norm(obs.tcp_pos - (c + a * s)) > 0.03


def _abort_open(est, obs, wp):
    """Waypoints that open the gripper where the TCP is and rise (the verb ends released),
    used instead of ``wp`` once the held peg was lost."""
    up = obs.tcp_pos.at[2].set(jnp.maximum(obs.tcp_pos[2], 0.12))
    lost = _wp([(obs.tcp_pos, 1.0, 4, 1.0, VSLOW), (up, 1.0, 0, 0.03, VSLOW)], est.aux[0])
    return lost


# ----------------------------------------------------------------------------- move
def _move_top(ex, est, obs):
    t = _slot_xy(est, obs, 0)
    if ex.scene.has_gripper:
        return _wp([(_xyz(t, HOVER_Z), est.grip_cmd, 3, 0.01, CARRY_V)], est.aux[0])
    a = est.anchor
    return _wp([(_xyz(a[:2], jnp.maximum(a[2], SAFE_Z)), 1.0, 0, 0.015, VMAX),
                (_xyz(t, SAFE_Z), 1.0, 0, 0.012, VMAX),
                (_xyz(t, TRACE_Z), 1.0, 3, 0.004, VSLOW)], jnp.float32(0.0))


def _move_direction(ex, est, obs):
    d = jnp.asarray(DIRECTION_TABLE)[jnp.clip(_slot_value(est, "direction"), 0, 7)] * GRID_STEP
    goal = est.anchor[:2] + d
    tmask = _kind_mask(ex, "target") & _visible(obs)
    dist = jnp.where(tmask, jnp.linalg.norm(obs.obj_pos[:, :2] - goal, axis=-1), jnp.inf)
    j = jnp.argmin(dist)
    goal = jnp.where(dist[j] < SNAP_R, obs.obj_pos[j, :2], goal)
    return _wp([(_xyz(goal, TRACE_Z), est.grip_cmd, 2, 0.004, VSLOW)], est.aux[0])


def _move(ex, est, obs):
    return _select(est.cur.tid == TID_MOVE_DIR, _move_direction(ex, est, obs), _move_top(ex, est, obs))


# ----------------------------------------------------------------------------- route
ARC_POINTS = 6


def _route(ex, est, obs):
    a = est.anchor[:2]
    left = _slot_value(est, "side") == 0                    # SLOT_VALUES["side"] = (left, right)
    ccw = _slot_value(est, "winding") == 1                  # (clockwise, counterclockwise)
    vis = _visible(obs)
    sticks = _kind_mask(ex, "stick") & vis
    targets = _kind_mask(ex, "target") & vis
    p = obs.obj_pos[:, :2]
    d_stick = jnp.where(sticks[None], jnp.linalg.norm(p[:, None] - p[None], axis=-1), jnp.inf)
    free = targets & (jnp.min(d_stick, axis=1) > 0.02)
    side = (p[:, 1] - a[1]) * jnp.where(left, 1.0, -1.0)
    cand = free & (side > 0.02) & (jnp.linalg.norm(p - a, axis=-1) > 0.03)
    dist = jnp.where(cand, jnp.linalg.norm(p - a, axis=-1), jnp.inf)
    b = p[jnp.argmin(dist)]
    b = jnp.where(jnp.isfinite(jnp.min(dist)), b, a)
    mid = (a + b) / 2
    ds = jnp.where(sticks, jnp.linalg.norm(p - mid, axis=-1), jnp.inf)
    s = p[jnp.argmin(ds)]
    s = jnp.where(jnp.isfinite(jnp.min(ds)), s, mid)
    ra, rb = jnp.linalg.norm(a - s), jnp.linalg.norm(b - s)
    th_a, th_b = _angle(a - s), _angle(b - s)
    ccw_sweep = (th_b - th_a) % (2 * jnp.pi)
    sweep = jnp.where(ccw, ccw_sweep, ccw_sweep - 2 * jnp.pi)
    rows = []
    for k in range(1, ARC_POINTS):
        f = k / ARC_POINTS
        th = th_a + sweep * f
        r = ra + (rb - ra) * f
        rows.append((_xyz(s + r * jnp.stack([jnp.cos(th), jnp.sin(th)]), TRACE_Z), 1.0, 0, 0.012, VSLOW))
    rows.append((_xyz(b, TRACE_Z), 1.0, 2, 0.004, VSLOW))
    return _wp(rows, est.aux[0])


# ----------------------------------------------------------------------------- hook / push
CUBE_HALF = objects.CUBE_HALF
PEG_HALF = objects.PEG_HALF
PAD_HALF_X = 0.0095      # finger pad half-width along the hand x axis
HOOK_Z = 0.022           # held peg centre height while hooking (its bottom 1.2 cm above the table)
PUSH_Z = 0.018           # TCP height while pushing with the closed fingers
BACKOFF = 0.03


def _push_dir(est, obs):
    """Unit cube->target direction from the live cube, biased by the step-start direction
    (stays defined when the cube is almost on the target)."""
    c = _slot_xy(est, obs, 0)
    t = est.point[1, :2]
    d0 = _unit(t - est.point[0, :2])
    return _unit(t - c + 0.05 * d0), c, t


def _hook(ex, est, obs):
    d, c, t = _push_dir(est, obs)
    f_now, r_c, dz = _held_geometry(ex, est, obs)
    perp = jnp.stack([-d[1], d[0]])
    d_a = _turn(obs, _wrap(_angle(perp) - _angle(f_now)))
    d_b = _turn(obs, _wrap(_angle(-perp) - _angle(f_now)))
    use_a = jnp.abs(d_a) <= jnp.abs(d_b)
    f = jnp.where(use_a, perp, -perp)
    d_turn = jnp.where(use_a, d_a, d_b)
    yaw = _yaw_step(ex, obs, d_turn, PEG_ROT_RATE)
    hold = jnp.where(jnp.abs(d_turn) < ALIGN_TOL, 8, 10 ** 4)      # above the start until turned
    reach = r_c + 0.02                                     # contact point along the peg
    gap = CUBE_HALF + PEG_HALF + 0.004
    tcp_start = c - d * (gap + BACKOFF) - f * reach
    tcp_end = t - d * (CUBE_HALF + PEG_HALF) - f * reach
    z = HOOK_Z - dz
    back = tcp_end - d * BACKOFF
    wp = _wp([
        (_xyz(tcp_start, 0.10), -1.0, hold, 0.012, PEG_CARRY_V),
        (_xyz(tcp_start, z), -1.0, 2, 0.006, PEG_LIFT_V),
        (_xyz(tcp_end, z), -1.0, 2, 0.01, 0.06),
        (_xyz(back, z), -1.0, 0, 0.01, VSLOW),
        (_xyz(back, 0.06), -1.0, 0, 0.012, VSLOW),
        (_xyz(back, 0.06), 1.0, 8, 0.03, VSLOW),
        (_xyz(back, 0.15), 1.0, 0, 0.02, VSLOW),
    ], yaw)
    return _select(_peg_lost(ex, est, obs) & (est.phase < 5), _abort_open(est, obs, wp), wp)


def _push(ex, est, obs):
    d, c, t = _push_dir(est, obs)
    goal = _angle(d) - jnp.pi / 2                          # hand x (wide closed-finger face) along d
    goal = est.aux[0] + (_wrap(2 * (goal - est.aux[0])) / 2)   # nearest of goal, goal + pi
    yaw = _ramp_yaw(est, goal)
    gap = CUBE_HALF + PAD_HALF_X
    start = c - d * (gap + BACKOFF)
    end = t - d * (gap + 0.002)
    back = end - d * BACKOFF
    return _wp([
        (_xyz(start, 0.10), -1.0, 6, 0.012, VMAX),
        (_xyz(start, PUSH_Z), -1.0, 2, 0.006, VSLOW),
        (_xyz(end, PUSH_Z), -1.0, 2, 0.008, 0.06),
        (_xyz(back, PUSH_Z), -1.0, 0, 0.01, VSLOW),
        (_xyz(back, 0.10), -1.0, 0, 0.012, VSLOW),
        (_xyz(back, 0.10), 1.0, 6, 0.03, VSLOW),
    ], yaw)


# ----------------------------------------------------------------------------- insert
def _insert(ex, est, obs):
    boxes = _kind_mask(ex, "box_hole") & _visible(obs)
    s = est.slot[0]
    dist = jnp.where(boxes, jnp.linalg.norm(obs.obj_pos[:, :2] - est.point[0, :2], axis=-1), jnp.inf)
    b = jnp.where((s >= 0) & boxes[jnp.maximum(s, 0)], s, jnp.argmin(dist))
    bpos = obs.obj_pos[b]
    axis = quat_to_mat(obs.obj_quat[b])[:2, 1]            # tunnel along the box's local y
    left = _slot_value(est, "side") == 0
    e = axis * jnp.sign(axis[1] + 1e-6) * jnp.where(left, 1.0, -1.0)   # from the centre to the entry
    f_now, r_c, dz = _held_geometry(ex, est, obs)
    d_turn = _turn(obs, _wrap(_angle(-e) - _angle(f_now)))
    yaw = _yaw_step(ex, obs, d_turn, PEG_ROT_RATE)
    hold = jnp.where(jnp.abs(d_turn) < ALIGN_TOL, 6, 10 ** 4)       # outside the box until turned
    hole_z = objects.BOXHOLE_H / 2
    # the leading end (not the centre) level with the tunnel: a bar tilted a few degrees in
    # the pads otherwise met the tunnel's lip with its tip
    h = _held_slot(ex, est, obs)
    a3 = quat_to_mat(obs.obj_quat[h])[:, 0]
    tip_dz = jnp.clip(a3[2] * jnp.sign(jnp.dot(a3[:2], f_now) + 1e-9) * objects.PEG_HALF_LEN, -0.012, 0.012)
    z = hole_z - dz - tip_dz
    outside = bpos[:2] + e * (objects.BOXHOLE_OUTER + 2 * objects.PEG_HALF_LEN + 0.03)
    tcp_pre = outside + e * r_c
    # pushed in until the peg centre is INSERT_DEPTH from the box centre, but the finger pads
    # stay outside the box face (pads pressed into the face wedged the peg against the tunnel)
    tcp_end = bpos[:2] + e * jnp.maximum(INSERT_DEPTH + r_c, objects.BOXHOLE_OUTER + PAD_HALF_X + 0.004)
    wp = _wp([
        (_xyz(tcp_pre, 0.14), -1.0, hold, 0.012, PEG_CARRY_V),
        (_xyz(tcp_pre, z), -1.0, 3, 0.005, PEG_LIFT_V),
        (_xyz(tcp_end, z), -1.0, 2, 0.006, 0.05),
        (_xyz(tcp_end, z), 1.0, 8, 0.03, VSLOW),
        (_xyz(tcp_end, z + 0.10), 1.0, 0, 0.02, VSLOW),
    ], yaw)
    return _select(_peg_lost(ex, est, obs) & (est.phase < 3), _abort_open(est, obs, wp), wp)


# ----------------------------------------------------------------------------- pick / place overrides
def _peg_pick(ex, est, obs):
    s = jnp.maximum(est.slot[0], 0)
    c = obs.obj_pos[s]
    axis = _unit(quat_to_mat(obs.obj_quat[s])[:2, 0])
    head, tail = c[:2] + axis * objects.PEG_HALF_LEN, c[:2] - axis * objects.PEG_HALF_LEN
    base = jnp.asarray(BASE_XY)
    head_near = jnp.linalg.norm(head - base) < jnp.linalg.norm(tail - base)
    want_near = _slot_value(est, "end") != 1               # ("near", "far")
    sgn = jnp.where(head_near == want_near, 1.0, -1.0)
    g_live = jnp.concatenate([c[:2] + axis * sgn * PEG_GRASP_OFF, c[2:3] + 0.001])
    g = jnp.where(est.phase >= 2, est.anchor, g_live)
    # hand x (across which the fingers do not close) along the peg axis: of the two such yaws
    # (the fingers are symmetric) the nearer one joint 7 can reach, approached at ROT_RATE from
    # the current hand yaw (the IK cannot undo a half turn in one step: its rotation error
    # vanishes near 180 degrees, and a demo insert can leave joint 7 at its limit)
    want = _wrap(_angle(axis) - jnp.pi / 2 - _hand_yaw(ex, obs))
    turns = jnp.stack([_turn(obs, want), _turn(obs, _wrap(want + jnp.pi))])
    ok = jnp.abs(obs.q[6] - turns) <= Q7_LIMIT
    cost = jnp.where(ok, jnp.abs(turns), 10.0 + jnp.abs(turns))
    d_turn = turns[jnp.argmin(cost)]
    yaw = jnp.where(est.phase >= 2, est.aux[0], _yaw_step(ex, obs, d_turn, ROT_RATE))
    lift = jnp.asarray(ex.lift_z)[s]
    # above the peg until the hand has turned to the grasp yaw: a hand still turning while it
    # went down swept the open fingers 2 cm sideways into the peg and knocked it round
    turned = jnp.abs(d_turn) < ALIGN_TOL
    return _wp([
        (g.at[2].set(jnp.maximum(g[2] + 0.12, 0.18)), 1.0, jnp.where(turned, 0, 10 ** 4), 0.012, VMAX),
        (g, 1.0, 2, 0.006, VSLOW),
        (g, -1.0, 10, 0.02, VSLOW),
        (g.at[2].set(lift), -1.0, 2, 0.02, PEG_LIFT_V),
    ], yaw)


def _latched(ex, est, obs):
    """``est`` with a valid grasp latch. The executor latches the grasp point (``anchor``) and
    yaw (``aux[0]``) when phase 1 completes, but not when phase 1 ends by its timeout (the
    fingers stopped on something); then the latch still holds the step-start values and the
    pick would close and lift at the wrong place. Re-latch to the live grasp point."""
    s = jnp.maximum(est.slot[0], 0)
    live = obs.obj_pos[s] + jnp.array([0.0, 0.0, 1.0]) * jnp.asarray(ex.grasp_z)[s]
    bad = (est.phase >= 2) & (jnp.linalg.norm(est.anchor - live) > 0.05)
    yaw = scripted._grasp_yaw(obs.obj_quat[s])
    return est.replace(anchor=jnp.where(bad, live, est.anchor), aux=est.aux.at[0].set(jnp.where(bad, yaw, est.aux[0])))


def _pick(ex, est, obs):
    return _select(est.cur.tid == TID_PEG_PICK, _peg_pick(ex, est, obs), _CORE_PICK(ex, _latched(ex, est, obs), obs))


BIN_SPOT = 0.03


def _bin_put(ex, est, obs):
    bins = _kind_mask(ex, "bin") & _visible(obs)
    s = est.slot[0]
    dist = jnp.where(bins, jnp.linalg.norm(obs.obj_pos[:, :2] - est.point[0, :2], axis=-1), jnp.inf)
    b = jnp.where((s >= 0) & bins[jnp.maximum(s, 0)], s, jnp.argmin(dist))
    bxy = obs.obj_pos[b, :2]
    spots = bxy + BIN_SPOT * jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
    cubes = _kind_mask(ex, "cube") & (jnp.arange(ex.scene.nobj) != est.held)
    inside = cubes & jnp.all(jnp.abs(obs.obj_pos[:, :2] - bxy) < objects.BIN_HOLE, axis=-1)
    dd = jnp.linalg.norm(spots[:, None] - obs.obj_pos[None, :, :2], axis=-1)
    clear = jnp.min(jnp.where(inside[None], dd, 1.0), axis=1)
    spot = spots[jnp.argmax(clear)]
    down = objects.BIN_H + 0.01 + est.aux[1]
    yaw = est.aux[0]
    return _wp([
        (_xyz(spot, jnp.maximum(down + 0.08, 0.16)), -1.0, 0, 0.015, VMAX),
        (_xyz(spot, down), -1.0, 2, 0.008, VSLOW),
        (_xyz(spot, down), 1.0, 6, 0.03, VSLOW),
        (_xyz(spot, down + 0.10), 1.0, 0, 0.02, VSLOW),
    ], yaw)


def _place(ex, est, obs):
    return _select(est.cur.tid == TID_BIN, _bin_put(ex, est, obs), _CORE_PLACE(ex, est, obs))


def _released(ex, est, obs):
    return obs.grip > 0.06


def _arrived(ex, est, obs):
    return jnp.bool_(True)


scripted.register_verb("move", _move, _arrived)
scripted.register_verb("route", _route, _arrived)
scripted.register_verb("hook", _hook, _released)
scripted.register_verb("push", _push, _released)
scripted.register_verb("insert", _insert, _released)
scripted.register_verb("pick", _pick)
scripted.register_verb("place", _place)
