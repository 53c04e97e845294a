"""What the ledger sees: the closed loop's perception part, one protocol for every kind of tracker.

    init(ep, s, cand, key) -> (TrackState, seen)   device: the first frame; tracks enumerated among
                                                   the candidate object slots ``cand`` (the task's
                                                   ``tracked()``); ``seen``: the tracker's own state
    step(trk, seen, ep, s, observe) -> TrackState   device: one control step's update; ``observe``
                                                   (unbatched bool): this step has a frame (the
                                                   tracker sees every ``every``-th step)
    view(trk) -> per-slot rests and events          host: every slot's, in one device call
    memory(trk_i, descriptions, transcript, view_i) host: one episode's MEMORY (the planner's prompt)
    descriptions(trk_i, by_slot) -> [str]           host: one per used track (``by_slot``: the task's
                                                   descriptions per object slot, for a tracker whose
                                                   tracks are object slots)
    letters(n)                                      host: the ids of the first n tracks

Static attributes: ``name`` (the config's ``perception``: ``oracle`` is privileged), ``every``,
``renders`` (its device programs render: compiled at XLA level 1 on a CPU), ``by_slot`` (its
tracks are object slots).

``SimPerception`` (``oracle``) reads the simulator: the renderer's visibility query per object
slot, the projected centres, appearance events (``ledger_jax.ledger.tracker.SimTracker``).
Objects seen for the first time after the first frame (a cube revealed by a button press) get
the next free tracks, in slot order; their letters follow the first frame's.

``PixelPerception`` (``pixels``) sees the rendered front frame and an identity-free instance mask
only (``ledger_jax.ledger.pixel_tracker``); its tracks are its own, not object slots.
"""
from __future__ import annotations

import dataclasses
from typing import Any, List, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ledger_jax.ledger import pixel_tracker as PT
from ledger_jax.ledger import tracker as TR
from ledger_jax.ledger.perception import Perception, frame_key

MAX_TRACKS = 16


@struct.dataclass
class SimSeen:
    """``SimPerception``'s per-episode state."""
    ref_rgba: jax.Array      # f32[ngeom, 4] colours at enumeration (appearance events)
    cand: jax.Array          # bool[nobj]: object slots the tracker may enumerate (the task's tracked())


class SimPerception:
    """Object tracks from the simulator (``SimTracker``), for one task's scene."""
    name = "oracle"
    every = 1
    renders = False
    by_slot = True

    def __init__(self, env, cfg: TR.TrackerConfig = TR.TrackerConfig()):
        from envs import vocab
        self.env, self.scene, self.cfg = env, env.scene, cfg
        self.tracker = TR.SimTracker.from_scene(self.scene, cfg, n_tracks=min(MAX_TRACKS, self.scene.nobj))
        self._patch_slots = np.asarray(self.scene.slots("target"), np.int32)
        self._white = vocab.COLORS.index("white")

    @property
    def n_tracks(self) -> int:
        return self.tracker.n_tracks

    # ------------------------------------------------------------------ device (single episode)
    def _observe(self, s, ep, ref_rgba):
        """The tracker's view of one step. Highlight patches: white target discs that are in the
        workspace (not parked); the tracker records a highlight on the object a patch lies under."""
        hl_xy = hl_on = None
        if len(self._patch_slots):
            slots = jnp.asarray(self._patch_slots)
            pos = s.obs.obj_pos[slots]
            hl_xy = self.env.renderer.project(pos, "front", s.phys.xpos, s.phys.xquat)
            hl_on = (ep.obj_color[slots] == self._white) & (pos[:, 0] < 1.0)   # not parked
        return TR.observe(self.env.renderer, self.scene, s.phys.xpos, s.phys.xquat, s.rgba, ref_rgba,
                          highlight_xy=hl_xy, highlight_on=hl_on, near_px=self.cfg.near_px)

    def init(self, ep, s, cand, key):
        ref = s.rgba
        o0 = self._observe(s, ep, ref)
        track_obj = TR.enumerate_tracks(cand, o0.frac, self.tracker.n_tracks, self.cfg.found_above)
        trk = self.tracker.step(self.tracker.init(track_obj, key), o0)
        return trk, SimSeen(ref_rgba=ref, cand=jnp.asarray(cand, bool))

    def step(self, trk: TR.TrackState, seen: SimSeen, ep, s, observe=True) -> TR.TrackState:
        o = self._observe(s, ep, seen.ref_rgba)
        return discover(self.tracker.step(trk, o), seen.cand, o.frac, self.cfg.found_above)

    # ------------------------------------------------------------------ host
    def view(self, trk: TR.TrackState):
        """# host: every slot's rests and events (numpy), in one device call."""
        return jax.device_get(self.tracker.view_batch(trk))

    def memory(self, trk_i: TR.TrackState, descriptions: Sequence[str], transcript: Optional[str], view_i: Any):
        """# host: one episode's MEMORY JSON."""
        return self.tracker.memory(trk_i, descriptions, transcript, view=view_i)

    @staticmethod
    def descriptions(trk_i, by_slot: Mapping[int, str]) -> List[str]:
        """# host: the task's description of each tracked object slot."""
        return [by_slot[int(o)] for o in np.asarray(trk_i.obj) if o >= 0]

    @staticmethod
    def letters(n: int) -> List[str]:
        return TR.SimTracker.letters(n)


