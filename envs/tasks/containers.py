"""Shared machinery of the four container (Permanence) tasks.

Scene: 3 cubes, containers (open-bottom boxes that cover a cube; lifted by their knob),
buttons for the Button* variants. Cube i (i < 3) starts under container slot i's footprint
(the cube-to-container assignment is random through the layout cells).

Live events (PD wrenches, see ``envs.tasks.events``):
- reveal: every active container rises 0.12 m off its cube, stays up, comes back down
  (Video*: the demonstration starts with the containers up, so the first frame shows the
  cubes; Button*: the reveal starts 2 ticks after the first press);
- swaps: a pair of containers exchange places over 50 ticks on mirrored curves that bow
  to opposite sides (between or around third containers, centres always >= SWAP_CLEAR
  apart), raised 5 mm; the cube under
  each one is carried with it (raised 3 mm) so it stays covered. Swap s starts at
  ``swap_t0 + 50 s``.

Sub-checks are a per-episode program of stages (``stage_kind``/``stage_obj``): PRESS_ANY,
PRESS_BOTH, LIFT (container z > 0.15 m), PUT_DOWN (released, low, still: ``base.put_down``). Failure: any
container other than the current stage's one is raised (grasped and > 3 cm up) or lifted
(z > 0.15 m), or a container is raised before the presses are done.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.scene.builder import SceneSpec
from envs.tasks import base, events
from envs.tasks import subgoal as sg
from envs.tasks.base import Live, Progress, Task

PRESS_ANY, PRESS_BOTH, LIFT, PUT_DOWN, NOSTAGE = range(5)
MAX_STAGES = 5
MAX_SWAPS = 3
SWAP_TICKS = 50
REVEAL_H, REVEAL_RISE, REVEAL_HOLD, REVEAL_FALL = 0.12, 12, 14, 22
REVEAL_TICKS = REVEAL_RISE + REVEAL_HOLD + REVEAL_FALL
N_CUBES = 3
# Swap geometry. Two containers (outer half-width 0.035 m, yaw +-0.25 rad) touch at a centre
# distance of at most 2 * 0.035 * sqrt(2) = 0.099 m; swap paths keep SWAP_CLEAR between any two
# centres (wall-wall contacts between the light PD-driven containers kicked them off their
# cubes and blew worlds up). The triangle and square are sized so that a pair can pass between
# the others: the third vertex is 0.866 side (triangle) / 0.707 side (square diagonal) from the
# pair's line, which must be >= 1.5 SWAP_CLEAR.
SWAP_CLEAR = 0.11
TRIANGLE_SIDE, SQUARE_SIDE = 0.20, 0.24

PICK_CONTAINER = "pick up the container at <> that hides the {color} cube"
PUT_DOWN_CONTAINER = "put down the container"
REMAIN = "remain static"

# Grid for VideoUnmask / ButtonUnmask: 3 rows (x) by 5 columns (y), 0.11 m apart.
GRID_X = np.array([-0.20, -0.09, 0.02], np.float32)
GRID_Y = np.array([-0.22, -0.11, 0.0, 0.11, 0.22], np.float32)
GRID = np.stack(np.meshgrid(GRID_X, GRID_Y, indexing="ij"), -1).reshape(-1, 2)


def grid_layout(key, n_active, n_cap):
    """Container xy [n_cap, 2] in random distinct grid cells (jitter +-1 cm), first ``n_active`` used."""
    k1, k2 = jax.random.split(key)
    cells = jax.random.permutation(k1, GRID.shape[0])[:n_cap]
    xy = jnp.asarray(GRID)[cells] + jax.random.uniform(k2, (n_cap, 2), minval=-0.01, maxval=0.01)
    return xy


def shape_layout(key, shape):
    """Swap layouts: shape 0 line (3), 1 triangle (3), 2 square (4). xy [4, 2] (unused last for 3)."""
    k1, k2 = jax.random.split(key)
    line = jnp.array([[0.0, -0.15], [0.0, 0.0], [0.0, 0.15], [0.0, 0.0]])
    s = TRIANGLE_SIDE
    tri = jnp.array([[-s * 0.433, -s / 2], [-s * 0.433, s / 2], [s * 0.433, 0.0], [0.0, 0.0]])
    q = SQUARE_SIDE / 2
    square = jnp.array([[-q, -q], [-q, q], [q, q], [q, -q]])
    xy = jnp.stack([line, tri, square])[shape]
    ang = jax.random.uniform(k1, (), minval=-0.3, maxval=0.3)
    rot = jnp.array([[jnp.cos(ang), -jnp.sin(ang)], [jnp.sin(ang), jnp.cos(ang)]])
    shift = jnp.array([-0.08, 0.0]) + jax.random.uniform(k2, (2,), minval=-0.02, maxval=0.02)
    return xy @ rot.T + shift


def swap_plan(key, xy0, n_active, n_swaps):
    """Random swaps of distinct pairs among the first ``n_active`` containers.

    Returns pairs int32[MAX_SWAPS, 2], stage positions f32[MAX_SWAPS + 1, n, 2] (container
    positions before each swap) and bows f32[MAX_SWAPS] (metres)."""
    n = xy0.shape[0]
    pairs, stages, bows = [], [xy0], []
    pos = xy0
    prev = jnp.array([-1, -1])
    for s in range(MAX_SWAPS):
        key, k = jax.random.split(key)
        # a random pair, not the same as the previous swap
        logits = jnp.where(jnp.arange(n) < n_active, 0.0, -jnp.inf)
        a = jax.random.categorical(jax.random.fold_in(k, 0), logits)
        logits_b = jnp.where(jnp.arange(n) == a, -jnp.inf, logits)
        same = lambda b: ((a == prev[0]) & (b == prev[1])) | ((a == prev[1]) & (b == prev[0]))  # noqa: E731
        b0 = jax.random.categorical(jax.random.fold_in(k, 1), logits_b)
        b1 = jax.random.categorical(jax.random.fold_in(k, 2), jnp.where(jnp.arange(n) == b0, -jnp.inf, logits_b))
        b = jnp.where(same(b0) & (n_active > 2), b1, b0)
        pa, pb = pos[a], pos[b]
        d = pb - pa
        nrm = jnp.stack([-d[1], d[0]]) / (jnp.linalg.norm(d) + 1e-9)
        others = (jnp.arange(n) != a) & (jnp.arange(n) != b) & (jnp.arange(n) < n_active)
        # distance of the other containers from the a-b segment, measured across it
        rel = pos - (pa + pb) / 2
        across = jnp.abs(rel @ nrm)
        along = jnp.abs(rel @ (d / (jnp.linalg.norm(d) + 1e-9)))
        near = others & (along < jnp.linalg.norm(d) / 2 + 0.05)
        clearance = jnp.min(jnp.where(near, across, 1.0))
        # pass between the others when there is room (the pair itself passes 2 * bow apart),
        # else around them; either way no two containers come closer than SWAP_CLEAR
        between = jnp.minimum(clearance - SWAP_CLEAR, 0.08)
        bow = jnp.where(between >= SWAP_CLEAR / 2, between, clearance + SWAP_CLEAR)
        on = s < n_swaps
        pos = jnp.where(on, pos.at[a].set(pb).at[b].set(pa), pos)
        pairs.append(jnp.stack([a, b]))
        stages.append(pos)
        bows.append(bow)
        prev = jnp.stack([a, b])
    return jnp.stack(pairs).astype(jnp.int32), jnp.stack(stages), jnp.stack(bows)


class ContainerTask(Task):
    """Base of VideoUnmask, ButtonUnmask, VideoUnmaskSwap, ButtonUnmaskSwap."""

    suite = "Permanence"
    n_containers = 15
    n_buttons = 0
    live_in_demo = True               # live events run on the demo clock (Video*) or the rollout clock
    FAIL_REASONS = ("wrong_container", "container_before_press")

    def __init__(self):
        super().__init__()
        self.spec = SceneSpec(cube=N_CUBES, container=self.n_containers, button=self.n_buttons)

    # ---- layout (subclasses): xy [n_containers, 2], n_active, n_swaps, pairs..., picks
    def assemble(self, key, difficulty, cont_xy, n_active, n_swaps, n_picks, button_xy=None):
        scene = self.scene
        kc, ky, kcol, kt, ks = jax.random.split(key, 5)
        cubes, conts, buttons = self.slots("cube"), self.slots("container"), self.slots("button")
        nobj, nc = scene.nobj, len(conts)
        pairs, stage_pos, bows = swap_plan(ks, cont_xy, n_active, n_swaps)
        colors = jax.random.permutation(kcol, len(base.CUBE_COLORS))[:N_CUBES]
        color_idx = jnp.asarray([base.vocab.COLORS.index(c) for c in base.CUBE_COLORS])[colors]
        yaw_c = jax.random.uniform(ky, (nc,), minval=-0.25, maxval=0.25)
        yaw_b = jax.random.uniform(jax.random.fold_in(ky, 1), (N_CUBES,), minval=-0.4, maxval=0.4)
        lift0 = REVEAL_H if (self.has_demo and self.live_in_demo) else 0.0
        pos = jnp.zeros((nobj, 3))
        pos = pos.at[conts].set(jnp.concatenate([cont_xy, jnp.full((nc, 1), lift0)], -1))
        pos = pos.at[cubes].set(jnp.concatenate([cont_xy[:N_CUBES], jnp.full((N_CUBES, 1), 0.02)], -1))
        yaw = jnp.zeros(nobj).at[conts].set(yaw_c).at[cubes].set(yaw_b)
        active = jnp.zeros(nobj, bool).at[cubes].set(True).at[conts].set(jnp.arange(nc) < n_active)
        color = jnp.full(nobj, -1, jnp.int32).at[cubes].set(color_idx)
        if len(buttons):
            pos = pos.at[buttons].set(jnp.concatenate([button_xy, jnp.zeros((len(buttons), 1))], -1))
            active = active.at[buttons].set(True)
        # which cubes are asked for
        k1, k2 = jax.random.split(kt)
        t1 = jax.random.randint(k1, (), 0, N_CUBES)
        t2 = (t1 + jax.random.randint(k2, (), 1, N_CUBES)) % N_CUBES
        # the container hiding cube i after all swaps: follow the final stage positions
        final = stage_pos[-1]
        cube_xy = cont_xy[:N_CUBES]
        # container j ends where the cube's container ends: cube i is under container i throughout
        hide1, hide2 = conts[0] + t1, conts[0] + t2
        kinds, objs = self.stage_program(n_picks, hide1, hide2)
        p = dict(target_cube=jnp.stack([t1, t2]).astype(jnp.int32), n_picks=jnp.asarray(n_picks, jnp.int32),
                 n_active=jnp.asarray(n_active, jnp.int32), n_swaps=jnp.asarray(n_swaps, jnp.int32),
                 pairs=pairs, stage_pos=stage_pos, bows=bows, stage_kind=kinds, stage_obj=objs)
        del final, cube_xy
        n_stages = jnp.sum(kinds != NOSTAGE)
        return self.new_episode(key, 0, difficulty, active, pos, yaw, color, n_stages, p)

    def stage_program(self, n_picks, hide1, hide2):
        pre = [PRESS_ANY] * (self.n_buttons >= 1) + [PRESS_BOTH] * (self.n_buttons >= 2)
        kinds = pre + [LIFT]
        objs = [-1] * len(pre) + [hide1]
        two = n_picks >= 2
        k = jnp.array(kinds + [PUT_DOWN, LIFT] + [NOSTAGE] * (MAX_STAGES - len(kinds) - 2), jnp.int32)
        k = jnp.where((jnp.arange(MAX_STAGES) >= len(kinds)) & ~two, NOSTAGE, k)
        o = jnp.array(objs + [0, 0] + [-1] * (MAX_STAGES - len(kinds) - 2), jnp.int32)
        o = o.at[len(kinds)].set(hide1).at[len(kinds) + 1].set(hide2)
        return k, o

    # ---- memory / clocks
    def init_memory(self, ep):
        demo_clock = self.has_demo and self.live_in_demo
        reveal_t0 = -REVEAL_RISE if demo_clock else 10 ** 6
        swap_t0 = REVEAL_TICKS - REVEAL_RISE + 6 if demo_clock else 10 ** 6
        return dict(press_t=jnp.full((2,), -1, jnp.int32), reveal_t0=jnp.int32(reveal_t0),
                    swap_t0=jnp.int32(swap_t0))

    def clock(self, ts):
        return jnp.where(ts.in_demo, ts.demo_t, ts.t) if self.live_in_demo else ts.t

    def live_active(self, ep, ts):
        """True while a reveal or a swap is running (the oracle waits)."""
        c = self.clock(ts)
        m = ts.m
        rev = (c >= m["reveal_t0"]) & (c < m["reveal_t0"] + REVEAL_TICKS + 6)
        sw = (c >= m["swap_t0"]) & (c < m["swap_t0"] + SWAP_TICKS * ep.p["n_swaps"] + 6)
        # swaps scheduled (both buttons pressed) but not started yet: wait for them too
        pending = (ep.p["n_swaps"] > 0) & (m["swap_t0"] < 10 ** 6) & (c < m["swap_t0"])
        phase_ok = ts.in_demo if self.live_in_demo else ~ts.in_demo
        return phase_ok & (rev | sw | pending)

    def demo_finished(self, ep, ts, obs):
        c = ts.demo_t
        m = ts.m
        return (c >= m["reveal_t0"] + REVEAL_TICKS + 6) & (c >= m["swap_t0"] + SWAP_TICKS * ep.p["n_swaps"] + 6)

    # ---- live events
    def events(self, ep, ts, obs):
        scene = self.scene
        cubes, conts = self.slots("cube"), self.slots("container")
        nc = len(conts)
        c = self.clock(ts)
        m = ts.m
        live = (ts.in_demo if self.live_in_demo else ~ts.in_demo)
        dz, vz, rev_on = events.lift_profile(c, m["reveal_t0"], REVEAL_RISE, REVEAL_HOLD, REVEAL_FALL, REVEAL_H)
        # swaps
        u = c - m["swap_t0"]
        k_done = jnp.clip(u // SWAP_TICKS, 0, ep.p["n_swaps"])
        xy = ep.p["stage_pos"][k_done]                     # [nc, 2] positions before/after
        vel = jnp.zeros((nc, 2))
        s = jnp.clip(u // SWAP_TICKS, 0, MAX_SWAPS - 1)
        in_swap = (u >= 0) & (u < SWAP_TICKS * ep.p["n_swaps"])
        a, b = ep.p["pairs"][s, 0], ep.p["pairs"][s, 1]
        start = ep.p["stage_pos"][s]
        pa3, pb3 = jnp.append(start[a], 0.0), jnp.append(start[b], 0.0)
        qa, va, qb, vb, _ = events.swap_paths(c, m["swap_t0"] + s * SWAP_TICKS, SWAP_TICKS, pa3, pb3,
                                              ep.p["bows"][s], lift=0.005)
        xy = jnp.where(in_swap, xy.at[a].set(qa[:2]).at[b].set(qb[:2]), xy)
        vel = jnp.where(in_swap, vel.at[a].set(va[:2]).at[b].set(vb[:2]), vel)
        lift = jnp.where(in_swap, jnp.zeros(nc).at[a].set(qa[2]).at[b].set(qb[2]), 0.0)
        vlift = jnp.where(in_swap, jnp.zeros(nc).at[a].set(va[2]).at[b].set(vb[2]), 0.0)
        pair_on = in_swap & ((jnp.arange(nc) == a) | (jnp.arange(nc) == b))
        active = ep.obj_active[conts]
        on_c = live & active & (rev_on | pair_on | (in_swap & False))
        ref = jnp.concatenate([xy, (dz + lift)[:, None]], -1)
        vref = jnp.concatenate([vel, (vz + vlift)[:, None]], -1)
        nobj = scene.nobj
        ref_pos = jnp.zeros((nobj, 3)).at[conts].set(ref)
        ref_vel = jnp.zeros((nobj, 3)).at[conts].set(vref)
        on = jnp.zeros(nobj, bool).at[conts].set(on_c)
        yaw0 = jnp.zeros(nobj).at[conts].set(base_yaw(ep.obj_quat[conts]))
        # cubes ride with their containers during a swap (kept 3 mm off the table)
        cube_on = live & pair_on[:N_CUBES]
        ref_pos = ref_pos.at[cubes].set(jnp.concatenate([xy[:N_CUBES], (0.023 + 0.0 * lift[:N_CUBES])[:, None]], -1))
        ref_vel = ref_vel.at[cubes].set(jnp.concatenate([vel[:N_CUBES], jnp.zeros((N_CUBES, 1))], -1))
        on = on.at[cubes].set(cube_on)
        yaw0 = yaw0.at[cubes].set(base_yaw(obs.obj_quat[cubes]))
        wrench = events.pd_wrench(scene, obs, on, ref_pos, ref_vel, yaw0)
        return Live(wrench, ep.obj_pos, ep.geom_rgba)

    # ---- checks
    def progress(self, ep, ts, obs):
        scene = self.scene
        conts = jnp.asarray(self.slots("container"))
        k = jnp.minimum(ts.stage, MAX_STAGES - 1)
        kind, obj = ep.p["stage_kind"][k], ep.p["stage_obj"][k]
        m = dict(ts.m)
        buttons = self.slots("button")
        if len(buttons):
            now = jnp.array([base.pressed(obs, i) for i in range(len(buttons))] + [False] * (2 - len(buttons)))
            m["press_t"] = jnp.where((m["press_t"] < 0) & now & ~ts.in_demo, ts.t, m["press_t"])
            first = jnp.where(m["press_t"] >= 0, m["press_t"], 10 ** 6).min()
            m["reveal_t0"] = jnp.where(first < 10 ** 6, first + 2, m["reveal_t0"])
            if self.n_buttons >= 2:
                both = jnp.all(m["press_t"][:2] >= 0)
                last = jnp.max(m["press_t"][:2])
                start = jnp.maximum(last + 4, first + 2 + REVEAL_TICKS + 4)
                m["swap_t0"] = jnp.where(both, start, m["swap_t0"])
            else:
                m["swap_t0"] = m["reveal_t0"] + REVEAL_TICKS + 4
        n_pressed = jnp.sum(m["press_t"] >= 0)
        adv = jnp.select([kind == PRESS_ANY, kind == PRESS_BOTH, kind == LIFT, kind == PUT_DOWN],
                         [n_pressed >= 1, n_pressed >= 2, base.lifted(obs, jnp.maximum(obj, 0)),
                          base.put_down(obs, scene, jnp.maximum(obj, 0))], False)
        up = jax.vmap(lambda c: base.raised(obs, scene, c) | base.lifted(obs, c))(conts)
        up = up & ep.obj_active[conts]
        allowed = jnp.where((kind == LIFT) | (kind == PUT_DOWN), obj, -1)
        wrong = jnp.any(up & (conts != allowed))
        before = (kind == PRESS_ANY) | (kind == PRESS_BOTH)
        reason = jnp.where(before, self.reason_code("container_before_press"), self.reason_code("wrong_container"))
        return Progress(adv, wrong, reason.astype(jnp.int32), m)

    # ---- oracle
    def oracle(self, ep, ts, obs):
        k = jnp.minimum(ts.stage, MAX_STAGES - 1)
        kind, obj = ep.p["stage_kind"][k], ep.p["stage_obj"][k]
        cubes = self.slots("cube")
        cube = cubes[0] + (obj - self.slots("container")[0])
        color = ep.obj_color[jnp.clip(cube, cubes[0], cubes[-1])]
        subs = [self.press_subgoal(0), self.press_subgoal(1),
                sg.by_template(PICK_CONTAINER, obj=(obj, -1), color=_color_slot(color)),
                sg.by_template(PUT_DOWN_CONTAINER), sg.by_template(REMAIN)]
        i = jnp.where(self.live_active(ep, ts) | (ts.status != base.RUNNING), NOSTAGE, kind)
        return jax.tree.map(lambda *xs: jnp.stack(xs)[i], *subs)

    def press_subgoal(self, k):
        buttons = self.slots("button")
        if len(buttons) == 0:
            return sg.by_template(REMAIN)
        if len(buttons) == 1:
            return sg.by_template("press the button at <>", obj=(int(buttons[0]), -1))
        return sg.by_template("press the {which} button at <>", obj=(int(buttons[min(k, 1)]), -1),
                              which=("first", "second")[min(k, 1)])

    # ---- host
    def tracked(self, ep):
        """Cubes (base default) plus the buttons, so a planner can ground the presses."""
        return super().tracked(ep) + [base.Tracked(int(b), "button (red round button)") for b in self.slots("button")]

    def instruction(self, ep):
        c = [base.color_name(ep.obj_color[self.slots("cube")[int(i)]]) for i in np.asarray(ep.p["target_cube"])]
        two = int(ep.p["n_picks"]) >= 2
        head = self.instruction_head()
        s = f"{head}pick up the container hiding the {c[0]} cube"
        if two:
            s += f", finally pick up another container hiding the {c[1]} cube"
        return s

    def instruction_head(self):
        return "watch the video carefully, then "

    def scheduled_events(self, ep, T):
        """Host: reveal (lift/lower) and swap events of the demonstration."""
        out = []
        conts = self.slots("container")
        if not (self.has_demo and self.live_in_demo):
            return out
        t_low = REVEAL_HOLD
        for j in range(int(ep.p["n_active"])):
            out.append({"t": 0, "kind": "lift", "obj": int(conts[j]), "onto": None})
            out.append({"t": t_low, "kind": "lower", "obj": int(conts[j]), "onto": None})
        t0 = REVEAL_TICKS - REVEAL_RISE + 6
        for s in range(int(ep.p["n_swaps"])):
            a, b = (int(conts[int(v)]) for v in ep.p["pairs"][s])
            out.append({"t": t0 + SWAP_TICKS * s, "kind": "swap", "obj": a, "onto": b})
        return [e for e in out if e["t"] < T]


def base_yaw(quat):
    from envs.tasks.geometry import quat_yaw
    return quat_yaw(quat)


def _color_slot(color_idx):
    """vocab.COLORS index -> SLOT_VALUES['color'] index (the same list)."""
    return jnp.asarray(color_idx, jnp.int32)
