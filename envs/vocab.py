"""The low-level policy's subgoal vocabulary (RoboMME's sentence templates).

Shared by the planners (strict reply validation), the harness (filling ``<>``
slots with live ``<y, x>`` pixels) and the scripted executor (turning a sentence
into a structured, jittable subgoal). Source: docs/ROBOMME_TASKS.md.

Conventions
- Sentences are lower case. A coordinate slot is written ``<>`` by a planner
  and ``<y, x>`` (row, column in the 256x256 front image) once filled.
- Every template has an ``action`` (the executor's step kind) and the
  proprioceptive ``event`` that terminates the step (see ledger boundaries).

Extension (documented): docs/ROBOMME_TASKS.md lists ``put down the container`` only; the
cube tasks that put a cube down between picks (PickHighlight, VideoRepick,
SwingXtimes) use ``put down the cube``, added here with the same semantics.
The single-button press that is not "to stop" (ButtonUnmask, PickHighlight) uses
``press the button at <>`` (appended last, so earlier template ids are unchanged).
"""
from __future__ import annotations

import dataclasses
import re
from typing import Dict, List, Optional, Sequence, Tuple

COLORS = ("red", "green", "blue", "yellow", "purple", "orange", "pink", "cyan", "white", "grey", "brown")
ORDINALS = ("first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth", "ninth", "tenth",
            "eleventh", "twelfth")
DIRECTIONS = ("forward", "backward", "left", "right", "forward-left", "forward-right", "backward-left",
              "backward-right")

# Step kinds the executor knows (the ``action`` field of a planner step).
ACTIONS = ("pick", "place", "put down", "press", "move", "hook", "push", "insert", "route", "remain")
# Proprioceptive events that end a step (ledger_jax.ledger.boundaries detects them).
EVENTS = ("grasp", "release", "press", "arrive", "none")

SLOT_VALUES: Dict[str, Tuple[str, ...]] = {
    "color": COLORS,
    "idx": ORDINALS,
    "nth": ORDINALS,
    "end": ("near", "far"),
    "which": ("first", "second"),
    "side": ("left", "right"),
    "direction": DIRECTIONS,
    "winding": ("clockwise", "counterclockwise"),
}


@dataclasses.dataclass(frozen=True)
class Template:
    """One sentence template. ``text`` uses {slot} names and ``<>`` for coordinates."""
    tid: int
    text: str
    action: str
    event: str

    @property
    def n_coords(self) -> int:
        return self.text.count("<>")

    @property
    def slots(self) -> Tuple[str, ...]:
        return tuple(re.findall(r"\{(\w+)\}", self.text))


_T = [
    ("pick up the {idx} {color} cube at <>", "pick", "grasp"),
    ("pick up the {color} cube at <> for the {nth} time", "pick", "grasp"),
    ("pick up the container at <> that hides the {color} cube", "pick", "grasp"),
    ("pick up the {idx} highlighted cube at <>, which is {color}", "pick", "grasp"),
    ("pick up the correct cube at <> for the {nth} time", "pick", "grasp"),
    ("pick up the peg by grasping the {end} end at <>", "pick", "grasp"),
    ("put it into the bin at <>", "place", "release"),
    ("place the {color} cube onto the target at <>", "place", "release"),
    ("place the cube onto the correct target at <>", "place", "release"),
    ("press the button at <> to stop", "press", "press"),
    ("press the {which} button at <>", "press", "press"),
    ("put down the container", "put down", "release"),
    ("put down the cube", "put down", "release"),
    ("remain static", "remain", "none"),
    ("move to the top of the {side}-side target at <> for the {nth} time", "move", "arrive"),
    ("hook the cube at <> to the target at <> with the peg", "hook", "arrive"),
    ("close the gripper and push the cube at <> to the target at <>", "push", "arrive"),
    ("insert the peg from the {side} side at <>", "insert", "release"),
    ("move {direction}", "move", "arrive"),
    ("move to the nearest {side} target by circling around the stick {winding}", "route", "arrive"),
    ("press the button at <>", "press", "press"),
]
TEMPLATES: Tuple[Template, ...] = tuple(Template(i, t, a, e) for i, (t, a, e) in enumerate(_T))
TEMPLATE_BY_TEXT = {t.text: t for t in TEMPLATES}

