"""Spatial queries of the ledger, all derived from one primitive: co-location.

Two image positions are the same place when they lie closer than ``near_px`` (strict),
a tolerance under one object width. Single-episode functions over :class:`Intervals`
with an object axis N in front (``iv.start`` int32[N, R]); batch with ``vmap``.

Definitions (the paper's, made precise here):
- A rest of j *follows a placement* when it is not j's first rest: j moved (or was
  lost) and came to rest again.
- Where i was when rest r of j ended: the mean of i's latest rest that began no later
  than r ends (targets that are swapped later, or hidden under the object placed on
  them, keep the right place).
- Rest r of j is *placed onto* i (i != j) when it follows a placement and its mean is
  co-located with where i was when r ended.
- The number of placements of j onto i is the number of such rests.
- i is *currently covered by* k (k != i) when ``covered_since[i]`` is set (>= 0) and
  the current positions of i and k are co-located.
- The target of a rest of j is the candidate i != j (a mask over objects) that is
  co-located with it, by the same rule, nearest first, or -1; the n-th target an object
  rested on counts only rests that have a target (n = 0 first, n = -1 last).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ledger_jax.ledger.intervals import Intervals


def colocated(p, q, near_px) -> jax.Array:
    """True where |p - q| < near_px over the last axis (strict); broadcasts."""
    p = jnp.asarray(p, jnp.float32)
    q = jnp.asarray(q, jnp.float32)
    return jnp.sum(jnp.square(p - q), axis=-1) < jnp.square(jnp.asarray(near_px, jnp.float32))


def _where_then(iv: Intervals, i, end_j):
    """(mean float[Rj, 2], ok bool[Rj]): i's latest rest that began no later than each end."""
    si, mi = iv.start[i], iv.mean[i]
    began = (si[None, :] >= 0) & (si[None, :] <= end_j[:, None])               # [Rj, Ri]
    k = jnp.sum(began, axis=1) - 1                                               # rests are ordered by start
    return mi[jnp.maximum(k, 0)], k >= 0


def placement_rests(iv: Intervals, j, i, near_px) -> jax.Array:
    """bool[R]: which rests of object j are placements onto object i."""
    sj, ej, mj = iv.start[j], iv.end[j], iv.mean[j]
    R = sj.shape[-1]
    follows = (sj >= 0) & (jnp.arange(R) >= 1)
    where, ok = _where_then(iv, i, ej)
    return follows & ok & colocated(mj, where, near_px) & (jnp.asarray(i) != jnp.asarray(j))


def placement_counts(iv: Intervals, near_px) -> jax.Array:
    """int32[N, N]: counts[j, i] = number of placements of j onto i (diagonal 0)."""
    N = iv.start.shape[0]
    idx = jnp.arange(N)
    per = jax.vmap(lambda j: jax.vmap(lambda i: placement_rests(iv, j, i, near_px))(idx))(idx)  # [N, N, R]
    return jnp.sum(per, axis=-1).astype(jnp.int32)


def placed_onto(iv: Intervals, j, i, near_px) -> jax.Array:
    """bool: object j was placed onto object i at least once."""
    return jnp.any(placement_rests(iv, j, i, near_px))


def n_placements(iv: Intervals, j, i, near_px) -> jax.Array:
    """int32: number of placements of j onto i."""
    return jnp.sum(placement_rests(iv, j, i, near_px)).astype(jnp.int32)


def covered_by(covered_since, position, near_px) -> jax.Array:
    """bool[N, N]: [i, k] = object i is currently covered by k.

    covered_since int32[N] (-1 = not covered), position float[N, 2] current positions."""
    covered_since = jnp.asarray(covered_since)
    N = covered_since.shape[0]
    near = colocated(position[:, None, :], position[None, :, :], near_px)
    return (covered_since[:, None] >= 0) & near & ~jnp.eye(N, dtype=bool)


def rest_targets(iv: Intervals, j, candidates, near_px) -> jax.Array:
    """int32[R]: for each rest of object j, the nearest co-located candidate object
    (``candidates`` bool[N]; where it was when the rest ended), or -1."""
    N = iv.start.shape[0]
    ej, mj = iv.end[j], iv.mean[j]
    where, ok = jax.vmap(lambda i: _where_then(iv, i, ej))(jnp.arange(N))       # [N, R, 2], [N, R]
    d2 = jnp.sum(jnp.square(mj[None] - where), axis=-1)                          # [N, R]
    hit = ok & colocated(mj[None], where, near_px) & (candidates & (jnp.arange(N) != j))[:, None]
    hit = hit & (iv.start[j] >= 0)[None]
    best = jnp.argmin(jnp.where(hit, d2, jnp.inf), axis=0).astype(jnp.int32)
    return jnp.where(jnp.any(hit, axis=0), best, -1)


def nth_target(iv: Intervals, j, candidates, near_px, n) -> jax.Array:
    """int32: the n-th target (0 first, 1 second, ..., -1 last, -2 second to last) object
    j rested on, or -1 when it rested on fewer targets."""
    tgt = rest_targets(iv, j, candidates, near_px)
    has = tgt >= 0
    k = jnp.cumsum(has) - 1                                                  # rank among rests with a target
    total = jnp.sum(has)
    n = jnp.asarray(n, jnp.int32)
    want = jnp.where(n < 0, total + n, n)
    hit = has & (k == want)
    return jnp.where(jnp.any(hit) & (want >= 0), jnp.sum(jnp.where(hit, tgt, 0)), -1).astype(jnp.int32)


def episode_queries(iv: Intervals, candidates, near_px, ns=(0, -1)):
    """All pairs at once, sharing the 'where i was' lookups: (placement counts int32[N, N]
    as :func:`placement_counts`, targets int32[N, len(ns)] as :func:`nth_target` of every
    object for each n in ``ns``)."""
    N, R = iv.start.shape
    where, ok = jax.vmap(lambda j: jax.vmap(lambda i: _where_then(iv, i, iv.end[j]))(jnp.arange(N)))(
        jnp.arange(N))                                                            # [N_j, N_i, R, 2], [N_j, N_i, R]
    d2 = jnp.sum(jnp.square(iv.mean[:, None] - where), axis=-1)                   # [N_j, N_i, R]
    near = ok & (d2 < jnp.square(jnp.asarray(near_px, jnp.float32))) & ~jnp.eye(N, dtype=bool)[:, :, None]
    near = near & (iv.start >= 0)[:, None, :]
    follows = (jnp.arange(R) >= 1)[None, None, :]
    counts = jnp.sum(near & follows, axis=-1).astype(jnp.int32)
    hit = near & jnp.asarray(candidates, bool)[None, :, None]
    best = jnp.argmin(jnp.where(hit, d2, jnp.inf), axis=1).astype(jnp.int32)      # [N_j, R]
    tgt = jnp.where(jnp.any(hit, axis=1), best, -1)
    has = tgt >= 0
    k = jnp.cumsum(has, axis=1) - 1
    total = jnp.sum(has, axis=1)
    out = []
    for n in ns:
        want = total + n if n < 0 else jnp.full_like(total, n)
        sel = has & (k == want[:, None])
        out.append(jnp.where(jnp.any(sel, axis=1) & (want >= 0), jnp.sum(jnp.where(sel, tgt, 0), axis=1), -1))
    return counts, jnp.stack(out, -1).astype(jnp.int32)


def first_target(iv, j, candidates, near_px):
    return nth_target(iv, j, candidates, near_px, 0)


def last_target(iv, j, candidates, near_px):
    return nth_target(iv, j, candidates, near_px, -1)
