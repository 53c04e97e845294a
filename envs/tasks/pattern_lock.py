"""PatternLock (Imitation): retrace, with the stick tool, the pattern the demonstration drew.

Scene (capacities): the Panda holding a stick (tool tip = TCP), 25 target discs. Grid of
n x n cells 0.1 m apart (easy 3, medium 4, hard 5), centred at x in [-0.10, -0.06], |y| <=
0.02, axis-aligned (grid rows along the robot's forward axis). Pattern: a self-avoiding
8-connected walk of L cells (easy 2-4, medium 3-5, hard 4-8) from a random start cell.

Demonstration (``DEMO_STEPS`` ticks): the robot lowers the tip onto the start cell
("move to the top of ... target" with the stick = lift, go over, lower to the trace
height), traces the pattern with "move {direction}" steps (one cell each), then returns
the tip to the start cell the same way. So the rollout starts with the tip on the start
cell, as the demonstration did.

A *visit* is the tip within 1 cm (xy) of a cell centre with z < 0.1 m. Sub-checks (L
stages): visit the pattern's cells in order (the start cell passes at once). Failure: a
visit of any cell that is neither the next nor the current one (``wrong_target``).

Oracle: "move {direction}" from cell k-1 to cell k (robot frame: forward +x, left +y);
"remain static" before and after.
Instruction: "watch the video carefully, then use the stick attached to the robot to
retrace the same pattern".
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import vocab
from envs.scene.builder import SceneSpec
from envs.tasks import base, perceptual
from envs.tasks import subgoal as sg
from envs.tasks.base import Progress, Task

MAX_N = 5
MAX_LEN = 8
CELL = 0.1
VISIT_R, VISIT_Z = 0.01, 0.1
MOVE_TOP = "move to the top of the {side}-side target at <> for the {nth} time"
MOVE_DIR = "move {direction}"
# (di, dj) -> index in vocab.DIRECTIONS (i: +x forward, j: +y left)
_DIR = {(1, 0): "forward", (-1, 0): "backward", (0, 1): "left", (0, -1): "right", (1, 1): "forward-left",
        (1, -1): "forward-right", (-1, 1): "backward-left", (-1, -1): "backward-right"}
DIR_INDEX = np.full((3, 3), -1, np.int32)
for (di, dj), name in _DIR.items():
    DIR_INDEX[di + 1, dj + 1] = vocab.DIRECTIONS.index(name)
STEPS = np.array([d for d in _DIR], np.int32)           # [8, 2]


def sample_walk(key, n, length):
    """Self-avoiding 8-connected walk on an n x n grid: cells int32[MAX_LEN, 2] (row i, col j),
    valid length (may stop early when boxed in; >= 2 always)."""
    k0, key = jax.random.split(key)
    start = jax.random.randint(k0, (2,), 0, n)
    cells = jnp.zeros((MAX_LEN, 2), jnp.int32).at[0].set(start)
    visited = jnp.zeros((MAX_N, MAX_N), bool).at[start[0], start[1]].set(True)
    cur, ok_len = start, jnp.int32(1)
    for s in range(1, MAX_LEN):
        nxt = cur[None] + jnp.asarray(STEPS)
        inside = jnp.all((nxt >= 0) & (nxt < n), axis=-1)
        free = inside & ~visited[jnp.clip(nxt[:, 0], 0, MAX_N - 1), jnp.clip(nxt[:, 1], 0, MAX_N - 1)]
        k = jax.random.categorical(jax.random.fold_in(key, s), jnp.where(free, 0.0, -jnp.inf))
        go = jnp.any(free) & (s < length) & (ok_len == s)
        cur = jnp.where(go, nxt[k], cur)
        cells = cells.at[s].set(jnp.where(go, nxt[k], cells[s - 1]))
        visited = jnp.where(go, visited.at[cur[0], cur[1]].set(True), visited)
        ok_len = ok_len + go.astype(jnp.int32)
    return cells, ok_len


class PatternLock(Task):
    name = "PatternLock"
    short = "Pattern Lock"
    suite = "Imitation"
    spec = SceneSpec(target=MAX_N * MAX_N, tool="stick")
    demo_steps = 320
    demo_plan_len = MAX_LEN + 1
    FAIL_REASONS = ("wrong_target",)

    def sample(self, key, difficulty):
        scene = self.scene
        targets = self.slots("target")
        k1, k2, k3 = jax.random.split(key, 3)
        n = difficulty + 3
        lo = jnp.array([2, 3, 4])[difficulty]
        hi = jnp.array([4, 5, 8])[difficulty]
        length = jax.random.randint(k1, (), lo, hi + 1)
        cells, length = sample_walk(k2, n, length)
        centre = jax.random.uniform(k3, (2,), minval=jnp.array([-0.10, -0.02]), maxval=jnp.array([-0.06, 0.02]))
        ij = jnp.stack(jnp.meshgrid(jnp.arange(MAX_N), jnp.arange(MAX_N), indexing="ij"), -1).reshape(-1, 2)
        xy = centre + (ij - (n - 1) / 2.0) * CELL
        active = jnp.all(ij < n, axis=-1)
        nobj = scene.nobj
        pos = jnp.zeros((nobj, 3)).at[targets].set(perceptual.with_z(xy, 0.0))
        act = jnp.zeros(nobj, bool).at[targets].set(active)
        color = jnp.full(nobj, -1, jnp.int32).at[targets].set(perceptual.colour_index("grey"))
        slot = targets[0] + cells[:, 0] * MAX_N + cells[:, 1]
        d = cells[1:] - cells[:-1]
        dirs = jnp.asarray(DIR_INDEX)[jnp.clip(d[:, 0] + 1, 0, 2), jnp.clip(d[:, 1] + 1, 0, 2)]
        p = dict(n=jnp.asarray(n, jnp.int32), length=length, cells=cells, cell_slot=slot.astype(jnp.int32),
                 dirs=dirs.astype(jnp.int32))
        return self.new_episode(key, 0, difficulty, act, pos, jnp.zeros(nobj), color, length, p)

    def demo_plan(self, ep):
        start = ep.p["cell_slot"][0]
        go = sg.by_template(MOVE_TOP, obj=(start, -1), side="left", nth="first")
        moves = [sg.by_template(MOVE_DIR, direction=ep.p["dirs"][k]) for k in range(MAX_LEN - 1)]
        subs = [go] + moves + [go]
        plan = sg.stack(subs)
        # the return-to-start step sits right after the last move
        n_moves = ep.p["length"] - 1
        idx = jnp.arange(self.demo_plan_len)
        order = jnp.where(idx <= n_moves, idx, jnp.where(idx == n_moves + 1, MAX_LEN, idx))
        plan = jax.tree.map(lambda x: x[order], plan)
        return plan, n_moves + 2

    def tip_visits(self, ep, obs):
        targets = self.slots("target")
        d = jnp.linalg.norm(obs.obj_pos[targets, :2] - obs.tcp_pos[:2], axis=-1)
        return (d < VISIT_R) & (obs.tcp_pos[2] < VISIT_Z) & ep.obj_active[targets]

    def progress(self, ep, ts, obs):
        targets = self.slots("target")
        vis = self.tip_visits(ep, obs)
        s = jnp.minimum(ts.stage, MAX_LEN - 1)
        want = ep.p["cell_slot"][s] - targets[0]
        prev = ep.p["cell_slot"][jnp.maximum(s - 1, 0)] - targets[0]
        idx = jnp.arange(len(targets))
        adv = vis[want]
        wrong = jnp.any(vis & (idx != want) & (idx != prev))
        return Progress(adv, wrong, jnp.int32(self.reason_code("wrong_target")), ts.m)

    def oracle(self, ep, ts, obs):
        s = ts.stage
        k = jnp.clip(s - 1, 0, MAX_LEN - 2)
        subs = [sg.by_template(MOVE_DIR, direction=ep.p["dirs"][k]), sg.by_template("remain static")]
        idle = (s == 0) | (s >= ep.n_stages) | (ts.status != base.RUNNING)
        return jax.tree.map(lambda *xs: jnp.stack(xs)[idle.astype(jnp.int32)], *subs)

    def instruction(self, ep):  # host
        return "watch the video carefully, then use the stick attached to the robot to retrace the same pattern"

    def tracked(self, ep):  # host
        t = self.slots("target")
        n = int(ep.p["n"])
        return [base.Tracked(int(t[i * MAX_N + j]), f"grey target (flat grey disc, row {i + 1}, column {j + 1})")
                for i in range(n) for j in range(n)]


TASK = PatternLock()
