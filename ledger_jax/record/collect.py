"""Per-episode frame arrays from ``policies.rollout.Runner``'s per-step records (host, between chunks).

``collect_batch(runner, eps)`` runs a batch of episodes with oracle subgoals and the scripted
executor and returns one ``EpisodeLog`` per episode: the arrays of ``schema.STATE_ARRAYS`` over
the episode's frames (demonstration and rollout; a finished episode's frozen steps dropped) and
its outcome. Each chunk's record is read while the device runs the next chunk.
"""
from __future__ import annotations

import dataclasses
from collections import namedtuple
from typing import Dict, List

import jax
import numpy as np

from envs.tasks import base
from ledger_jax.data import schema

_FIELDS = ("xpos", "xquat", "joint_action", "sub_tid", "sub_slots", "sub_yx", "flags", "in_demo", "rgba_own")
_PICTURES = ("live_xpos", "live_xquat")   # kept when the Runner records every body's pose (live_poses)
_Obs = namedtuple("_Obs", "q grip")


@jax.jit
def _robot_state(q, grip):
    """The pi0.5 runner's robot state of every [B, K] step (the same function, on the device)."""
    from policies.pi05.closed_loop import robot_state
    return jax.vmap(jax.vmap(lambda a, b: robot_state(_Obs(a, b))))(q, grip)


@dataclasses.dataclass
class EpisodeLog:
    """One recorded episode (host numpy): ``arrays`` as ``schema.STATE_ARRAYS`` declares them."""
    task: str
    suite: str
    split: str
    seed: int
    index: int
    difficulty: int
    instruction: str
    status: str
    reason: str
    steps: int                       # rollout control steps (the demonstration's not counted)
    arrays: Dict[str, np.ndarray]
    live: Dict[str, np.ndarray] = dataclasses.field(default_factory=dict)   # Runner(live_poses=True): every pose

    @property
    def key(self):
        return (self.task, self.split, int(self.seed), int(self.index))

    @property
    def length(self) -> int:
        return int(len(self.arrays["state"]))

    @property
    def demo_length(self) -> int:
        return int(self.arrays["is_demo"].sum())


class Collector:
    """``Runner.run(on_chunk=...)`` handler: keeps each episode's live steps (host)."""

    def __init__(self, batch: int):
        self.parts: List[Dict[str, list]] = [{k: [] for k in _FIELDS + _PICTURES + ("state", "rgba_at")}
                                             for _ in range(batch)]
        self.steps = 0                 # frames kept over the batch (control steps written)

    def __call__(self, rec) -> None:
        live = np.asarray(rec["live"])
        if not live.any():
            return
        host = jax.device_get({k: rec[k] for k in _FIELDS + _PICTURES if k in rec})
        host["state"] = np.asarray(_robot_state(rec["q"], rec["grip"]))
        own = host["rgba_own"] & live
        counts = live.sum(1)
        cuts = np.cumsum(counts)[:-1]
        for k, v in host.items():
            for part, piece in zip(self.parts, np.split(np.asarray(v)[live], cuts)):
                part[k].append(piece)
        if own.any():       # colours other than the episode's own: fetched only when some step shows them
            rgba = np.asarray(rec["rgba"])
            for b in np.nonzero(own.any(1))[0]:
                self.parts[b]["rgba_at"].append((sum(len(p) for p in self.parts[b]["flags"][:-1]),
                                                 own[b][live[b]], rgba[b][live[b]]))
        self.steps += int(counts.sum())

    def pictures(self, b: int) -> Dict[str, np.ndarray]:
        return {k: np.concatenate(self.parts[b][k]) for k in _PICTURES if self.parts[b][k]}

    def arrays(self, b: int, geom_rgba: np.ndarray) -> Dict[str, np.ndarray]:
        """Episode ``b``'s arrays (``schema.STATE_ARRAYS``); its colours as a palette whose row 0 is
        the episode's own ``geom_rgba``."""
        p = {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in self.parts[b].items()
             if k not in ("rgba_at",) + _PICTURES}
        T = len(p["flags"])
        index = np.zeros(T, np.int32)
        palette = [np.asarray(geom_rgba, np.float32)]
        for start, own, rgba in self.parts[b]["rgba_at"]:
            for t in np.nonzero(own)[0]:
                hit = next((i for i, c in enumerate(palette) if np.array_equal(c, rgba[t])), None)
                if hit is None:
                    palette.append(np.asarray(rgba[t], np.float32))
                    hit = len(palette) - 1
                index[start + t] = hit
        return dict(xpos=p["xpos"].astype(np.float32), xquat=p["xquat"].astype(np.float32),
                    rgba_palette=np.stack(palette), rgba_index=index, state=p["state"].astype(np.float32),
                    action=p["joint_action"].astype(np.float32), sub_tid=p["sub_tid"].astype(np.int16),
                    sub_slots=p["sub_slots"].astype(np.int8), sub_yx=p["sub_yx"].astype(np.float32),
                    is_demo=p["in_demo"].astype(bool), flags=p["flags"].astype(np.uint8))


def collect_batch(runner, eps, split: str, seeds, keep: int | None = None) -> tuple[List[EpisodeLog], int]:
    """# host: run the batch ``eps`` (batched Episode, seeds[b] its seed) in oracle mode; logs of
    its first ``keep`` episodes (the rest pad the batch) and the frames the batch kept."""
    env = runner.env
    task = env.task
    B = int(np.shape(eps.index)[0])
    col = Collector(B)
    res = runner.run(eps, mode="oracle", on_chunk=col)
    ep_np = jax.device_get(eps)
    logs = []
    for b in range(B if keep is None else keep):
        one = jax.tree.map(lambda x: x[b], ep_np)
        st = int(res["status"][b])
        logs.append(EpisodeLog(task=task.name, suite=task.suite, split=split, seed=int(seeds[b]),
                               index=int(res["index"][b]), difficulty=int(res["difficulty"][b]),
                               instruction=task.instruction(one), status=base.STATUS_NAMES[st],
                               reason=task.reasons[int(res["reason"][b])], steps=int(res["steps"][b]),
                               arrays=col.arrays(b, one.geom_rgba), live=col.pictures(b)))
    return logs, col.steps