PIXEL_MAX_TRACKS = 26       # one letter each; VideoUnmask shows 15 containers and 3 cubes


class PixelPerception:
    """Tracks from the front camera's frames and identity-free instance masks (``PixelTracker``),
    for one task's scene: frames of ``res`` x ``res`` pixels, every ``every``-th control step,
    with or without shadow rays. The relabelling key of frame t comes from the episode's key."""
    name = "pixels"
    renders = True
    by_slot = False

    def __init__(self, env, res: int = 256, every: int = 1, shadows: bool = True,
                 cfg: Optional[PT.PixelTrackerConfig] = None):
        self.env, self.scene = env, env.scene
        self.camera = Perception.from_scene(self.scene, res, renderer=env.renderer, shadows=shadows)
        self.cfg = dataclasses.replace(cfg or PT.PixelTrackerConfig(), every=int(every))
        self.every = int(every)
        self.tracker = PT.PixelTracker.from_perception(self.camera, self.cfg,
                                                       n_tracks=min(PIXEL_MAX_TRACKS, self.scene.nobj))

    @property
    def n_tracks(self) -> int:
        return self.tracker.n_tracks

    def frame(self, xpos, xquat, rgba, key, t):
        """Device: the tracker's frame of one world's poses and colours at tick ``t`` (its relabelling
        key from the episode's ``key``)."""
        return self.camera.frame(xpos, xquat, rgba, frame_key(key, t))

    def _frame(self, s, key, t):
        return self.frame(s.phys.xpos, s.phys.xquat, s.rgba, key, t)

    # ------------------------------------------------------------------ device (single episode)
    def init(self, ep, s, cand, key):
        """Tracks seeded from the first frame; ``cand`` (the task's object slots) is not used."""
        return self.tracker.init(self._frame(s, key, 0), key), None

    def step(self, trk: PT.PixelTrackState, seen, ep, s, observe=True) -> PT.PixelTrackState:
        """``observe`` must be unbatched under ``vmap`` (then the ``cond`` stays a branch and the
        frame is rendered only on observed steps)."""
        return jax.lax.cond(observe, lambda: self.tracker.step(trk, self._frame(s, trk.key, trk.t)),
                            lambda: self.tracker.skip(trk))

    # ------------------------------------------------------------------ host
    def view(self, trk):
        """# host: every slot's rests and events (numpy), in one device call."""
        return jax.device_get(self.tracker.view_batch(trk))

    def memory(self, trk_i, descriptions: Sequence[str], transcript: Optional[str], view_i: Any):
        """# host: one episode's MEMORY JSON."""
        return self.tracker.memory(trk_i, descriptions, transcript, view=view_i)

    def descriptions(self, trk_i, by_slot: Mapping[int, str] = None) -> List[str]:
        """# host: from each track's mask colour and shape (``by_slot`` is not used)."""
        return self.tracker.descriptions(trk_i)

    @staticmethod
    def letters(n: int) -> List[str]:
        return TR.SimTracker.letters(n)


def make_perception(env, privilege) -> Any:
    """The perception part a run's privilege settings (``ledger_jax.privilege.Privilege``) name
    (``privilege.PERCEPTIONS``: ``oracle`` -> ``SimPerception``, ``pixels`` -> ``PixelPerception``)."""
    if privilege.perception == "pixels":
        return PixelPerception(env, privilege.perception_res, privilege.perception_every,
                               privilege.perception_shadows)
    return SimPerception(env)


def discover(trk: TR.TrackState, cand, frac, found_above) -> TR.TrackState:
    """Objects seen for the first time after the first frame (a cube revealed by a button press)
    get the next free tracks, in slot order; their letters follow the first frame's."""
    nobj = cand.shape[0]
    used = trk.obj >= 0
    tracked = jnp.zeros(nobj + 1, bool).at[jnp.where(used, trk.obj, nobj)].set(True)[:nobj]
    new = cand & ~tracked & (frac >= found_above)
    new_rank = jnp.cumsum(new) - 1
    free_rank = jnp.cumsum(~used) - 1
    slots = jnp.arange(nobj, dtype=jnp.int32)
    hit = (~used)[:, None] & new[None, :] & (new_rank[None, :] == free_rank[:, None])
    take = hit.any(1)
    # Fill free tracks only in order (a track after an unused one never gets an object first).
    take = take & (jnp.cumsum(~take & ~used) == 0)
    obj = jnp.where(take, jnp.sum(jnp.where(hit, slots[None, :], 0), 1), trk.obj).astype(jnp.int32)
    return trk.replace(obj=obj)
