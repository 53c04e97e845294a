"""``SimTracker``: object tracks from the simulator, with the paper's recovery gate.

Device part (single episode, pure; ``vmap`` over episodes at the call site):
  - :func:`observe`: per scene-object slot, the image [x, y] of its centre (projection),
    its visible fraction and the entity occluding the rest (the renderer's visibility
    query), and appearance flags (:data:`APPEARANCE_KINDS`).
  - :func:`tracker_init` / :func:`tracker_step`: a :class:`TrackState` over N tracks.
    Per step and track: a visible object updates its position; a lost one goes through
    the recovery gate "hidden by the robot arm or by another entity?". Arm: wait
    (``visible`` False, position held) for the object to reappear. Another entity:
    ``covered_since = t`` and the track follows the covering entity from then on, so a
    covered object's position is where its cover is now (how swaps are captured). The cover
    is the object directly over it (a ray from the object towards the camera), re-checked while
    covered, since the camera ray may meet a taller neighbour in front first. When the object itself is seen again the cover
    is cleared. Stationary intervals and appearance
    event intervals are updated by the streaming form of :mod:`.intervals`.
  - A fault model (:class:`FaultModel`: position noise, dropped frames, identity swaps).
Host part: :class:`SimTracker` enumerates objects in the first frame (letters A, B, ...,
descriptions such as "red cube (small red cube)") and renders the MEMORY JSON of one
episode at decision time (:meth:`SimTracker.memory`).

The default gate answers from the occluder's segmentation id; :class:`HostGate` plugs in
any host-side answer (an LLM shown the annotated frame) through ``jax.pure_callback``.
:class:`SegmentationTracker` is the adapter interface for an external tracker (SAM3).
"""
from __future__ import annotations

import dataclasses
import functools
import string
from typing import Callable, List, Optional, Protocol, Sequence, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ledger_jax.ledger import intervals as I

APPEARANCE_KINDS = ("highlighted", "recoloured")
# Event intervals recorded per track: the appearance flags, then "moving" (the object itself, not a
# cover its track follows, was seen on two consecutive frames and moved more than ``still_px``: as
# opposed to a rest broken because the object was hidden, e.g. by the passing arm).
TRACK_EVENT_KINDS = APPEARANCE_KINDS + ("moving",)
LETTERS = string.ascii_uppercase


@dataclasses.dataclass(frozen=True)
class FaultModel:
    """Tracker faults (all off by default). noise_px: std of Gaussian position noise;
    drop_rate: probability that a frame is dropped (every track invalid, state held);
    swap_rate: probability per step that two tracks exchange identities."""
    noise_px: float = 0.0
    drop_rate: float = 0.0
    swap_rate: float = 0.0

    def __post_init__(self):
        for f in ("drop_rate", "swap_rate"):
            if not 0.0 <= getattr(self, f) <= 1.0:
                raise ValueError(f"faults.{f}: expected 0..1, got {getattr(self, f)}")
        if self.noise_px < 0:
            raise ValueError(f"faults.noise_px: expected >= 0, got {self.noise_px}")


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """lost_below / found_above: visible-fraction hysteresis (a track is lost below the
    first, and a lost or covered object is found again at the second)."""
    lost_below: float = 0.15
    found_above: float = 0.35
    still_px: float = 1.0
    min_len: int = 8                  # 0.4 s: a container slowing down mid-swap is not a rest
    max_rests: int = 8
    max_events: int = 4
    near_px: float = 12.8
    faults: FaultModel = FaultModel()

    def __post_init__(self):
        if not 0.0 <= self.lost_below <= self.found_above <= 1.0:
            raise ValueError(f"lost_below/found_above: need 0 <= lost_below <= found_above <= 1, got "
                             f"{self.lost_below}, {self.found_above}")
        if self.near_px <= 0:
            raise ValueError(f"near_px: expected > 0, got {self.near_px}")


