"""Shared helpers of the cube tasks (Reference suite): layouts, colours, cube swaps, subgoals."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import vocab
from envs.tasks import base, events
from envs.tasks import subgoal as sg

PICK_IDX = "pick up the {idx} {color} cube at <>"
PICK_NTH = "pick up the {color} cube at <> for the {nth} time"
PICK_CORRECT = "pick up the correct cube at <> for the {nth} time"
PICK_HIGHLIGHT = "pick up the {idx} highlighted cube at <>, which is {color}"
PLACE_ON = "place the {color} cube onto the target at <>"
PUT_DOWN_CUBE = "put down the cube"
PRESS = "press the button at <>"
PRESS_STOP = "press the button at <> to stop"
REMAIN = "remain static"

COLOR_IDX = np.array([vocab.COLORS.index(c) for c in base.CUBE_COLORS], np.int32)


def cell_layout(key, xs, ys, n, jitter=0.01):
    """n distinct random cells of the grid xs x ys (+- jitter): xy [n, 2]."""
    grid = np.stack(np.meshgrid(np.asarray(xs, np.float32), np.asarray(ys, np.float32), indexing="ij"), -1)
    grid = grid.reshape(-1, 2)
    k1, k2 = jax.random.split(key)
    cells = jax.random.permutation(k1, grid.shape[0])[:n]
    return jnp.asarray(grid)[cells] + jax.random.uniform(k2, (n, 2), minval=-jitter, maxval=jitter)


def distinct_colors(key, n):
    """n distinct cube colours (indices into vocab.COLORS)."""
    return jnp.asarray(COLOR_IDX)[jax.random.permutation(key, len(COLOR_IDX))[:n]]


def button_xy(key):
    """A button beside the workspace, on the robot's left or right."""
    k1, k2 = jax.random.split(key)
    side = jnp.where(jax.random.bernoulli(k1), 1.0, -1.0)
    return jnp.array([-0.10, 0.0]) + jnp.array([0.0, 0.32]) * side + \
        jax.random.uniform(k2, (2,), minval=-0.02, maxval=0.02)


CUBE_SWAP_TICKS = 50
_RISE, _MOVE = 12, 26


def cube_swap_refs(t, t0, pa, pb, low=0.07, high=0.13):
    """Reference (pos, vel) of two cubes exchanging places (a lifted by ``low``, b by ``high``
    so they pass one above the other and above every resting cube): rise 12 ticks, move 26,
    lower 12. pa/pb: [3] start positions (rest height). Returns (qa, va, qb, vb, active)."""
    dt = base.DT
    u = (t - t0).astype(jnp.float32)
    up, dup = events.smooth(u / _RISE)
    mv, dmv = events.smooth((u - _RISE) / _MOVE)
    dn, ddn = events.smooth((u - _RISE - _MOVE) / (CUBE_SWAP_TICKS - _RISE - _MOVE))
    z = up - dn
    vz = (dup / _RISE - ddn / (CUBE_SWAP_TICKS - _RISE - _MOVE)) / dt
    d = pb - pa
    ez = jnp.array([0.0, 0.0, 1.0])
    qa = pa + d * mv + ez * low * z
    qb = pb - d * mv + ez * high * z
    va = d * dmv / _MOVE / dt + ez * low * vz
    vb = -d * dmv / _MOVE / dt + ez * high * vz
    active = (u >= 0) & (u < CUBE_SWAP_TICKS + 4)
    return qa, va, qb, vb, active


def ordinal_slot(n):
    """1-based count -> index into vocab.ORDINALS (device)."""
    return jnp.clip(jnp.asarray(n, jnp.int32) - 1, 0, len(vocab.ORDINALS) - 1)


def pick_by_slot(text, obj, **slots):
    return sg.by_template(text, obj=(obj, -1), **slots)


def select(i, subs):
    """subs[i] for a traced index i (all SubgoalArrays)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs)[jnp.clip(i, 0, len(subs) - 1)], *subs)


def number_word(n: int) -> str:
    return base.NUMBER_WORDS[n] if 0 <= n < len(base.NUMBER_WORDS) else str(n)
