"""Stationary intervals of image tracks, in two forms that agree exactly.

A track is ``positions`` float[T, 2] (image [x, y]) with ``valid`` bool[T] (False while
the track is lost). Frame t is *linked* to t-1 when both are valid and
``|p_t - p_{t-1}| <= still_px``. A stationary interval ("rest") is a maximal run of
frames s..e (0-based, inclusive) in which every frame is valid and every frame after s
is linked to its predecessor, with ``e - s + 1 >= min_len``.

- Whole-trajectory form: :func:`stationary_intervals` (batched over any leading axes).
- Streaming form: :func:`rest_init` / :func:`rest_update` / :func:`rest_view`, a small
  state carried through ``lax.scan`` in the closed loop, one control step at a time.

Why fixed point: interval means are sums of positions. Both forms accumulate positions
quantised to 1/``QUANT`` px in int32, so they produce bit-identical means, independent
of summation order (prefix sums in one form, a running sum in the other); int32
wrap-around keeps prefix-sum differences exact. Positions are clipped to
+-``CLIP_PX``; a rest may then last up to 2**31 / (QUANT * CLIP_PX) = 4096 frames.
The quantisation error of a mean is below 1 / (2 * QUANT) px.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

QUANT = 256
CLIP_PX = 2048.0
MAX_REST_FRAMES = 4096


@struct.dataclass
class Intervals:
    """Stationary intervals of one or many tracks (leading axes ``...``).

    start, end: int32[..., R] 0-based inclusive frame indices, -1 in unused slots.
    mean: float32[..., R, 2] mean [x, y] over start..end (0 in unused slots).
    count: int32[...] intervals found; may exceed R, only the first R are stored.
    """
    start: jax.Array
    end: jax.Array
    mean: jax.Array
    count: jax.Array

    @property
    def mask(self) -> jax.Array:
        """bool[..., R]: slot holds an interval."""
        return self.start >= 0


def _quantise(positions):
    p = jnp.clip(jnp.asarray(positions, jnp.float32), -CLIP_PX, CLIP_PX)
    return jnp.round(p * QUANT).astype(jnp.int32)


def _check(positions, valid, still_px, min_len, max_intervals):
    if positions.ndim < 2 or positions.shape[-1] != 2:
        raise ValueError(f"positions: expected float[..., T, 2], got shape {positions.shape}")
    if valid.shape != positions.shape[:-1]:
        raise ValueError(f"valid: expected shape {positions.shape[:-1]} (positions without its last "
                         f"axis), got {valid.shape}")
    if not (isinstance(min_len, int) and min_len >= 1):
        raise ValueError(f"min_len: expected an int >= 1, got {min_len!r}")
    if not (isinstance(max_intervals, int) and max_intervals >= 1):
        raise ValueError(f"max_intervals: expected an int >= 1, got {max_intervals!r}")
    if not float(still_px) >= 0:
        raise ValueError(f"still_px: expected a number >= 0, got {still_px!r}")


def stationary_intervals(positions, valid, *, still_px: float, min_len: int, max_intervals: int) -> Intervals:
    """Whole-trajectory stationary intervals; see the module docstring.

    positions float[..., T, 2], valid bool[..., T]; jittable (the keyword arguments are
    static: bind them with functools.partial before ``jit``), static output shapes.
    All tracks are processed together (no per-track ``vmap``): see :func:`_intervals`."""
    positions = jnp.asarray(positions)
    valid = jnp.asarray(valid, bool)
    _check(positions, valid, still_px, min_len, max_intervals)
    lead = valid.shape[:-1]
    T = valid.shape[-1]
    out = _intervals_jit(positions.reshape((-1, T, 2)), valid.reshape((-1, T)), float(still_px), min_len, max_intervals)
    return jax.tree_util.tree_map(lambda a: a.reshape(lead + a.shape[1:]), out)


def _to_blocks(x, L, fill):
    """[C, M, T] -> [L, C, M, nb] with frame t = b * L + l (padded with ``fill``)."""
    C, M, T = x.shape
    nb = -(-T // L)
    x = jnp.pad(x, ((0, 0), (0, 0), (0, nb * L - T)), constant_values=fill)
    return x.reshape(C, M, nb, L).transpose(3, 0, 1, 2)


class _Blocked:
    """Inclusive scan along time of block-layout arrays [L, C, M, nb] (see :func:`_to_blocks`).

    The L frames of every block are accumulated at once, then the nb block totals; both
    loops are unrolled (~sqrt(T) steps each, every step an op on M * nb elements), which
    keeps a GPU busy, keeps a CPU vectorised and avoids per-iteration loop overhead (a
    log-depth associative scan would make about 2 log2(T) passes over the whole array)."""

    def __init__(self, xb, op, identity):
        L, C, M, nb = xb.shape
        acc, inner = xb[0], [xb[0]]
        for l in range(1, L):
            acc = op(acc, xb[l])
            inner.append(acc)
        inner = jnp.stack(inner)                                                   # [L, C, M, nb]
        tot = inner[-1]
        acc = jnp.full((C, M), identity, xb.dtype)
        excl = [acc]
        for k in range(1, nb):
            acc = op(acc, tot[..., k - 1])
            excl.append(acc)
        self.inner, self.excl, self.op, self.L = inner, jnp.stack(excl, -1), op, L    # excl [C, M, nb]

    def full(self):
        """The scan in block layout [L, C, M, nb]."""
        return self.op(self.inner, self.excl[None])

    def at(self, t, channels=slice(None)):
        """Values at frames t int32[M, K] -> [C, M, K] (only ``channels`` of C)."""
        l, b = t % self.L, t // self.L
        m = jnp.arange(t.shape[0])[:, None]
        inner, excl = self.inner[:, channels], self.excl[channels]
        return self.op(inner[l, :, m, b].transpose(2, 0, 1), excl[:, m, b])


SHIFT_MAX = 16     # min_len - 1 up to this: qualifying ends by shifted ANDs (no extra scan)


def _lower_bound(sums, ch, target, T):
    """First frame t (per track and slot) where channel ``ch`` of the scan reaches ``target``
    int32[M, K]; T when it never does (a fixed number of binary-search steps)."""
    lo = jnp.zeros(target.shape, jnp.int32)
    hi = jnp.full(target.shape, T, jnp.int32)
    for _ in range(max(1, int(T).bit_length())):
        mid = (lo + hi) // 2
        c = sums.at(jnp.minimum(mid, T - 1), slice(ch, ch + 1))[0]
        go_right = c < target
        lo = jnp.where(go_right & (lo < hi), mid + 1, lo)
        hi = jnp.where(go_right | (lo >= hi), hi, mid)
    return lo


def _intervals(p, v, still_px, min_len, R) -> Intervals:
    """All tracks at once: p float[M, T, 2], v bool[M, T].

    One blocked scan of four channels: qualifying ends, run starts and the two quantised
    coordinates. Slot r ends at the first frame where the count of qualifying ends reaches
    r + 1; its run starts at the first frame where the count of starts reaches the count at
    its end. A run ending at e is long enough iff frames e - min_len + 2 .. e are all linked."""
    M, T = v.shape
    L = max(1, int(round(T ** 0.5)))
    step = jnp.sum(jnp.square(p[:, 1:] - p[:, :-1]), axis=-1)
    linked = jnp.concatenate([jnp.zeros((M, 1), bool), v[:, 1:] & v[:, :-1] & (step <= still_px * still_px)], 1)
    is_start = v & ~linked
    is_end = v & ~jnp.concatenate([linked[:, 1:], jnp.zeros((M, 1), bool)], 1)
    if min_len - 1 <= SHIFT_MAX:
        q_end = is_end
        for k in range(min_len - 1):
            q_end = q_end & jnp.pad(linked, ((0, 0), (k, 0)))[:, :T]
    else:
        cl = _Blocked(_to_blocks(linked.astype(jnp.int32)[None], L, 0), jnp.add, 0)
        t = jnp.arange(T, dtype=jnp.int32)
        tt = jnp.broadcast_to(t, (M, T))
        back = jnp.where(tt - min_len + 1 >= 0, cl.at(jnp.maximum(tt - min_len + 1, 0))[0], 0)
        q_end = is_end & (tt - min_len + 1 >= 0) & (cl.at(tt)[0] - back == min_len - 1)
    qp = jnp.where(v[..., None], _quantise(p), 0)                                        # [M, T, 2]
    chans = jnp.stack([q_end.astype(jnp.int32), is_start.astype(jnp.int32), qp[..., 0], qp[..., 1]])
    sums = _Blocked(_to_blocks(chans, L, 0), jnp.add, 0)
    count = sums.at(jnp.full((M, 1), T - 1, jnp.int32), slice(0, 1))[0, :, 0]
    slots = jnp.arange(R, dtype=jnp.int32)
    used = slots[None] < count[:, None]
    e = jnp.minimum(_lower_bound(sums, 0, jnp.broadcast_to(slots + 1, (M, R)), T), T - 1)
    rid = sums.at(e, slice(1, 2))[0]                                         # starts up to e = its run's
    s = jnp.minimum(_lower_bound(sums, 1, jnp.maximum(rid, 1), T), e)
    upto = sums.at(e, slice(2, 4))                                           # [2, M, R] sums of frames <= e
    before = jnp.where(s > 0, sums.at(jnp.maximum(s - 1, 0), slice(2, 4)), 0)
    total = jnp.moveaxis(upto - before, 0, -1)                               # [M, R, 2]
    n = (e - s + 1).astype(jnp.float32)
    mean = total.astype(jnp.float32) / (n[..., None] * QUANT)
    return Intervals(start=jnp.where(used, s, -1), end=jnp.where(used, e, -1),
                     mean=jnp.where(used[..., None], mean, 0.0), count=count)


CPU_CHUNK = 64


def _intervals_any(p, v, still_px, min_len, R):
    """On CPU, tracks go through in chunks of ``CPU_CHUNK`` (``lax.map``) so the working set
    stays in cache (about 2x less CPU time and 3x less wall time measured on 2 cores);
    on accelerators all tracks go at once."""
    M, T = v.shape
    if jax.default_backend() != "cpu" or M <= CPU_CHUNK:
        return _intervals(p, v, still_px, min_len, R)
    n = -(-M // CPU_CHUNK)
    pad = n * CPU_CHUNK - M
    p = jnp.pad(p, ((0, pad), (0, 0), (0, 0))).reshape(n, CPU_CHUNK, T, 2)
    v = jnp.pad(v, ((0, pad), (0, 0))).reshape(n, CPU_CHUNK, T)
    out = jax.lax.map(lambda pv: _intervals(pv[0], pv[1], still_px, min_len, R), (p, v))
    return jax.tree_util.tree_map(lambda a: a.reshape((n * CPU_CHUNK,) + a.shape[2:])[:M], out)


_intervals_jit = jax.jit(_intervals_any, static_argnums=(2, 3, 4))


# --- streaming form -------------------------------------------------------------------

@struct.dataclass
class RestState:
    """Streaming state of one track (vmap it over objects and episodes).

    t: frames seen so far; prev_pos/prev_valid: the last frame; run_*: the open run of
    linked valid frames (run_len 0 when none); closed: the intervals closed so far.
    """
    t: jax.Array
    prev_pos: jax.Array
    prev_valid: jax.Array
    run_start: jax.Array
    run_len: jax.Array
    run_sum: jax.Array
    closed: Intervals


def rest_init(max_intervals: int) -> RestState:
    """Empty state for one track with capacity ``max_intervals`` rests."""
    R = max_intervals
    i0 = jnp.zeros((), jnp.int32)
    return RestState(t=i0, prev_pos=jnp.zeros(2, jnp.float32), prev_valid=jnp.zeros((), bool),
                     run_start=jnp.full((), -1, jnp.int32), run_len=i0, run_sum=jnp.zeros(2, jnp.int32),
                     closed=Intervals(start=jnp.full(R, -1, jnp.int32), end=jnp.full(R, -1, jnp.int32),
                                      mean=jnp.zeros((R, 2), jnp.float32), count=i0))


def _append(iv: Intervals, write, start, end, total, n) -> Intervals:
    """Write one interval into slot ``iv.count`` when ``write`` (and a slot is free)."""
    R = iv.start.shape[-1]
    hit = write & (jnp.arange(R) == iv.count)
    mean = total.astype(jnp.float32) / (jnp.maximum(n, 1).astype(jnp.float32) * QUANT)
    return Intervals(start=jnp.where(hit, start, iv.start), end=jnp.where(hit, end, iv.end),
                     mean=jnp.where(hit[:, None], mean, iv.mean), count=iv.count + write.astype(jnp.int32))


def rest_update(state: RestState, position, valid, *, still_px: float, min_len: int) -> RestState:
    """Consume one frame (position float[2], valid bool[]) of one track."""
    position = jnp.asarray(position, jnp.float32)
    valid = jnp.asarray(valid, bool)
    d2 = jnp.sum(jnp.square(position - state.prev_pos))
    linked = valid & state.prev_valid & (d2 <= still_px * still_px)
    closing = ~linked & (state.run_len >= min_len)
    closed = _append(state.closed, closing, state.run_start, state.t - 1, state.run_sum, state.run_len)
    q = jnp.where(valid, _quantise(position), 0)
    return RestState(
        t=state.t + 1, prev_pos=position, prev_valid=valid,
        run_start=jnp.where(linked, state.run_start, jnp.where(valid, state.t, -1)),
        run_len=jnp.where(linked, state.run_len + 1, valid.astype(jnp.int32)),
        run_sum=jnp.where(linked, state.run_sum + q, q),
        closed=closed)


def rest_view(state: RestState, *, min_len: int) -> Intervals:
    """The intervals of the frames seen so far, the open run included when long enough."""
    open_ok = state.run_len >= min_len
    return _append(state.closed, open_ok, state.run_start, state.t - 1, state.run_sum, state.run_len)


def stream_intervals(positions, valid, *, still_px: float, min_len: int, max_intervals: int) -> Intervals:
    """The streaming form run over whole tracks with ``lax.scan`` (for tests and offline use);
    equals :func:`stationary_intervals` exactly."""
    positions = jnp.asarray(positions, jnp.float32)
    valid = jnp.asarray(valid, bool)
    _check(positions, valid, still_px, min_len, max_intervals)
    lead = valid.shape[:-1]
    T = valid.shape[-1]
    flat_p = jnp.moveaxis(positions.reshape((-1, T, 2)), 1, 0)
    flat_v = jnp.moveaxis(valid.reshape((-1, T)), 1, 0)
    B = flat_v.shape[1]
    init = jax.vmap(lambda _: rest_init(max_intervals))(jnp.arange(B))
    upd = jax.vmap(lambda s, p, v: rest_update(s, p, v, still_px=float(still_px), min_len=min_len))

    def body(s, pv):
        return upd(s, *pv), None

    final, _ = jax.lax.scan(body, init, (flat_p, flat_v))
    out = jax.vmap(lambda s: rest_view(s, min_len=min_len))(final)
    return jax.tree_util.tree_map(lambda a: a.reshape(lead + a.shape[1:]), out)