@struct.dataclass
class TrackObs:
    """One control step of one episode, per scene-object slot (nobj).

    xy float[nobj, 2] image [x, y] of each object's centre; frac float[nobj] visible
    fraction; occluder int32[nobj] entity id in front of the hidden part (-1 none);
    appear bool[nobj, K] appearance flags (K = len(APPEARANCE_KINDS)); cover int32[nobj] (optional)
    the first entity met going from the object towards the camera (the object's own geoms skipped):
    what lies directly over it, where ``occluder`` is what the camera ray meets first (a taller
    neighbour in front, seen from the camera, hides a cube as much as the container over it)."""
    xy: jax.Array
    frac: jax.Array
    occluder: jax.Array
    appear: jax.Array
    cover: Optional[jax.Array] = None


@struct.dataclass
class TrackState:
    """N tracks of one episode. obj: the scene object slot each track follows by identity
    (-1 unused); follow: the covering object slot while covered (-1 otherwise)."""
    t: jax.Array
    key: jax.Array
    obj: jax.Array
    follow: jax.Array
    position: jax.Array
    visible: jax.Array
    lost: jax.Array
    covered_since: jax.Array
    rests: I.RestState          # leaves [N, ...]
    events: I.RestState         # leaves [N, K, ...]


# --------------------------------------------------------------------------- device
def object_centres_local(scene) -> np.ndarray:
    """float32[nobj, 3]: mean of each object's geom centres in its body frame (static)."""
    m = scene.mj_model
    return np.stack([m.geom_pos[g].mean(0) if len(g) else np.zeros(3) for g in scene.obj_geoms]).astype(np.float32)


def observe(renderer, scene, xpos, xquat, geom_rgba, ref_rgba, camera="front", highlight_xy=None,
            highlight_on=None, near_px: float = 12.8) -> TrackObs:
    """Build a :class:`TrackObs` from one world's body poses (device, single world).

    recoloured: an object's own geoms' mean rgb differs from ``ref_rgba`` (its colours at
    enumeration) by more than 0.1; highlighted: one of its own geoms that was transparent
    at enumeration is drawn now (a patch attached to it), or a separate highlight patch
    (``highlight_xy`` float[H, 2] image positions, ``highlight_on`` bool[H]) is co-located
    with the object."""
    from envs.tasks.geometry import quat_to_mat
    body = jnp.asarray(scene.obj_body)
    centre = xpos[body] + jnp.einsum("nij,nj->ni", quat_to_mat(xquat[body]), jnp.asarray(object_centres_local(scene)))
    xy = renderer.project(centre, camera, xpos, xquat)
    frac, occ = renderer.visibility(xpos, xquat, jnp.asarray(scene.obj_entity), camera, geom_rgba)
    return TrackObs(xy=xy, frac=frac, occluder=occ,
                    appear=appearance_flags(scene, xy, geom_rgba, ref_rgba, highlight_xy, highlight_on, near_px),
                    cover=cover_entities(renderer, scene, centre, xpos, xquat, geom_rgba, camera))


def cover_entities(renderer, scene, centre, xpos, xquat, geom_rgba, camera="front"):
    """int32[nobj]: per object, the entity hit by a ray from its centre towards the camera with its
    own geoms skipped (-1: nothing over it)."""
    own = jnp.asarray(_own_geoms(scene))
    cam, _ = renderer.camera_pose(camera, xpos, xquat)
    rgba = jnp.asarray(geom_rgba)

    def first(c, own_i):
        r = rgba.at[:, 3].set(jnp.where(own_i, 0.0, rgba[:, 3]))
        return renderer.raycast(c, cam - c, xpos, xquat, r)[1]
    return jax.vmap(first)(centre, own).reshape(-1).astype(jnp.int32)


def _own_geoms(scene) -> np.ndarray:
    """bool[nobj, ngeom]: the geoms of each object slot (static)."""
    own = np.zeros((len(scene.obj_geoms), scene.mj_model.ngeom), bool)
    for i, g in enumerate(scene.obj_geoms):
        own[i, np.asarray(g, int)] = True
    return own


