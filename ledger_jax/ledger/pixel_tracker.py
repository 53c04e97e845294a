"""``PixelTracker``: object tracks from camera frames only, with the paper's recovery gate.

Its input per observed control step is a :class:`~ledger_jax.ledger.perception.CameraFrame`: the
rendered front RGB and an instance mask whose labels are relabelled arbitrarily every frame, plus
"robot or not robot" per label. It never sees an object slot, a pose or a simulator event, so it
can lose or swap the identities of identical objects as a camera tracker does. Its output is the
:class:`~ledger_jax.ledger.tracker.TrackLedger` contract (``memory``, ``view_batch``, the state's
``obj``/``position``/``visible``/``covered_since``/``rests``/``events``), so the ledger, the MEMORY
JSON and the planners work unchanged.

Device part (single episode, pure; ``vmap`` over episodes at the call site, ``jit`` by the caller):

- :func:`segment_features`: per instance label, area, centroid, second moments, bounding box and
  a histogram of per-pixel colour classes (:data:`COLOR_CLASSES`: hue of the pixel's chroma
  ``rgb / max(rgb)``, so shading changes brightness, not the class).
- :func:`seed`: the first frame's segments that are not the robot become the tracks (the
  planner's enumeration step), in raster order of their centroids, with description codes
  (:data:`KINDS` and a colour) read from mask colour and shape.
- :func:`step`: association by appearance (colour histogram, size) and motion gating, in two
  stages: tracks that were seen last frame claim segments first (gated around their predicted
  position), then lost and covered tracks claim what is left (gated around where they were last
  seen and around their cover). A claimed segment shows the object itself when its area is a
  large enough fraction of the track's reference area: below ``lost_below`` a seen track is lost,
  above ``found_above`` a lost or covered one is found again (hysteresis between the two). A
  track that stops being seen asks the recovery gate about the segment now lying over where it
  was: the robot -> wait (``visible`` False, position held); another entity -> ``covered_since``
  = t and the track follows that entity's track from then on, so a covered object's position is
  its cover's (how swaps are captured); it stops when the object itself is found again. Segments
  no track claims that lie away from every track become new tracks (objects revealed later).
  Appearance events: ``highlighted`` when white pixels appear around the object (a patch laid
  under it), ``recoloured`` when its own colours change; ``moving`` as for ``SimTracker``.
- :func:`skip`: a control step with no frame (the tracker sees every k-th step): state held.

Host part: :meth:`PixelTracker.descriptions` turns the codes into "red cube (small red cube)",
"container (brown container)", ... (the planner's kind words, ``planner.evidence.KINDS``).

Positions in the ledger are in the policy's 256-pixel frame (``ref_size``) whatever the frame size
the tracker sees: pixel centres map as ``(u + 0.5) * ref / W - 0.5``.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable, List, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ledger_jax.ledger import intervals as I
from ledger_jax.ledger.tracker import APPEARANCE_KINDS, TRACK_EVENT_KINDS, TrackLedger

# Per-pixel colour classes: the chromatic names of envs.vocab.COLORS (nearest chroma), then the
# unsaturated ones by brightness, then too dark to tell.
CHROMATIC = ("red", "green", "blue", "yellow", "purple", "orange", "pink", "cyan", "brown")
COLOR_CLASSES = CHROMATIC + ("white", "grey", "dark")
WHITE, GREY, DARK = (COLOR_CLASSES.index(c) for c in ("white", "grey", "dark"))
C = len(COLOR_CLASSES)
KINDS = ("cube", "container", "button", "target", "bin", "peg", "box", "stick")
(CUBE, CONTAINER, BUTTON, TARGET, BIN, PEG, BOX, STICK) = range(len(KINDS))
RING = 16                      # samples on the ring around an object (highlights)
UNSAT = 0.12                   # saturation below which a pixel is white or grey (the table's beige is 0.19)
RING_R = 1.25                  # its radius, in equivalent-disc radii of the object (inside a patch under it)
FOOT = 13                      # samples of a track's footprint (what lies over a lost object)


def _palette() -> np.ndarray:
    """float32[len(CHROMATIC), 3]: chroma (rgb / max) of each chromatic class."""
    from envs.tasks.base import COLOR_RGBA
    rgb = np.array([COLOR_RGBA[c][:3] for c in CHROMATIC], np.float32)
    return rgb / rgb.max(1, keepdims=True)


@dataclasses.dataclass(frozen=True)
class PixelTrackerConfig:
    """Thresholds of the pixel tracker (static, hashable). Lengths are in the 256-pixel frame,
    areas in its square pixels; the tracker converts them to its own frame size.

    lost_below / found_above: visible-fraction hysteresis (segment area / the track's reference
    area). gate_px: how far a seen object may land from its predicted position (per observed
    frame, grown with its speed); lost_gate_px: how far from where it was last seen (or from its
    cover) a lost or covered object is found again. colour_gate: the largest L1 distance between
    colour histograms (0..2) of a track and a segment it claims. min_area_px: the smallest
    segment seeded or discovered. every: the tracker sees every k-th control step (gates scale)."""
    lost_below: float = 0.15
    found_above: float = 0.35
    still_px: float = 1.0
    min_len: int = 8
    max_rests: int = 8
    max_events: int = 4
    near_px: float = 12.8
    gate_px: float = 12.0
    lost_gate_px: float = 40.0
    colour_gate: float = 0.8
    min_area_px: float = 16.0
    vel_keep: float = 0.6            # velocity EMA: share of the previous estimate kept
    white_rise: float = 0.35         # highlight: share of ring samples turned white
    recolour: float = 0.8            # recoloured: L1 change of the own colour histogram
    settle: int = 30                 # control steps after being covered during which the cover is re-checked
    every: int = 1

    def __post_init__(self):
        if not 0.0 <= self.lost_below <= self.found_above <= 1.0:
            raise ValueError(f"lost_below/found_above: need 0 <= lost_below <= found_above <= 1, got "
                             f"{self.lost_below}, {self.found_above}")
        for f in ("near_px", "gate_px", "lost_gate_px", "colour_gate", "min_area_px"):
            if getattr(self, f) <= 0:
                raise ValueError(f"{f}: expected > 0, got {getattr(self, f)}")
        if int(self.every) != self.every or self.every < 1:
            raise ValueError(f"every: expected an integer >= 1, got {self.every}")


@struct.dataclass
class Segments:
    """Per instance label of one frame (M labels)."""
    area: jax.Array        # f32[M] pixels
    xy: jax.Array          # f32[M, 2] centroid [x, y] (frame pixels)
    hist: jax.Array        # f32[M, C] share of the segment's pixels per colour class
    elong: jax.Array       # f32[M] sqrt of the covariance's eigenvalue ratio
    wh: jax.Array          # f32[M, 2] bounding-box width, height
    hole: jax.Array        # bool[M] the centroid pixel is not the segment's
    robot: jax.Array       # bool[M]


@struct.dataclass
class PixelTrackState:
    """N tracks of one episode. The first block is the ledger contract (``TrackState``'s names);
    ``obj`` holds each used track's own index (used tracks come first), not an object slot."""
    t: jax.Array
    key: jax.Array
    obj: jax.Array            # int32[N]: track index if used, else -1
    follow: jax.Array         # int32[N]: the covering track while covered (-1 otherwise)
    position: jax.Array       # f32[N, 2] the ledger's [x, y] (256-pixel frame)
    visible: jax.Array        # bool[N]
    lost: jax.Array           # bool[N]
    covered_since: jax.Array  # int32[N]
    rests: I.RestState
    events: I.RestState
    seen: jax.Array           # bool[N] the object itself was seen at the last observation
    pos: jax.Array            # f32[N, 2] where the object itself was last seen (frame pixels)
    vel: jax.Array            # f32[N, 2] per observed frame
    area_ref: jax.Array       # f32[N] reference (unoccluded) area, frame pixels
    hist: jax.Array           # f32[N, C] colour histogram (running)
    hist0: jax.Array          # f32[N, C] colour histogram when the track began
    white0: jax.Array         # f32[N] share of white ring samples when the track began
    kind: jax.Array           # int32[N] index in KINDS
    colour: jax.Array         # int32[N] index in COLOR_CLASSES
    flags: jax.Array          # bool[N, len(TRACK_EVENT_KINDS)] last observed event flags


# --------------------------------------------------------------------------- device: frame features
def _classify(x: np.ndarray) -> np.ndarray:
    """Colour class of rgb values x [..., 3] in 0..1 (NumPy; the reference of :func:`pixel_classes`)."""
    v = x.max(-1)
    chroma = x / np.maximum(v, 1e-6)[..., None]
    sat = 1.0 - chroma.min(-1)
    hue = np.argmin(np.square(chroma[..., None, :] - _palette()).sum(-1), -1)
    unsat = np.where(v > 0.7, WHITE, GREY)
    return np.where(v < 0.08, DARK, np.where(sat < UNSAT, unsat, hue)).astype(np.int8)


LUT_BITS = 6                   # per channel: the class of every 6-bit colour, looked up per pixel


@functools.lru_cache(maxsize=None)
def _class_table() -> np.ndarray:
    """int8[2 ** (3 * LUT_BITS)]: the class of each quantised colour (its cell's centre)."""
    q = (np.arange(2 ** LUT_BITS, dtype=np.float32) + 0.5) / 2 ** LUT_BITS
    r, g, b = np.meshgrid(q, q, q, indexing="ij")
    return _classify(np.stack([r, g, b], -1)).reshape(-1)


def pixel_classes(rgb) -> jax.Array:
    """int32[H, W]: each pixel's colour class (index in :data:`COLOR_CLASSES`): one table lookup per
    pixel of its colour quantised to ``LUT_BITS`` bits a channel."""
    q = jnp.asarray(rgb, jnp.int32) >> (8 - LUT_BITS)
    idx = (q[..., 0] << (2 * LUT_BITS)) | (q[..., 1] << LUT_BITS) | q[..., 2]
    return jnp.asarray(_class_table())[idx].astype(jnp.int32)


def canonical_labels(frame, n_labels: int):
    """(inst int32[H, W], robot bool[M]): the frame's labels renumbered by where each segment's first
    pixel lies in raster order (labels with no pixel last). Everything the tracker computes is on
    these, so its results cannot depend on how the frame was labelled, to the last bit."""
    H, W = frame.inst.shape
    M = n_labels
    lab = jnp.where(frame.inst >= 0, frame.inst, M).reshape(-1)
    first = jax.ops.segment_min(jnp.arange(H * W, dtype=jnp.int32), lab, M + 1)[:M]
    order = jnp.argsort(first).astype(jnp.int32)                 # canonical label -> frame label
    rank = jnp.zeros(M + 1, jnp.int32).at[order].set(jnp.arange(M, dtype=jnp.int32)).at[M].set(-1)
    return rank[lab].reshape(H, W), jnp.asarray(frame.robot, bool)[order]


def segment_features(frame, n_labels: int):
    """(Segments, canonical inst int32[H, W], pixel classes int32[H, W]) of one frame (single world),
    computed on the canonical labels (:func:`canonical_labels`)."""
    H, W = frame.inst.shape
    M = n_labels
    inst, robot = canonical_labels(frame, M)
    lab = jnp.where(inst >= 0, inst, M).reshape(-1)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    xs, ys = jnp.asarray(xs.reshape(-1) - W / 2), jnp.asarray(ys.reshape(-1) - H / 2)
    cls = pixel_classes(frame.rgb)
    mom = jax.ops.segment_sum(jnp.stack([jnp.ones_like(xs), xs, ys, xs * xs, ys * ys, xs * ys], -1), lab, M + 1)
    counts = jax.ops.segment_sum(jnp.ones_like(xs), lab * C + cls.reshape(-1), (M + 1) * C).reshape(M + 1, C)
    sums = jnp.concatenate([mom, counts], -1)[:M]                                # [M, 6 + C]
    area = sums[:, 0]
    a = jnp.maximum(area, 1.0)
    cx, cy = sums[:, 1] / a, sums[:, 2] / a
    sxx = sums[:, 3] / a - cx * cx + 1.0 / 12
    syy = sums[:, 4] / a - cy * cy + 1.0 / 12
    sxy = sums[:, 5] / a - cx * cy
    tr, det = sxx + syy, jnp.maximum(sxx * syy - sxy * sxy, 1e-9)
    disc = jnp.sqrt(jnp.maximum(tr * tr / 4 - det, 0.0))
    elong = jnp.sqrt((tr / 2 + disc) / jnp.maximum(tr / 2 - disc, 1e-6))
    grid = inst[..., None] == jnp.arange(M)
    cols, rows = grid.any(0), grid.any(1)                                        # [W, M], [H, M]
    wh = jnp.stack([W - jnp.argmax(cols, 0) - jnp.argmax(cols[::-1], 0),
                    H - jnp.argmax(rows, 0) - jnp.argmax(rows[::-1], 0)], -1).astype(jnp.float32)
    wh = jnp.where(area[:, None] > 0, wh, 0.0)
    counted = jnp.maximum(area - sums[:, 6 + DARK], 1.0)
    hist = sums[:, 6:] / counted[:, None]
    hist = hist.at[:, DARK].set(0.0)
    xy = jnp.stack([cx + W / 2, cy + H / 2], -1)
    at = _read(inst, xy[:, None, :])[:, 0]
    hole = (area > 0) & (at != jnp.arange(M))
    return Segments(area=area, xy=xy, hist=hist, elong=elong, wh=wh, hole=hole, robot=robot), inst, cls


def _read(img, xy):
    """img[..., H, W] at the pixels nearest to xy [..., 2] ([x, y]), clipped to the frame."""
    H, W = img.shape[-2:]
    u = jnp.clip(jnp.round(xy[..., 0]), 0, W - 1).astype(jnp.int32)
    v = jnp.clip(jnp.round(xy[..., 1]), 0, H - 1).astype(jnp.int32)
    return img[v, u]


def describe_codes(seg: Segments, scale: float):
    """(kind int32[M], colour int32[M]) from mask colour and shape (``scale``: 256-frame pixels per
    frame pixel). The rules name the kinds of the object library as a person (or a VLM) would from
    the picture: a very elongated thin shape is a stick; a large grey ring a bin; an elongated bar
    of two colours a peg; grey with a red part a button; large and brown a container; large and
    blue a box; wide, wider than tall and filled like an ellipse a target disc; the rest
    are cubes (a target disc of the library is wider than 20 px of the 256 frame, a cube narrower). The
    colour is the most common chromatic class (grey when unsaturated)."""
    a256 = seg.area * scale * scale
    h = seg.hist
    chrom = h[:, :len(CHROMATIC)]
    top = jnp.argsort(-chrom, axis=1)
    first = jnp.take_along_axis(chrom, top[:, :1], 1)[:, 0]
    second = jnp.take_along_axis(chrom, top[:, 1:2], 1)[:, 0]
    grey = h[:, GREY] + h[:, WHITE]
    red = h[:, CHROMATIC.index("red")] + h[:, CHROMATIC.index("pink")]
    dom = jnp.where(grey > first, jnp.where(h[:, WHITE] > h[:, GREY], WHITE, GREY), top[:, 0]).astype(jnp.int32)
    aspect = seg.wh[:, 1] / jnp.maximum(seg.wh[:, 0], 1.0)
    fill = seg.area / jnp.maximum(seg.wh[:, 0] * seg.wh[:, 1], 1.0)
    brown = dom == CHROMATIC.index("brown")
    blue = dom == CHROMATIC.index("blue")
    kind = jnp.select(
        [seg.elong > 4.5,
         seg.hole & (a256 > 800),
         (second >= 0.2) & (first >= 0.2) & (seg.elong > 2.2),
         (grey >= 0.2) & (red >= 0.15) & (a256 < 700),
         brown & (a256 > 300),
         blue & (a256 > 450),
         (aspect < 0.98) & (seg.wh[:, 0] * scale >= 20.5) & (fill > 0.55)],
        [STICK, BIN, PEG, BUTTON, CONTAINER, BOX, TARGET], CUBE).astype(jnp.int32)
    return kind, dom


def _ring():
    """Unit offsets of the ring and footprint samples (static)."""
    a = np.linspace(0, 2 * np.pi, RING, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], -1).astype(np.float32)
    b = np.linspace(0, 2 * np.pi, FOOT - 1, endpoint=False)
    foot = np.concatenate([[[0.0, 0.0]], 0.6 * np.stack([np.cos(b), np.sin(b)], -1)]).astype(np.float32)
    return ring, foot


