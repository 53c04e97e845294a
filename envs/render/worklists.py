"""Work lists of ``cull="pairs"``: what the XLA paths (``envs.render.renderer``) and the fused kernel
(``envs.render.fused``) share, so both cull and compact the same way.

``compact``: the True entries of an overlap mask as a fixed-capacity list of flat indices;
``light_basis``: the frame the shadow rays are culled in.
"""
from __future__ import annotations

import jax.numpy as jnp


def light_basis(light):
    """[3,3] whose columns are two unit axes across the unit ``light`` direction and ``light`` itself
    (the frame of the shadow-ray culling: ``Renderer._light_overlap`` and the fused kernel)."""
    a = jnp.where(jnp.abs(light[0]) < 0.9, jnp.array([1.0, 0, 0]), jnp.array([0, 1.0, 0]))
    u = jnp.cross(light, a)
    u = u / jnp.linalg.norm(u)
    v = jnp.cross(light, u)
    return jnp.stack([u, v, light], -1)


def compact(overlap, cap: int, fill: int):
    """The True entries of ``overlap`` [R, Gg] as flat indices ``row * Gg + col`` in row-major order, in
    a list of static length ``cap``: (item int32 [cap], ``fill`` in the unused slots; valid [cap];
    entries n int32, of which those past ``cap`` are dropped).

    Why not one prefix count over the flat [R * Gg] entries: XLA rewrites a long cumsum into a
    hierarchical scan (slices, pads and adds, several passes over the whole array; probably part of
    the slice kernels of the profiled GPU frame, not verified). Here each row's count is reduced
    first, the running count is taken over the R rows only, and the rank inside a row over its Gg
    entries (a short axis); the positions are the same. Entries that get no slot (False, or past
    ``cap``) are scattered out of bounds and skipped, not all onto one spare slot (every one of them
    a write to the same address).

    Why unused slots point out of bounds (``fill``, chosen by the caller one past the last row): the
    [R, P] scatters that merge the items' hits skip an update whose index is out of bounds, and XLA's
    GPU scatter emitter tests the index before it evaluates the fused update (the item's ray tests),
    so an unused slot costs one index read. Before, they all pointed at row 0: their ray tests ran
    and their atomics all hit row 0's pixels (on the bench scene 87% of the primary and 84% of the
    shadow slots are unused)."""
    nrows, ng = overlap.shape
    per_row = jnp.sum(overlap, -1, dtype=jnp.int32)                                   # [R]
    start = jnp.cumsum(per_row) - per_row                                              # exclusive
    pos = start[:, None] + jnp.cumsum(overlap, -1, dtype=jnp.int32) - 1                # [R, Gg]
    n = start[-1] + per_row[-1]
    slot = jnp.where(overlap & (pos < cap), pos, cap).reshape(-1)
    item = jnp.full(cap, fill, jnp.int32).at[slot].set(jnp.arange(nrows * ng, dtype=jnp.int32), mode="drop")
    return item, jnp.arange(cap) < n, n
