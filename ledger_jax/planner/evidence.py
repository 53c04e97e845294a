"""What the rule planners read out of a parsed prompt: objects, co-location, placements, the
transcript's event order and press timing (host code, plain Python over the MEMORY dict).

Spatial facts come only from co-location (|p - q| < near_px) of stationary intervals ("rests");
the transcript is read for event order and counts, never for where things went.
"""
from __future__ import annotations

import dataclasses
import math
import re
from typing import Any, Dict, List, Optional, Sequence, Tuple

from envs import vocab

KINDS = ("container", "button", "bin", "target", "peg", "box", "stick", "cube")
DEFAULT_NEAR_PX = 12.8


@dataclasses.dataclass(frozen=True)
class Rest:
    start: int
    end: int
    pos: Tuple[float, float]


@dataclasses.dataclass(frozen=True)
class Obj:
    id: str
    kind: str
    color: Optional[str]
    pos: Optional[Tuple[float, float]]
    covered_since: Optional[int]
    rests: Tuple[Rest, ...]
    events: Tuple[Tuple[int, int, str], ...]  # (start, end, kind)
    description: str


def _word_in(word: str, text: str) -> bool:
    return re.search(rf"\b{re.escape(word)}s?\b", text) is not None


def parse_object(o: Dict[str, Any]) -> Obj:
    desc = str(o.get("description", "")).lower()
    head = desc.split("(")[0]
    kind = next((k for k in KINDS if _word_in(k, head)), None) or next((k for k in KINDS if _word_in(k, desc)), "object")
    color = next((c for c in vocab.COLORS if _word_in(c, head)), None) or \
        next((c for c in vocab.COLORS if _word_in(c, desc)), None)
    p = o.get("position")
    rests = []
    for r in o.get("rests") or []:
        try:
            rests.append(Rest(int(r["t"][0]), int(r["t"][1]), (float(r["position"][0]), float(r["position"][1]))))
        except (KeyError, TypeError, IndexError, ValueError):
            continue
    events = []
    for e in o.get("events") or []:
        try:
            t = e.get("t", [None, None])
            t = t if isinstance(t, (list, tuple)) else [t, t]
            events.append((int(t[0]), int(t[-1]) if t[-1] is not None else int(t[0]), str(e.get("kind", "")).lower()))
        except (TypeError, ValueError, AttributeError):
            continue
    cov = o.get("covered_since")
    return Obj(str(o["id"]), kind, color, (float(p[0]), float(p[1])) if p is not None else None,
               int(cov) if isinstance(cov, (int, float)) and not isinstance(cov, bool) else None,
               tuple(sorted(rests, key=lambda r: r.start)), tuple(sorted(events)), desc)


def colocated(p: Optional[Sequence[float]], q: Optional[Sequence[float]], near_px: float) -> bool:
    if p is None or q is None:
        return False
    return math.hypot(p[0] - q[0], p[1] - q[1]) < near_px


def position_during(o: Obj, start: int, end: int) -> Optional[Tuple[float, float]]:
    """Where ``o`` stood during [start, end]: its rest overlapping that window most, else its current position."""
    best, overlap = None, 0
    for r in o.rests:
        ov = min(r.end, end) - max(r.start, start) + 1
        if ov > overlap:
            best, overlap = r.pos, ov
    return best if best is not None else o.pos


@dataclasses.dataclass(frozen=True)
class Placement:
    start: int
    end: int
    target: str


def placements(cube: Obj, targets: Sequence[Obj], near_px: float, before: Optional[int] = None) -> List[Placement]:
    """The cube's rests that follow a move (every rest but the first) and are co-located with a target
    standing there at the same time, in time order; consecutive rests on one target count once."""
    out: List[Placement] = []
    for r in cube.rests[1:]:
        if before is not None and r.start >= before:
            break
        hit = [t for t in targets if colocated(r.pos, position_during(t, r.start, r.end), near_px)]
        if not hit:
            continue
        tid = min(hit, key=lambda t: math.dist(r.pos, position_during(t, r.start, r.end))).id
        if out and out[-1].target == tid:
            out[-1] = Placement(out[-1].start, r.end, tid)
        else:
            out.append(Placement(r.start, r.end, tid))
    return out


def first_move(o: Obj, near_px: float = DEFAULT_NEAR_PX, min_gap: int = 8, motion_known: bool = False) -> Optional[int]:
    """Tick at which the object was first handled: the end of the first rest after which it rests
    elsewhere, or is away for at least ``min_gap`` ticks and back at the same place (picked up and
    put down where it was; a short occlusion blip by the passing arm is not a move). With
    ``motion_known`` (the memory records "moving" events, see :func:`records_motion`) either change
    counts only if the object was seen moving in it: a rest broken because the passing arm hid the
    object for a while, with the object back exactly where it was, is not a pick, and neither is a
    track that jumps to another identical object's place without being seen on the way (a lost
    track re-acquired on the wrong cube). None when it never moved."""
    for a, b in zip(o.rests, o.rests[1:]):
        if colocated(a.pos, b.pos, near_px) and b.start - a.end < min_gap:
            continue
        if not motion_known or seen_moving(o, a.end, b.start):
            return a.end
    return None