def _ring_white(cls, inst, xy, radius, own):
    """f32[N]: share of the ring samples around each track (radius [N]) that are white, among those
    not on the track's own segment nor the robot (``own`` int32[N] its label this frame, -1 none)."""
    ring, _ = _ring()
    pts = xy[:, None, :] + radius[:, None, None] * jnp.asarray(ring)[None]
    c = _read(cls, pts)
    lab = _read(inst, pts)
    ok = lab != own[:, None]
    white = (c == WHITE) & ok
    return white.sum(1) / jnp.maximum(ok.sum(1), 1)


def _greedy(cost, ok):
    """int32[N]: a segment per track or -1, each segment at most once, cheapest pairs first."""
    N, M = cost.shape
    big = jnp.float32(1e9)
    c = jnp.where(ok, cost, big)

    def body(_, carry):
        c, assign = carry
        flat = jnp.argmin(c)
        k, m = flat // M, flat % M
        take = c[k, m] < big
        assign = assign.at[k].set(jnp.where(take, m, assign[k]))
        c = jnp.where(take, c.at[k, :].set(big).at[:, m].set(big), c)
        return c, assign
    return jax.lax.fori_loop(0, N, body, (c, jnp.full(N, -1, jnp.int32)))[1].astype(jnp.int32)


def _hist_dist(a, b):
    """L1 distance [N, M] between track histograms a [N, C] and segment histograms b [M, C]."""
    return jnp.abs(a[:, None, :] - b[None, :, :]).sum(-1)