def appearance_flags(scene, xy, geom_rgba, ref_rgba, highlight_xy=None, highlight_on=None, near_px=12.8):
    """bool[nobj, K]: (highlighted, recoloured) per object slot (see :func:`observe`)."""
    nobj = len(scene.obj_geoms)
    owner = np.full(scene.mj_model.ngeom, nobj, np.int32)
    for i, g in enumerate(scene.obj_geoms):
        owner[g] = i
    owner = jnp.asarray(owner)
    rgba, ref = jnp.asarray(geom_rgba), jnp.asarray(ref_rgba)
    drawn = (ref[:, 3] > 0).astype(jnp.float32)                     # geoms visible at enumeration
    d = jnp.abs(rgba[:, :3] - ref[:, :3]).max(-1) * drawn
    n = jax.ops.segment_sum(drawn, owner, nobj + 1)[:nobj]
    recol = jax.ops.segment_sum(d, owner, nobj + 1)[:nobj] / jnp.maximum(n, 1) > 0.1
    appeared = ((ref[:, 3] == 0) & (rgba[:, 3] > 0)).astype(jnp.float32)
    high = jax.ops.segment_sum(appeared, owner, nobj + 1)[:nobj] > 0
    if highlight_xy is not None:
        near = jnp.sum(jnp.square(xy[:, None] - highlight_xy[None]), -1) < near_px ** 2
        high = high | jnp.any(near & jnp.asarray(highlight_on)[None], axis=1)
    return jnp.stack([high, recol], -1)


def enumerate_tracks(candidates, frac0, n_tracks: int, found_above: float):
    """int32[N]: the candidate slots visible in the first frame, in slot order (-1 pads)."""
    ok = jnp.asarray(candidates, bool) & (jnp.asarray(frac0) >= found_above)
    rank = jnp.cumsum(ok) - 1
    slots = jnp.arange(ok.shape[0], dtype=jnp.int32)
    hit = ok[None, :] & (rank[None, :] == jnp.arange(n_tracks)[:, None])
    return jnp.where(hit.any(1), jnp.sum(jnp.where(hit, slots[None, :], 0), 1), -1).astype(jnp.int32)


def tracker_init(cfg: TrackerConfig, track_obj, key) -> TrackState:
    """Initial state; ``track_obj`` int32[N] object slot per track (-1 unused)."""
    track_obj = jnp.asarray(track_obj, jnp.int32)
    N = track_obj.shape[0]
    K = len(TRACK_EVENT_KINDS)
    rests = jax.vmap(lambda _: I.rest_init(cfg.max_rests))(jnp.arange(N))
    events = jax.vmap(lambda _: jax.vmap(lambda _: I.rest_init(cfg.max_events))(jnp.arange(K)))(jnp.arange(N))
    return TrackState(t=jnp.zeros((), jnp.int32), key=key, obj=track_obj, follow=jnp.full(N, -1, jnp.int32),
                      position=jnp.zeros((N, 2), jnp.float32), visible=jnp.zeros(N, bool), lost=jnp.zeros(N, bool),
                      covered_since=jnp.full(N, -1, jnp.int32), rests=rests, events=events)


def segmentation_gate(entity_is_arm, entity_obj):
    """Default gate: 'another entity' when the occluder is a known object that is not the arm."""
    entity_is_arm = jnp.asarray(entity_is_arm, bool)
    entity_obj = jnp.asarray(entity_obj, jnp.int32)

    def gate(occluder, need, state):
        e = jnp.maximum(occluder, 0)
        return (occluder >= 0) & ~entity_is_arm[e] & (entity_obj[e] >= 0)
    return gate