_COORD_FILLED = r"<\s*(-?\d+(?:\.\d+)?)\s*,\s*(-?\d+(?:\.\d+)?)\s*>"
_COORD_EMPTY = r"<\s*>"


def _compile(t: Template, filled: bool) -> re.Pattern:
    pat = re.escape(t.text)
    for slot in t.slots:
        alts = "|".join(re.escape(v) for v in sorted(SLOT_VALUES[slot], key=len, reverse=True))
        pat = pat.replace(re.escape("{" + slot + "}"), f"(?P<{slot}>{alts})", 1)
    coord = _COORD_FILLED if filled else _COORD_EMPTY
    pat = pat.replace(re.escape("<>"), coord)
    return re.compile("^" + pat + "$")


_PATTERNS = [(t, _compile(t, False), _compile(t, True)) for t in TEMPLATES]


@dataclasses.dataclass(frozen=True)
class ParsedSubgoal:
    """A sentence matched against the vocabulary.

    ``coords`` holds the ``(y, x)`` pixels of a filled sentence (empty when the
    sentence uses ``<>`` slots)."""
    template: Template
    slots: Dict[str, str]
    coords: Tuple[Tuple[float, float], ...]
    filled: bool


class VocabError(ValueError):
    """A sentence is not in the policy's vocabulary."""


def normalise(sentence: str) -> str:
    return " ".join(sentence.strip().lower().split()).rstrip(".")


def parse(sentence: str, *, filled: Optional[bool] = None) -> ParsedSubgoal:
    """Match ``sentence`` against every template.

    filled: None accepts ``<>`` and ``<y, x>`` forms; True/False require one.
    Raises VocabError naming the closest template when nothing matches."""
    s = normalise(sentence)
    for t, empty_re, filled_re in _PATTERNS:
        for is_filled, rx in ((False, empty_re), (True, filled_re)):
            if filled is not None and filled != is_filled and t.n_coords:
                continue
            m = rx.match(s)
            if m:
                slots = {k: m.group(k) for k in t.slots}
                coords: List[Tuple[float, float]] = []
                if is_filled and t.n_coords:
                    nums = [float(v) for v in re.findall(_COORD_FILLED, s) for v in v]
                    coords = [(nums[2 * i], nums[2 * i + 1]) for i in range(len(nums) // 2)]
                return ParsedSubgoal(t, slots, tuple(coords), is_filled or t.n_coords == 0)
    raise VocabError(f"subgoal {sentence!r} matches no template of the vocabulary; closest: "
                     f"{closest_template(s).text!r}")


def closest_template(sentence: str) -> Template:
    import difflib
    s = re.sub(_COORD_FILLED, "<>", normalise(sentence))
    return max(TEMPLATES, key=lambda t: difflib.SequenceMatcher(None, s, t.text).ratio())


def format_subgoal(template: Template | str | int, coords: Sequence[Tuple[float, float]] = (), **slots: str) -> str:
    """Render a template; ``coords`` (y, x) pairs fill the ``<>`` slots (left empty when omitted)."""
    t = _lookup(template)
    text = t.text
    for k in t.slots:
        v = slots[k]
        if v not in SLOT_VALUES[k]:
            raise VocabError(f"slot {k!r}={v!r} is not one of {SLOT_VALUES[k]}")
        text = text.replace("{" + k + "}", v, 1)
    for (y, x) in coords:
        text = text.replace("<>", f"<{int(round(y))}, {int(round(x))}>", 1)
    return text


def fill_coords(sentence: str, coords: Sequence[Tuple[float, float]]) -> str:
    """Fill the ``<>`` slots of a planner sentence with (y, x) pixels, in order."""
    out = sentence
    for (y, x) in coords:
        out = re.sub(_COORD_EMPTY, f"<{int(round(y))}, {int(round(x))}>", out, count=1)
    return out


def _lookup(template: Template | str | int) -> Template:
    if isinstance(template, Template):
        return template
    if isinstance(template, int):
        return TEMPLATES[template]
    return TEMPLATE_BY_TEXT[template]


def ordinal(n: int) -> str:
    """1 -> 'first'."""
    return ORDINALS[n - 1]