# --------------------------------------------------------------------------- device: tracker
@dataclasses.dataclass(frozen=True)
class _Frame:
    """Static geometry of the tracker's frame (hashable)."""
    H: int
    W: int
    ref: int          # the ledger's frame size (256)
    n_labels: int

    @property
    def scale(self) -> float:
        return self.ref / self.W


def _to_ref(fr: _Frame, xy):
    return (xy + 0.5) * fr.scale - 0.5


def _new_tracks(fr, state, seg, inst, cand, cls):
    """Fill free tracks, in order, with the candidate segments (bool[M]) in raster order; returns the
    state and, per track, the segment it was made from (-1: not new)."""
    N = state.obj.shape[0]
    M = fr.n_labels
    used = state.obj >= 0
    order = jnp.where(cand, seg.xy[:, 1] * fr.W + seg.xy[:, 0], jnp.inf)
    rank_seg = jnp.argsort(order)                          # candidate segments first, raster order
    j = jnp.arange(N) - used.sum()                         # used tracks are a prefix: track n_used + j
    take = (j >= 0) & (j < cand.sum())                     # gets the j-th candidate
    m = jnp.where(take, rank_seg[jnp.clip(j, 0, M - 1)], -1)
    kind, colour = describe_codes(seg, fr.scale)
    mm = jnp.maximum(m, 0)
    r = jnp.sqrt(seg.area[mm] / jnp.pi)
    white = _ring_white(cls, inst, seg.xy[mm], RING_R * r + 0.5, mm)
    idx = jnp.arange(N, dtype=jnp.int32)

    def put(old, new):
        t = take.reshape(take.shape + (1,) * (old.ndim - 1))
        return jnp.where(t, new, old)
    st = state.replace(
        obj=put(state.obj, idx), pos=put(state.pos, seg.xy[mm]), vel=put(state.vel, jnp.zeros((N, 2))),
        area_ref=put(state.area_ref, seg.area[mm]), hist=put(state.hist, seg.hist[mm]),
        hist0=put(state.hist0, seg.hist[mm]), white0=put(state.white0, white), kind=put(state.kind, kind[mm]),
        colour=put(state.colour, colour[mm]), seen=put(state.seen, jnp.ones(N, bool)),
        follow=put(state.follow, jnp.full(N, -1, jnp.int32)), covered_since=put(state.covered_since, -1))
    return st, jnp.where(take, m, -1)