def tracker_step(cfg: TrackerConfig, state: TrackState, obs: TrackObs, entity_obj, gate) -> TrackState:
    """One control step of one episode (pure). ``entity_obj`` int32[nentity]: object slot
    of each segmentation entity (-1 for background and robot links); ``gate(occluder[N],
    need[N], state) -> bool[N]`` answers 'hidden by another entity?' where ``need`` (the
    tracks lost this step and not covered); other entries are ignored."""
    f = cfg.faults
    key, k_noise, k_drop, k_swap, k_pair = jax.random.split(state.key, 5)
    N = state.obj.shape[0]
    used = state.obj >= 0
    tracks = jnp.arange(N)
    entity_obj = jnp.asarray(entity_obj, jnp.int32)

    # identity swap fault: two used tracks exchange what they follow
    if f.swap_rate > 0:
        pair = jax.random.choice(k_pair, N, (2,), replace=False, p=used / jnp.maximum(used.sum(), 1))
        do = (jax.random.uniform(k_swap) < f.swap_rate) & (used.sum() >= 2)
        swapped = jnp.where(tracks == pair[0], pair[1], jnp.where(tracks == pair[1], pair[0], tracks))
        perm = jnp.where(do, swapped, tracks)
        obj, follow, cov = state.obj[perm], state.follow[perm], state.covered_since[perm]
    else:
        obj, follow, cov = state.obj, state.follow, state.covered_since

    o = jnp.maximum(obj, 0)
    covered = follow >= 0
    was_seen = state.visible & ~covered        # last frame the track showed the object itself
    frac = obs.frac[o]
    thresh = jnp.where(state.lost | covered, cfg.found_above, cfg.lost_below)
    seen = used & (frac >= thresh)
    occ = obs.occluder[o]
    need = used & ~seen & ~covered
    other = need & gate(occ, need, state)
    # The cover: what lies directly over the object (``obs.cover``) when that is an object, else the
    # occluder. A covered track keeps checking it and follows the object over it now (never the
    # arm): a container coming down in front of a cube's own is met first by the camera ray, and
    # is the first occluder while the covers come down. Its covered_since is kept.
    over = obs.occluder if obs.cover is None else obs.cover
    over_e = over[o]
    over_obj = entity_obj[jnp.maximum(over_e, 0)]
    over_ok = (over_e >= 0) & (over_obj >= 0) & (over_obj != o)
    cover_obj = jnp.where(over_ok, over_obj, entity_obj[jnp.maximum(occ, 0)])
    new_cover = other & (cover_obj >= 0)
    recover = used & ~seen & covered & over_ok & (over_obj != follow)
    follow = jnp.where(seen, -1, jnp.where(new_cover | recover, cover_obj, follow))
    cov = jnp.where(seen, -1, jnp.where(new_cover, state.t, cov))
    covered = follow >= 0
    valid = seen | (used & covered)
    src = jnp.where(covered, follow, o)
    pos = obs.xy[jnp.maximum(src, 0)]
    if f.noise_px > 0:
        pos = pos + f.noise_px * jax.random.normal(k_noise, pos.shape)
    lost = used & ~valid

    if f.drop_rate > 0:                      # a dropped frame: nothing observed, state held
        drop = jax.random.uniform(k_drop) < f.drop_rate
        valid = valid & ~drop
        pos = jnp.where(drop, state.position, pos)
        follow = jnp.where(drop, state.follow, follow)
        cov = jnp.where(drop, state.covered_since, cov)
        lost = jnp.where(drop, state.lost, lost)
    position = jnp.where(valid[:, None], pos, state.position)

    rests = jax.vmap(lambda s, p, v: I.rest_update(s, p, v, still_px=cfg.still_px, min_len=cfg.min_len))(
        state.rests, position, valid)
    appear = obs.appear[o] & valid[:, None]
    # seen moving: the object itself (not a cover it follows) on both frames, displaced > still_px
    moving = seen & was_seen & (jnp.sum(jnp.square(position - state.position), -1) > cfg.still_px ** 2)
    flags = jnp.concatenate([appear, moving[:, None]], axis=1)                  # [N, len(TRACK_EVENT_KINDS)]
    events = jax.vmap(jax.vmap(lambda s, v: I.rest_update(s, jnp.zeros(2), v, still_px=1.0, min_len=1)))(
        state.events, flags)
    return TrackState(t=state.t + 1, key=key, obj=obj, follow=follow, position=position, visible=valid, lost=lost,
                      covered_since=cov, rests=rests, events=events)