def first_gap(o: Obj, near_px: float = DEFAULT_NEAR_PX, min_gap: int = 8) -> Optional[int]:
    """End of the first rest the object could have been handled after, whether or not it was seen
    moving: it rests elsewhere next, or is away for at least ``min_gap`` ticks and back at the same
    place (a pick hidden from the camera, the arm hiding it, or a track re-acquired elsewhere).
    None when there is none: :func:`first_move` without motion records."""
    return first_move(o, near_px, min_gap, motion_known=False)


def seen_moving(o: Obj, start: int, end: int) -> bool:
    """``o`` has a "moving" event overlapping the ticks [start, end]."""
    return any(k == "moving" and s <= end and e >= start for s, e, k in o.events)


def records_motion(objs: Sequence[Obj]) -> bool:
    """The memory's tracker records "moving" events (some object has one): gaps in the rests can
    then be told apart from occlusions."""
    return any(k == "moving" for o in objs for _, _, k in o.events)


def now_tick(objs: Sequence[Obj]) -> Optional[int]:
    """The memory's own clock: the latest rest end (a still object's open rest runs to the current
    frame). Completion ticks are not used: a prompt may pair an older memory with later steps."""
    ends = [r.end for o in objs for r in o.rests]
    return max(ends) if ends else None


def in_motion(o: Obj, now: Optional[int], slack: int = 3) -> bool:
    """``o`` moved within the last ``slack`` ticks: its latest rest ended before now (or it has no
    rest at all). A track that follows a cover through a swap is in motion for the swap's length."""
    if now is None:
        return False
    return not o.rests or o.rests[-1].end < now - slack


# ----------------------------------------------------------------------------- transcript
_PRESS_SPLIT = re.compile(r"press timing,? answered separately:?", re.I)
_VERBS = (
    ("swap", re.compile(r"\b(exchange places|exchange|exchanges|swap|swaps|swapped|trade places)\b", re.I)),
    ("press", re.compile(r"\b(press|presses|pressed|pressing)\b", re.I)),
    ("pick", re.compile(r"\b(pick|picks|picked|lift|lifts|lifted|grasp|grasps|grasped|grab|grabs|raise|raises)\b", re.I)),
    ("place", re.compile(r"\b(place|places|placed|put|puts|set|sets|drop|drops|dropped|lower|lowers|stack|stacks|"
                         r"release|releases|deposit|deposits)\b", re.I)),
)
_NO_PRESS = re.compile(r"\bno (?:press|pressing|button)|\bnot? (?:pressed|press)\b|none of the objects (?:are|is) pressed",
                       re.I)
_TICK = re.compile(r"(?:\bt\s*=\s*|\bticks?\s+|\bframes?\s+|\bsteps?\s+|\btime\s+)(\d+)", re.I)


@dataclasses.dataclass(frozen=True)
class Event:
    kind: str            # pick | place | press | swap
    letters: Tuple[str, ...]
    text: str


@dataclasses.dataclass(frozen=True)
class Transcript:
    events: Tuple[Event, ...]
    press_paragraph: str

    @property
    def empty(self) -> bool:
        return not self.events and not self.press_paragraph

    def press_tick(self) -> Optional[int]:
        """A tick for the press when the press-timing paragraph states one."""
        if not self.press_paragraph or _NO_PRESS.search(self.press_paragraph):
            return None
        m = _TICK.search(self.press_paragraph)
        return int(m.group(1)) if m else None

    def has_press(self) -> bool:
        if self.press_paragraph and _NO_PRESS.search(self.press_paragraph):
            return False
        return any(e.kind == "press" for e in self.events) or self.press_tick() is not None


def parse_transcript(text: Optional[str]) -> Transcript:
    """Ordered pick / place / press events with the letters each clause names."""
    if not text:
        return Transcript((), "")
    parts = _PRESS_SPLIT.split(text, maxsplit=1)
    narrative, press_par = parts[0], (parts[1].strip() if len(parts) > 1 else "")
    events: List[Event] = []
    for sentence in re.split(r"(?<=[.;!?])\s+|\n+", narrative):
        for clause in re.split(r",?\s+(?:and\s+)?then\s+|,\s+and\s+|\s+and\s+(?=[a-z]+s\b)|,\s+(?=[a-z]+s\b)", sentence):
            hits = sorted((m.start(), kind) for kind, rx in _VERBS for m in [rx.search(clause)] if m)
            if not hits:
                continue
            letters = tuple(ch for grp in re.findall(r"\(([^)]*)\)", clause) for ch in re.findall(r"\b([A-Z])\b", grp))
            events.append(Event(hits[0][1], letters, clause.strip()))
    return Transcript(tuple(events), press_par)