def empty_state(cfg: PixelTrackerConfig, n_tracks: int, key) -> PixelTrackState:
    N, K = n_tracks, len(TRACK_EVENT_KINDS)
    rests = jax.vmap(lambda _: I.rest_init(cfg.max_rests))(jnp.arange(N))
    events = jax.vmap(lambda _: jax.vmap(lambda _: I.rest_init(cfg.max_events))(jnp.arange(K)))(jnp.arange(N))
    z2 = jnp.zeros((N, 2), jnp.float32)
    return PixelTrackState(
        t=jnp.zeros((), jnp.int32), key=key, obj=jnp.full(N, -1, jnp.int32), follow=jnp.full(N, -1, jnp.int32),
        position=z2, visible=jnp.zeros(N, bool), lost=jnp.zeros(N, bool), covered_since=jnp.full(N, -1, jnp.int32),
        rests=rests, events=events, seen=jnp.zeros(N, bool), pos=z2, vel=z2, area_ref=jnp.ones(N, jnp.float32),
        hist=jnp.zeros((N, C)), hist0=jnp.zeros((N, C)), white0=jnp.zeros(N), kind=jnp.zeros(N, jnp.int32),
        colour=jnp.zeros(N, jnp.int32), flags=jnp.zeros((N, K), bool))