def tracker_view(cfg: TrackerConfig, state: TrackState):
    """(rests Intervals [N, R], events Intervals [N, K, E]) including open runs."""
    rests = jax.vmap(lambda s: I.rest_view(s, min_len=cfg.min_len))(state.rests)
    events = jax.vmap(jax.vmap(lambda s: I.rest_view(s, min_len=1)))(state.events)
    return rests, events


@functools.lru_cache(maxsize=None)
def _view_jit(cfg: TrackerConfig):
    return jax.jit(functools.partial(tracker_view, cfg))


@functools.lru_cache(maxsize=None)
def _view_batch_jit(cfg: TrackerConfig):
    return jax.jit(jax.vmap(functools.partial(tracker_view, cfg)))


# --------------------------------------------------------------------------- adapters
@runtime_checkable
class SegmentationTracker(Protocol):
    """Adapter interface for an external video segmentation tracker such as SAM3 (host).

    ``start(frame, prompts)``: frame uint8[H, W, 3], prompts one text description per
    object; returns the number of instances found. ``step(frame)``: per-object boolean
    masks bool[N, H, W] (all False while an instance is lost). :func:`masks_to_obs` turns
    masks into the centroid/visibility part of a :class:`TrackObs`."""

    def start(self, frame: np.ndarray, prompts: Sequence[str]) -> int: ...

    def step(self, frame: np.ndarray) -> np.ndarray: ...


def masks_to_obs(masks, ref_area, occluder=None) -> TrackObs:
    """TrackObs from masks bool[N, H, W]: xy = mask centroid [x, y], frac = area / ref_area
    (clipped to 1), occluder from the caller (e.g. the segment that replaced the mask)."""
    masks = jnp.asarray(masks, bool)
    N, H, W = masks.shape
    area = masks.sum((1, 2)).astype(jnp.float32)
    ys, xs = jnp.mgrid[0:H, 0:W]
    cx = jnp.sum(masks * xs, (1, 2)) / jnp.maximum(area, 1)
    cy = jnp.sum(masks * ys, (1, 2)) / jnp.maximum(area, 1)
    occ = jnp.full(N, -1, jnp.int32) if occluder is None else jnp.asarray(occluder, jnp.int32)
    return TrackObs(xy=jnp.stack([cx, cy], -1), frac=jnp.minimum(area / jnp.maximum(jnp.asarray(ref_area), 1), 1.0),
                    occluder=occ, appear=jnp.zeros((N, len(APPEARANCE_KINDS)), bool))


class HostGate:
    """Recovery gate answered on the host, e.g. by an LLM shown the annotated frame.

    ``ask(episode, track, t, occluder) -> str`` is called for each track that needs an
    answer (``episode`` is the batch index under ``vmap``, else 0); an answer mentioning
    "arm" or "robot" means wait, anything else means another entity. Runs through
    ``jax.pure_callback``, so it works inside ``jit``/``scan`` (one host round trip a step)."""

    def __init__(self, ask: Callable[[int, int, int, int], str]):
        self.ask = ask

    def _host(self, occ, need, t):
        occ, need = np.asarray(occ), np.asarray(need)
        t = np.broadcast_to(np.asarray(t)[..., None] if np.ndim(t) == occ.ndim - 1 else np.asarray(t), occ.shape)
        out = np.zeros(occ.shape, bool)
        for idx in zip(*np.nonzero(need)):
            ep = int(idx[0]) if occ.ndim > 1 else 0
            ans = str(self.ask(ep, int(idx[-1]), int(t[idx]), int(occ[idx]))).lower()
            out[idx] = not ("arm" in ans or "robot" in ans)
        return out

    def __call__(self, occluder, need, state):
        shape = jax.ShapeDtypeStruct(occluder.shape, jnp.bool_)
        return jax.pure_callback(self._host, shape, occluder, need, state.t, vmap_method="expand_dims")


