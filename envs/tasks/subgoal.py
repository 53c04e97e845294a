"""Structured, jittable subgoals: the device form of a vocabulary sentence.

``SubgoalArray`` is what the scripted executor consumes and what task oracles and
demonstration plans produce. The host turns sentences into it (``encode``) and back
(``sentence``); on device everything is int/float arrays with static shapes.

Fields
- tid: template id in ``envs.vocab.TEMPLATES``; ``EMPTY`` (-1) is the empty subgoal (the
  executor falls back to the task's privileged expert); ``HOME`` (-2) is internal (the
  demonstration robot returning to its home pose; never produced from a sentence).
- action: index in ``ACTIONS`` (= ``vocab.ACTIONS`` + ("home",)); -1 for the empty subgoal.
- yx: f32[2, 2] ``<y, x>`` pixels of the coordinate slots (row, column), n_coords used.
- slots: int32[NSLOT] value index of each named slot (``SLOT_NAMES`` order), -1 unused.
- obj: int32[2] privileged object slots. -1 (always, for sentences) means "resolve from
  the pixel"; the demonstration robot's plans name slots directly.
"""
from __future__ import annotations

from typing import Optional, Sequence

import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import vocab

EMPTY, HOME = -1, -2
ACTIONS = vocab.ACTIONS + ("home",)
A = {a: i for i, a in enumerate(ACTIONS)}
SLOT_NAMES = tuple(vocab.SLOT_VALUES)
NSLOT = len(SLOT_NAMES)
MAX_COORDS = 2


@struct.dataclass
class SubgoalArray:
    tid: jnp.ndarray
    action: jnp.ndarray
    yx: jnp.ndarray
    n_coords: jnp.ndarray
    slots: jnp.ndarray
    obj: jnp.ndarray


def make(tid, action, yx=None, n_coords=0, slots=None, obj=None) -> SubgoalArray:
    """Device constructor (all arguments may be traced)."""
    yx = jnp.zeros((MAX_COORDS, 2), jnp.float32) if yx is None else jnp.asarray(yx, jnp.float32).reshape(MAX_COORDS, 2)
    slots = jnp.full((NSLOT,), -1, jnp.int32) if slots is None else jnp.asarray(slots, jnp.int32)
    obj = jnp.full((2,), -1, jnp.int32) if obj is None else jnp.asarray(obj, jnp.int32)
    return SubgoalArray(jnp.asarray(tid, jnp.int32), jnp.asarray(action, jnp.int32), yx,
                        jnp.asarray(n_coords, jnp.int32), slots, obj)


def empty() -> SubgoalArray:
    return make(EMPTY, -1)


def home() -> SubgoalArray:
    return make(HOME, A["home"])


def template_id(text: str) -> int:
    return vocab.TEMPLATE_BY_TEXT[text].tid


def by_template(text: str, obj=(-1, -1), **slot_values) -> SubgoalArray:
    """Privileged subgoal of template ``text`` acting on object slots ``obj`` (device-safe:
    ``obj`` may be traced; slot values are host strings or traced indices)."""
    t = vocab.TEMPLATE_BY_TEXT[text]
    slots = [-1] * NSLOT
    for k, v in slot_values.items():
        slots[SLOT_NAMES.index(k)] = vocab.SLOT_VALUES[k].index(v) if isinstance(v, str) else v
    obj = jnp.asarray(obj, jnp.int32).reshape(-1)
    obj = jnp.concatenate([obj, jnp.full((2 - obj.shape[0],), -1, jnp.int32)]) if obj.shape[0] < 2 else obj
    return make(t.tid, A[t.action], None, t.n_coords, jnp.stack([jnp.asarray(s, jnp.int32) for s in slots]), obj)


def stack(subs: Sequence[SubgoalArray]) -> SubgoalArray:
    import jax
    return jax.tree.map(lambda *xs: jnp.stack(xs), *subs)


# ----------------------------------------------------------------------------- host
def encode(sentence: Optional[str]) -> SubgoalArray:  # host
    """Sentence (filled ``<y, x>``) -> SubgoalArray (numpy leaves). None / "" -> empty."""
    if sentence is None or not sentence.strip():
        return empty_np()
    ps = vocab.parse(sentence)
    t = ps.template
    if t.n_coords and not ps.filled:
        raise vocab.VocabError(f"subgoal {sentence!r}: coordinate slot <> is not filled with <y, x>")
    slots = np.full((NSLOT,), -1, np.int32)
    for k, v in ps.slots.items():
        slots[SLOT_NAMES.index(k)] = vocab.SLOT_VALUES[k].index(v)
    yx = np.zeros((MAX_COORDS, 2), np.float32)
    for i, c in enumerate(ps.coords[:MAX_COORDS]):
        yx[i] = c
    return SubgoalArray(np.int32(t.tid), np.int32(A[t.action]), yx, np.int32(len(ps.coords)), slots,
                        np.full((2,), -1, np.int32))


def sentence(sub: SubgoalArray, with_coords: bool = True) -> str:  # host
    """SubgoalArray (one, numpy) -> sentence; ``with_coords=False`` leaves ``<>`` slots."""
    tid = int(sub.tid)
    if tid == EMPTY:
        return ""
    if tid == HOME:
        return "<home>"
    t = vocab.TEMPLATES[tid]
    vals = {k: vocab.SLOT_VALUES[k][int(sub.slots[SLOT_NAMES.index(k)])] for k in t.slots}
    coords = [tuple(map(float, np.asarray(sub.yx)[i])) for i in range(t.n_coords)] if with_coords else ()
    return vocab.format_subgoal(t, coords, **vals)


_EMPTY_NP: Optional[SubgoalArray] = None


def empty_np(batch: Optional[int] = None) -> SubgoalArray:  # host
    """The empty subgoal with numpy leaves (fresh copies), or ``batch`` of them stacked
    ([batch, ...] leaves): host code builds per-slot subgoal batches from it without
    dispatching a device op per slot."""
    import jax
    global _EMPTY_NP
    if _EMPTY_NP is None:
        _EMPTY_NP = _np(empty())
    if batch is None:
        return jax.tree.map(np.array, _EMPTY_NP)
    return jax.tree.map(lambda x: np.repeat(x[None], batch, axis=0), _EMPTY_NP)


def _np(sub: SubgoalArray) -> SubgoalArray:
    import jax
    return jax.tree.map(np.asarray, sub)