def _ledger_update(cfg, state, position, valid, flags):
    rests = jax.vmap(lambda s, p, v: I.rest_update(s, p, v, still_px=cfg.still_px, min_len=cfg.min_len))(
        state.rests, position, valid)
    events = jax.vmap(jax.vmap(lambda s, v: I.rest_update(s, jnp.zeros(2), v, still_px=1.0, min_len=1)))(
        state.events, flags)
    return rests, events


def seed(cfg: PixelTrackerConfig, fr: _Frame, n_tracks: int, frame, key) -> PixelTrackState:
    """Tracks from the first frame (the planner's enumeration step), then that frame's ledger update."""
    seg, inst, cls = segment_features(frame, fr.n_labels)
    cand = (seg.area * fr.scale ** 2 >= cfg.min_area_px) & ~seg.robot
    st, _ = _new_tracks(fr, empty_state(cfg, n_tracks, key), seg, inst, cand, cls)
    used = st.obj >= 0
    position = jnp.where(used[:, None], _to_ref(fr, st.pos), 0.0)
    flags = jnp.zeros_like(st.flags)
    rests, events = _ledger_update(cfg, st, position, used, flags)
    return st.replace(t=jnp.int32(1), position=position, visible=used, lost=jnp.zeros_like(used), rests=rests,
                      events=events, flags=flags)