# --------------------------------------------------------------------------- host
class TrackLedger:
    """# host: what every tracker hands the planner, from its state's ledger fields (``obj`` >= 0 marks
    the used tracks, which come first; ``position``, ``visible``, ``covered_since``, ``rests``,
    ``events``). Subclasses set ``cfg`` (``min_len``, ``near_px``)."""
    cfg: TrackerConfig

    @staticmethod
    def letters(n: int) -> List[str]:
        if n > len(LETTERS):
            raise ValueError(f"n_tracks: at most {len(LETTERS)} letters, got {n}")
        return list(LETTERS[:n])

    def view_batch(self, state):
        """Device: ``tracker_view`` (rests, events) of every episode of a batch in one call; row i
        is what ``memory(..., view=...)`` takes for episode i (the harness asks once per chunk
        instead of one device round trip per decision)."""
        return _view_batch_jit(self.cfg)(state)

    def memory(self, state, descriptions: Sequence[str], demonstration: Optional[str] = None,
               view=None) -> dict:
        """# host: the MEMORY dict of ONE episode (``state`` without a batch axis). ``view``: this
        episode's (rests, events) row of ``view_batch``, if already computed."""
        from ledger_jax.ledger.memory import memory_dict
        st = jax.device_get(state)
        rests, events = jax.device_get(view if view is not None else _view_jit(self.cfg)(state))
        n = int(np.sum(np.asarray(st.obj) >= 0))
        if len(descriptions) != n:
            raise ValueError(f"descriptions: expected {n} (one per used track), got {len(descriptions)}")
        ev = []
        for i in range(n):
            lst = []
            for k, kind in enumerate(TRACK_EVENT_KINDS):
                for s, e in zip(events.start[i, k], events.end[i, k]):
                    if s >= 0:
                        lst.append({"t": [int(s), int(e)], "kind": kind})
            ev.append(sorted(lst, key=lambda x: x["t"][0]))
        return memory_dict(ids=self.letters(n), descriptions=list(descriptions), position=st.position[:n],
                           visible=st.visible[:n], covered_since=st.covered_since[:n],
                           rest_start=rests.start[:n], rest_end=rests.end[:n], rest_mean=rests.mean[:n],
                           near_px=self.cfg.near_px, demonstration=demonstration, events=ev)


@dataclasses.dataclass
class SimTracker(TrackLedger):
    """# host: static tables + the jitted step over a batch of episodes.

    entity_obj int32[nentity]: object slot of each segmentation id (-1 background/robot);
    entity_is_arm bool[nentity]; n_tracks: capacity N of tracked objects."""
    cfg: TrackerConfig
    entity_obj: np.ndarray
    entity_is_arm: np.ndarray
    n_tracks: int = 8
    gate: Optional[Callable] = None

    @classmethod
    def from_scene(cls, scene, cfg: TrackerConfig = TrackerConfig(), n_tracks: int = 8, gate=None) -> "SimTracker":
        n = len(scene.entity_names)
        entity_obj = np.full(n, -1, np.int32)
        entity_obj[np.asarray(scene.obj_entity)] = np.arange(len(scene.obj_entity))
        arm = np.zeros(n, bool)
        arm[np.asarray(scene.robot_entities)] = True
        return cls(cfg, entity_obj, arm, n_tracks, gate)

    def _gate(self):
        return self.gate if self.gate is not None else segmentation_gate(self.entity_is_arm, self.entity_obj)

    def init(self, track_obj, key) -> TrackState:
        """Single episode (vmap over episodes)."""
        return tracker_init(self.cfg, track_obj, key)

    def step(self, state: TrackState, obs: TrackObs) -> TrackState:
        """Single episode, pure (vmap over episodes, scan over steps)."""
        return tracker_step(self.cfg, state, obs, self.entity_obj, self._gate())


def describe(color: str, kind: str, size: str = "small") -> str:
    """'red', 'cube' -> 'red cube (small red cube)'."""
    return f"{color} {kind} ({size} {color} {kind})"
