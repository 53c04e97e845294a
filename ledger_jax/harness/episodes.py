"""# host: one running episode's book-keeping, its demonstration transcript and its record.

``RunningEpisode`` is what the host keeps per slot between chunks (letters and descriptions of
the tracked objects, the plan, the decisions, the planner's accounting); ``episode_record`` is
the one place an episode's line of ``episodes.jsonl`` is built.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from typing import Any, Dict, List, Optional

import numpy as np

from envs.tasks import base as TB


@dataclasses.dataclass
class RunningEpisode:
    """# host: book-keeping of one running episode."""
    seed: int
    index: int
    instruction: str
    letters: List[str]
    descriptions: List[str]
    track_slots: List[int]
    transcript: Optional[str] = None
    demo_rows: Optional[Dict[str, list]] = None
    completed: List[Any] = dataclasses.field(default_factory=list)  # planner.Completed: the confirmed steps
    steps: List[Any] = dataclasses.field(default_factory=list)      # the plan's steps after the current one
    step: Any = None                                                 # the step being executed (as planned)
    subgoal: str = ""                                                # its subgoal as handed over ('' none)
    decisions: List[Dict[str, Any]] = dataclasses.field(default_factory=list)
    accounting: Any = None
    pending: Optional[concurrent.futures.Future] = None
    deferred: bool = False
    dropped_steps: int = 0                                           # steps whose held object slipped out
    end_reason: Optional[str] = None
    started: float = 0.0
    video: Optional[List[tuple]] = None        # per stepped control step: poses, colours, tracks (--videos)
    desc_by_slot: Dict[int, str] = dataclasses.field(default_factory=dict)

    def letter_of_slot(self) -> Dict[int, str]:
        return dict(zip(self.track_slots, self.letters))

    def refresh_tracks(self, track_obj, letters) -> None:
        """Objects discovered after the first frame extend the letters (A, B, ... in track order)."""
        ts = [int(o) for o in track_obj if o >= 0]
        if ts != self.track_slots:
            self.track_slots = ts
            self.letters = letters(len(ts))
            self.descriptions = [self.desc_by_slot[o] for o in ts]

    def gripper(self, held_slots) -> Optional[str]:
        """What GRIPPER NOW names: the held object's letter; for an untracked held object (a container
        lifted off a tracked cube), the object of the last completed pick."""
        if not len(held_slots):
            return None
        letter = self.letter_of_slot()
        if int(held_slots[0]) in letter:
            return letter[int(held_slots[0])]
        for c in reversed(self.completed):
            if c.step.action == "pick":
                return c.step.objs[0] if c.step.objs else None
        return None


def transcript(task, h: RunningEpisode, ep) -> str:
    """The demonstration's transcript from its per-step observations (``h.demo_rows``; freed after)."""
    from envs.tasks.demo import DemoRecord, demo_events
    from ledger_jax.ledger.transcript import Demonstration, transcribe
    rows = {k: np.concatenate(v, 0) for k, v in h.demo_rows.items()}
    T = len(rows.get("grip", []))
    rec = DemoRecord(valid=np.ones(T, bool), length=np.int32(T), front=np.zeros((0,), np.uint8),
                     wrist=np.zeros((0,), np.uint8), front_seg=np.zeros((0,), np.int32), **rows)
    events = demo_events(task, ep, rec)
    letter = h.letter_of_slot()
    ev = []
    for e in events:
        if e.get("obj") not in letter:
            continue
        onto = e.get("onto")
        ev.append({**e, "t": int(e["t"]) + 1, "obj": letter[e["obj"]],
                   "onto": letter.get(onto) if onto is not None else None})
    h.demo_rows = None
    return transcribe(Demonstration(objects=dict(zip(h.letters, h.descriptions)), events=ev))


@dataclasses.dataclass(frozen=True)
class EndState:
    """What the device says about a finished episode (one slot's values)."""
    status: int
    reason: int
    steps: int
    demo_steps: int
    privileged_steps: int
    fallback_boundaries: int
    difficulty: int


def episode_record(task, cfg, h: RunningEpisode, end: EndState) -> Dict[str, Any]:
    """The episode's line of ``episodes.jsonl``."""
    if h.end_reason is not None:
        status_name, reason = "fail", h.end_reason
    else:
        status_name = TB.STATUS_NAMES[end.status]
        reason = task.reasons[end.reason] if end.reason < len(task.reasons) else str(end.reason)
    acc = h.accounting
    return {
        "task": task.name, "suite": task.suite, "split": cfg.split, "seed": h.seed,
        "index": h.index, "difficulty": TB.DIFFICULTIES[end.difficulty], "status": status_name,
        "reason": reason, "steps": end.steps, "demo_steps": end.demo_steps,
        "instruction": h.instruction, "planner": cfg.planner, "policy": cfg.policy,
        "decision_loop": cfg.decision_loop, "decisions": h.decisions, "planner_calls": acc.decisions,
        "llm_requests": acc.calls,
        "cache_hits": acc.cache_hits, "tokens_in": acc.tokens_in, "tokens_out": acc.tokens_out,
        "planner_latency_s": round(acc.latency_s, 4), "invalid_replies": acc.invalid,
        "privileged_steps": end.privileged_steps, "fallback_boundaries": end.fallback_boundaries,
        "dropped_steps": h.dropped_steps,
        "completed": [{"subgoal": c.step.subgoal, "obj": c.step.obj, "t": c.t} for c in h.completed],
        "wall_s": round(time.time() - h.started, 3),
    }