def step(cfg: PixelTrackerConfig, fr: _Frame, state: PixelTrackState, frame, gate=None) -> PixelTrackState:
    """One observed control step of one episode (pure). ``gate(robot[N], need[N], state) -> bool[N]``
    answers "hidden by another entity?" for the tracks in ``need`` (default: the occluding segment
    is not the robot)."""
    s = fr.scale
    k = float(cfg.every)
    seg, inst, cls = segment_features(frame, fr.n_labels)
    M, N = fr.n_labels, state.obj.shape[0]
    used = state.obj >= 0
    covered0 = state.follow >= 0
    seen0 = used & state.seen & ~covered0
    usable = (seg.area > 0) & ~seg.robot
    hd = _hist_dist(state.hist, seg.hist)
    col_ok = hd < cfg.colour_gate
    size = jnp.abs(jnp.log(jnp.maximum(seg.area[None], 1.0) / jnp.maximum(state.area_ref[:, None], 1.0)))

    # stage 1: tracks seen at the last observation, gated around their predicted position
    pred = state.pos + state.vel
    gate1 = (k * cfg.gate_px / s) + 2.0 * jnp.linalg.norm(state.vel, axis=-1)
    d1 = jnp.linalg.norm(seg.xy[None] - pred[:, None], axis=-1)
    ok1 = seen0[:, None] & usable[None] & col_ok & (d1 < gate1[:, None])
    cost1 = jnp.square(d1 / gate1[:, None]) + jnp.square(hd / cfg.colour_gate) + 0.1 * jnp.square(size)
    a1 = _greedy(cost1, ok1)
    claimed = jnp.zeros(M + 1, bool).at[jnp.where(a1 >= 0, a1, M)].set(True)[:M]

    # the covers' positions now (a cover is a track; seen ones moved in stage 1)
    cover_xy = jnp.where((a1 >= 0)[:, None], seg.xy[jnp.maximum(a1, 0)], state.pos)
    fol = jnp.maximum(state.follow, 0)
    # stage 2: lost and covered tracks, around where they were last seen and around their cover
    need2 = used & ~seen0
    d_last = jnp.linalg.norm(seg.xy[None] - state.pos[:, None], axis=-1)
    d_cov = jnp.linalg.norm(seg.xy[None] - cover_xy[fol][:, None], axis=-1)
    d2 = jnp.where(covered0[:, None], jnp.minimum(d_last, d_cov), d_last)
    gate2 = k * cfg.lost_gate_px / s
    ok2 = need2[:, None] & usable[None] & ~claimed[None] & col_ok & (d2 < gate2)
    cost2 = jnp.square(d2 / gate2) + jnp.square(hd / cfg.colour_gate) + 0.1 * jnp.square(size)
    a2 = _greedy(cost2, ok2)
    a = jnp.where(a1 >= 0, a1, a2)
    claimed = jnp.zeros(M + 1, bool).at[jnp.where(a >= 0, a, M)].set(True)[:M]
    am = jnp.maximum(a, 0)
    frac = jnp.where(a >= 0, seg.area[am] / jnp.maximum(state.area_ref, 1.0), 0.0)
    thresh = jnp.where(seen0, cfg.lost_below, cfg.found_above)
    seen = used & (a >= 0) & (frac >= thresh)

    # recovery gate: a track that stops being seen asks about the segment over where it was
    need = used & ~seen & ~covered0
    r_obj = jnp.sqrt(state.area_ref / jnp.pi)
    _, foot = _ring()
    pts = state.pos[:, None, :] + r_obj[:, None, None] * jnp.asarray(foot)[None]
    lab = _read(inst, pts)                                                    # [N, FOOT]
    lab = jnp.where(lab == a[:, None], -1, lab)
    counts = jax.nn.one_hot(jnp.where(lab >= 0, lab, M), M + 1, dtype=jnp.int32)[..., :M].sum(1)   # [N, M]
    occ = jnp.argmax(counts, 1).astype(jnp.int32)
    occ_n = jnp.max(counts, 1)
    has_occ = need & (occ_n * 4 >= FOOT)
    occ_robot = seg.robot[occ]
    other = has_occ & (gate(occ_robot, has_occ, state) if gate is not None else ~occ_robot)

    # which track the occluder is: the one that claimed it, else a new track made from it now
    owner = jnp.full(M + 1, -1, jnp.int32).at[jnp.where(a >= 0, a, M)].set(jnp.arange(N, dtype=jnp.int32))[:M]
    away = _away_from_tracks(cfg, fr, state, seg)
    wanted = jnp.zeros(M + 1, bool).at[jnp.where(other, occ, M)].set(True)[:M]
    cand = usable & ~claimed & (seg.area * s * s >= cfg.min_area_px) & (away | wanted)
    st, a_new = _new_tracks(fr, state, seg, inst, cand, cls)
    owner = jnp.where(owner >= 0, owner, jnp.full(M + 1, -1, jnp.int32).at[jnp.where(a_new >= 0, a_new, M)].set(
        jnp.arange(N, dtype=jnp.int32))[:M])
    new = (st.obj >= 0) & ~used
    cover = jnp.where(other, owner[occ], -1)
    new_cover = other & (cover >= 0) & (cover != jnp.arange(N))
    follow = jnp.where(seen, -1, jnp.where(new_cover, cover, state.follow))
    follow = _settle_cover(cfg, fr, state, follow, seen | new, a >= 0)
    cov_since = jnp.where(seen, -1, jnp.where(new_cover, state.t, state.covered_since))
    follow = jnp.where(new, -1, follow)
    cov_since = jnp.where(new, -1, cov_since)
    covered = follow >= 0

    # positions (frame pixels): the object itself where seen, held where lost; the ledger's: the cover's
    xy_seen = seg.xy[am]
    pos = jnp.where(seen[:, None], xy_seen, st.pos)
    step_v = xy_seen - state.pos
    vel = jnp.where((seen & seen0)[:, None], cfg.vel_keep * state.vel + (1 - cfg.vel_keep) * step_v, 0.0)
    vel = jnp.where(new[:, None], 0.0, vel)
    seen = seen | new
    full = seen & (frac >= 0.5) & ~new
    area_ref = jnp.where(full, jnp.maximum(seg.area[am], 0.97 * st.area_ref), st.area_ref)
    hist = jnp.where((seen & (frac >= 0.7) & ~new)[:, None], 0.9 * st.hist + 0.1 * seg.hist[am], st.hist)
    used = st.obj >= 0
    own_ref = jnp.where(used[:, None], _to_ref(fr, pos), 0.0)
    position = jnp.where(covered[:, None], own_ref[jnp.maximum(follow, 0)], own_ref)
    valid = used & (seen | covered)
    position = jnp.where(valid[:, None], position, state.position)

    # events: highlighted (white appears around it), recoloured, moving (the object itself, both frames)
    white = _ring_white(cls, inst, pos, RING_R * jnp.sqrt(area_ref / jnp.pi) + 0.5, jnp.where(a >= 0, a, -1))
    high = seen & (white - st.white0 >= cfg.white_rise)
    recol = seen & (frac >= 0.7) & (jnp.abs(seg.hist[am] - st.hist0).sum(-1) >= cfg.recolour) & ~new
    moving = seen & seen0 & ~new & (jnp.sum(jnp.square(position - state.position), -1) > cfg.still_px ** 2)
    flags = jnp.stack([high, recol, moving], -1)
    rests, events = _ledger_update(cfg, st, position, valid, flags)
    return st.replace(t=state.t + 1, follow=follow, position=position, visible=valid, lost=used & ~valid,
                      covered_since=cov_since, rests=rests, events=events, seen=seen, pos=pos, vel=vel,
                      area_ref=area_ref, hist=hist, flags=flags)


