"""Spatial queries of the ledger, all derived from one primitive: co-location.

Two image positions are the same place when they lie closer than ``near_px`` (strict),
a tolerance under one object width. Single-episode functions over :class:`Intervals`
with an object axis N in front (``iv.start`` int32[N, R]); batch with ``vmap``.

Definitions (the paper's, made precise here):
- A rest of j *follows a placement* when it is not j's first rest: j moved (or was
  lost) and came to rest again.
- Rest r of j is *placed onto* i (i != j) when it follows a placement and its mean is
  co-located with the mean of some rest of i that began no later than r ends.
- The number of placements of j onto i is the number of such rests.
- i is *currently covered by* k (k != i) when ``covered_since[i]`` is set (>= 0) and
  the current positions of i and k are co-located.
- The target of a rest is the co-located candidate (a mask over objects) whose
  reference position is nearest, or -1; the n-th target an object rested on counts
  only rests that have a target (n = 0 first, n = -1 last).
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


def placement_rests(iv: Intervals, j, i, near_px) -> jax.Array:
    """bool[R]: which rests of object j are placements onto object i."""
    sj, ej, mj = iv.start[j], iv.end[j], iv.mean[j]
    si, mi = iv.start[i], iv.mean[i]
    R = sj.shape[-1]
    follows = (sj >= 0) & (jnp.arange(R) >= 1)
    near = colocated(mj[:, None, :], mi[None, :, :], near_px)                 # [Rj, Ri]
    began = (si[None, :] >= 0) & (si[None, :] <= ej[:, None])
    return follows & jnp.any(near & began, axis=1) & (jnp.asarray(i) != jnp.asarray(j))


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


def rest_targets(iv_j: Intervals, ref_pos, candidates, near_px) -> jax.Array:
    """int32[R]: for each rest of one object (iv_j fields [R]), the nearest co-located
    candidate index (``candidates`` bool[M] over ``ref_pos`` float[M, 2]), or -1."""
    d2 = jnp.sum(jnp.square(iv_j.mean[:, None, :] - ref_pos[None, :, :]), axis=-1)     # [R, M]
    ok = colocated(iv_j.mean[:, None, :], ref_pos[None, :, :], near_px) & candidates[None, :]
    ok = ok & (iv_j.start >= 0)[:, None]
    best = jnp.argmin(jnp.where(ok, d2, jnp.inf), axis=1).astype(jnp.int32)
    return jnp.where(jnp.any(ok, axis=1), best, -1)


def nth_target(iv_j: Intervals, ref_pos, candidates, near_px, n) -> jax.Array:
    """int32: the n-th target (0 first, 1 second, ..., -1 last, -2 second to last) one
    object rested on, or -1 when it rested on fewer targets."""
    tgt = rest_targets(iv_j, ref_pos, candidates, near_px)
    has = tgt >= 0
    k = jnp.cumsum(has) - 1                                                  # rank among rests with a target
    total = jnp.sum(has)
    n = jnp.asarray(n, jnp.int32)
    want = jnp.where(n < 0, total + n, n)
    hit = has & (k == want)
    return jnp.where(jnp.any(hit) & (want >= 0), jnp.sum(jnp.where(hit, tgt, 0)), -1).astype(jnp.int32)


def first_target(iv_j, ref_pos, candidates, near_px):
    return nth_target(iv_j, ref_pos, candidates, near_px, 0)


def last_target(iv_j, ref_pos, candidates, near_px):
    return nth_target(iv_j, ref_pos, candidates, near_px, -1)


def target_positions(iv: Intervals) -> jax.Array:
    """float[N, 2]: each object's reference position for :func:`rest_targets` (its first
    rest's mean; targets are fixed objects)."""
    return iv.mean[:, 0, :]
