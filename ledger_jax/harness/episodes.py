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
    transcript_info: Optional[Dict[str, Any]] = None   # the record's "transcript": captioner, error rate, errors

    def letter_of_slot(self) -> Dict[int, str]:
        return dict(zip(self.track_slots, self.letters))

    def refresh_tracks(self, trk_i, perception) -> None:
        """Objects discovered after the first frame extend the letters (A, B, ... in track order)
        and the descriptions (``perception.descriptions``)."""
        ts = [int(o) for o in np.asarray(trk_i.obj) if o >= 0]
        if ts != self.track_slots:
            self.track_slots = ts
            self.letters = perception.letters(len(ts))
            self.descriptions = perception.descriptions(trk_i, self.desc_by_slot)

    def gripper(self, held_slots) -> Optional[str]:
        """What GRIPPER NOW names from contact physics (oracle perception): the held object's letter;
        for an untracked held object (a container lifted off a tracked cube), the object of the last
        completed pick. Pixel perception reads the aperture regime instead (``boundaries.gripper_now``)."""
        if not len(held_slots):
            return None
        letter = self.letter_of_slot()
        if int(held_slots[0]) in letter:
            return letter[int(held_slots[0])]
        for c in reversed(self.completed):
            if c.step.action == "pick":
                return c.step.objs[0] if c.step.objs else None
        return None


def transcript(task, h: RunningEpisode, ep, privilege, split: str, frames=None) -> str:
    """The demonstration's transcript from its per-step observations (``h.demo_rows``; freed after).
    Objects are named by the letter of their track (oracle perception: the track of their slot;
    pixels: the track drawn nearest to them at the event's tick, ``letters_by_position``); the
    captioner is the event log at the run's error rate, or the video VLM given ``frames(h, rows)``
    (the demonstration's front frames, annotated with the tracks' letters)."""
    from envs.tasks.demo import DemoRecord, demo_events
    from ledger_jax.ledger import transcript as TS
    rows = {k: np.concatenate(v, 0) for k, v in h.demo_rows.items()}
    h.demo_rows = None
    extra = {k: rows.pop(k) for k in ("obj_xy", "trk_xy", "trk_ok", "xpos", "xquat", "rgba") if k in rows}
    T = len(rows.get("grip", []))
    rec = DemoRecord(valid=np.ones(T, bool), length=np.int32(T), front=np.zeros((0,), np.uint8),
                     wrist=np.zeros((0,), np.uint8), front_seg=np.zeros((0,), np.int32), **rows)
    events = demo_events(task, ep, rec)
    if "obj_xy" in extra:
        from ledger_jax.ledger.tracker import TrackerConfig
        ev = [{**e, "t": int(e["t"]) + 1} for e in events]
        ev = TS.letters_by_position(ev, extra["obj_xy"], extra["trk_xy"], extra["trk_ok"], h.letters,
                                    TrackerConfig().near_px)
    else:
        letter = h.letter_of_slot()
        ev = []
        for e in events:
            if e.get("obj") not in letter:
                continue
            onto = e.get("onto")
            ev.append({**e, "t": int(e["t"]) + 1, "obj": letter[e["obj"]],
                       "onto": letter.get(onto) if onto is not None else None})
    demo = TS.Demonstration(objects=dict(zip(h.letters, h.descriptions)), events=ev,
                            frames=frames(h, extra) if privilege.captioner == "vlm" else None)
    captioner = make_captioner(privilege, TS.episode_seed(task.name, split, h.seed, h.index))
    text = TS.transcribe(demo, captioner)
    h.transcript_info = {"captioner": privilege.captioner, "error_rate": privilege.transcript_error_rate,
                         "errors": len(getattr(captioner, "errors", ()) or ())}
    return text


def make_captioner(privilege, seed: int):
    """The run's captioner: the event log at ``transcript_error_rate``, or a video VLM through an
    OpenAI-compatible server (``vlm_model``, ``vlm_base_url``)."""
    from ledger_jax.ledger import transcript as TS
    if privilege.captioner == "vlm":
        return TS.VideoVLMCaptioner(TS.OpenAICompatibleVLM(model=privilege.vlm_model, base_url=privilege.vlm_base_url))
    return TS.EventLogCaptioner(error_rate=privilege.transcript_error_rate, seed=seed)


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


def assists_of(privilege, planner: str, h: RunningEpisode, end: EndState) -> List[str]:
    """The privileged parts that ran in one episode (``results.ASSISTS``): ``expert`` (the task's
    oracle expert ran a deferral), ``perception`` (simulator tracks fed a decision's MEMORY),
    ``planner`` (ground-truth subgoals)."""
    out = []
    if end.privileged_steps > 0:
        out.append("expert")
    if privilege.perception == "oracle" and any("prompt_sha" in d for d in h.decisions):
        out.append("perception")
    if planner == "oracle":
        out.append("planner")
    return out


def episode_record(task, cfg, h: RunningEpisode, end: EndState, privilege,
                   weights: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """The episode's line of ``episodes.jsonl`` (``privilege``: the run's settings, for what assisted it;
    ``weights``: the policy's ``weights()``, its ``checkpoint``: path, step, model, training config;
    None for a policy without weights)."""
    if h.end_reason is not None:
        status_name, reason = "fail", h.end_reason
    else:
        status_name = TB.STATUS_NAMES[end.status]
        reason = task.reasons[end.reason] if end.reason < len(task.reasons) else str(end.reason)
    acc = h.accounting
    assists = assists_of(privilege, cfg.planner, h, end)
    return {
        "task": task.name, "suite": task.suite, "split": cfg.split, "seed": h.seed,
        "index": h.index, "difficulty": TB.DIFFICULTIES[end.difficulty], "status": status_name,
        "reason": reason, "steps": end.steps, "demo_steps": end.demo_steps,
        "instruction": h.instruction, "planner": cfg.planner, "policy": cfg.policy, "checkpoint": weights or None,
        "decision_loop": cfg.decision_loop, "decisions": h.decisions, "planner_calls": acc.decisions,
        "llm_requests": acc.calls,
        "cache_hits": acc.cache_hits, "tokens_in": acc.tokens_in, "tokens_out": acc.tokens_out,
        "planner_latency_s": round(acc.latency_s, 4), "invalid_replies": acc.invalid,
        "privileged_steps": end.privileged_steps, "fallback_boundaries": end.fallback_boundaries,
        "dropped_steps": h.dropped_steps,
        "completed": [{"subgoal": c.step.subgoal, "obj": c.step.obj, "t": c.t} for c in h.completed],
        "wall_s": round(time.time() - h.started, 3),
        "assisted": bool(assists), "assists": assists, "perception": privilege.perception,
        "on_defer": privilege.on_defer, "transcript": h.transcript_info,
    }