def _settle_cover(cfg, fr, state, follow, seen, claimed):
    """While a cover settles (the first ``settle`` frames after the object was covered), the cover is
    the still track nearest to where the object was last seen, within near_px: a container coming
    down in front of a cube hides it before its own container does, but only its own ends up over
    it. Once the cover moves (a swap carrying the object along), it is kept."""
    N = follow.shape[0]
    used = state.obj >= 0
    covered = (follow >= 0) & ~seen
    young = covered & (state.covered_since >= 0) & (state.t - state.covered_since <= cfg.settle)
    still = jnp.linalg.norm(state.vel, axis=-1) * fr.scale < cfg.still_px * cfg.every
    can = used & state.seen & (state.follow < 0) & still & claimed          # seen, still, not covered itself
    d = jnp.linalg.norm(state.pos[None] - state.pos[:, None], axis=-1)      # [track, candidate]
    d = jnp.where(can[None] & (jnp.arange(N)[None] != jnp.arange(N)[:, None]), d, jnp.inf)
    best = jnp.argmin(d, 1).astype(jnp.int32)
    d_best = jnp.min(d, 1)
    d_now = jnp.take_along_axis(d, jnp.maximum(follow, 0)[:, None], 1)[:, 0]
    cover_still = still[jnp.maximum(follow, 0)]
    move = young & cover_still & (d_best * fr.scale < cfg.near_px) & (d_best < d_now)
    return jnp.where(move, best, follow)


def _away_from_tracks(cfg, fr, state, seg):
    """bool[M]: segments farther than near_px from every used track (where it was seen, and its
    ledger position): only those may become new tracks on their own."""
    used = state.obj >= 0
    near = cfg.near_px / fr.scale
    d = jnp.minimum(jnp.linalg.norm(seg.xy[:, None] - state.pos[None], axis=-1),
                    jnp.linalg.norm(seg.xy[:, None] - (state.position[None] + 0.5) / fr.scale - 0.5, axis=-1))
    return ~jnp.any(used[None] & (d < near), axis=1)


def skip(cfg: PixelTrackerConfig, state: PixelTrackState) -> PixelTrackState:
    """A control step without a frame: positions, visibility and event flags held, ledger advanced."""
    rests, events = _ledger_update(cfg, state, state.position, state.visible, state.flags)
    return state.replace(t=state.t + 1, rests=rests, events=events)


# --------------------------------------------------------------------------- host
DESCRIPTIONS = {
    CUBE: "{c} cube (small {c} cube)", CONTAINER: "container ({c} container)", BUTTON: "button (red button)",
    TARGET: "{c} target (flat {c} disc)", BIN: "bin ({c} board with a square hole)",
    PEG: "peg (two-coloured bar)", BOX: "box ({c} box with a hole)", STICK: "stick (upright {c} stick)",
}


@dataclasses.dataclass
class PixelTracker(TrackLedger):
    """# host: static tables of the pixel tracker of one scene and frame size.

    ``init(frame, key)``, ``step(state, frame)``, ``skip(state)``: single episode, pure (``vmap`` over
    episodes, ``scan``/``while_loop`` over steps, one ``jit`` by the caller). ``descriptions(state)``,
    ``memory(state, descriptions, demonstration)``, ``view_batch(state)``: as ``SimTracker``'s."""
    cfg: PixelTrackerConfig
    frame_size: tuple
    n_labels: int
    n_tracks: int = 16
    ref_size: int = 256
    gate: Optional[Callable] = None

    @classmethod
    def from_perception(cls, perception, cfg: PixelTrackerConfig = PixelTrackerConfig(), n_tracks: int = 16,
                        ref_size: int = 256, gate=None) -> "PixelTracker":
        from ledger_jax.ledger.tracker import LETTERS
        if not 1 <= n_tracks <= len(LETTERS):
            raise ValueError(f"n_tracks: expected 1..{len(LETTERS)} (one letter each), got {n_tracks}")
        return cls(cfg, tuple(perception.size), perception.n_labels, n_tracks, ref_size, gate)

    @property
    def _fr(self) -> _Frame:
        return _Frame(int(self.frame_size[0]), int(self.frame_size[1]), int(self.ref_size), int(self.n_labels))

    def init(self, frame, key) -> PixelTrackState:
        """The tracks seeded from the first frame (single episode)."""
        return seed(self.cfg, self._fr, self.n_tracks, frame, key)

    def step(self, state: PixelTrackState, frame) -> PixelTrackState:
        return step(self.cfg, self._fr, state, frame, self.gate)

    def skip(self, state: PixelTrackState) -> PixelTrackState:
        return skip(self.cfg, state)

    def descriptions(self, state) -> List[str]:
        """# host: one description per used track of ONE episode, from its mask's colour and shape."""
        st = jax.device_get(state)
        n = int(np.sum(np.asarray(st.obj) >= 0))
        return [describe(int(st.kind[i]), int(st.colour[i])) for i in range(n)]


def describe(kind: int, colour: int) -> str:
    """'red cube (small red cube)', 'container (brown container)', ... from the codes."""
    return DESCRIPTIONS[kind].format(c=COLOR_CLASSES[colour])
