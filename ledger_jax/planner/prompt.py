"""The planner's message: the prompt text exactly as the paper's appendix lays it out, the system
message (vocabulary and reply format), and the inverse parser the rule planners read (host code).

Layout (appendix "The ledger as the planner reads it")::

    MEMORY:
    {"objects": [ ...one object per block... ],
     "near_px": 12.8,
     "demonstration": "..."}

    COMPLETED THIS EPISODE:
      1. <subgoal> (obj B), confirmed at t=257        | "  none yet"

    YOUR REMAINING PLAN FROM THE PREVIOUS DECISION:
      1. <subgoal> (obj B)                            | "  none: this is the first decision"

    GRIPPER NOW: empty                                | "GRIPPER NOW: holding B"

    Instruction: <instruction>

    Resolve the referents from the memory and output the remaining steps.
"""
from __future__ import annotations

import dataclasses
import json
import re
from typing import Any, Dict, List, Mapping, Optional, Sequence

from envs import vocab
from ledger_jax.planner.types import Completed, Step

CLOSING = "Resolve the referents from the memory and output the remaining steps."
NO_COMPLETED = "none yet"
FIRST_DECISION = "none: this is the first decision"
NOT_CARRIED = "none: re-deciding from scratch"
PLAN_FINISHED = "none: the previous plan is finished"
_OBJ_HEAD = ("id", "description", "position")
_OBJ_TAIL = ("rests", "events")


class PromptError(ValueError):
    """A prompt (or a memory dict) does not have the appendix's layout; the message names the part."""


# ----------------------------------------------------------------------------- memory JSON
def _num(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return json.dumps(v)
    if isinstance(v, int):
        return str(v)
    return f"{float(v):.1f}"


def _pos(p: Any) -> str:
    if p is None:
        return "null"
    if len(p) != 2:
        raise PromptError(f"position {p!r} must be [x, y]")
    return f"[{_num(p[0])}, {_num(p[1])}]"


def _val(v: Any) -> str:
    return json.dumps(v, ensure_ascii=False)


def _interval(t: Any) -> str:
    return f"[{int(t[0])}, {int(t[1])}]"


def format_memory(memory: Mapping[str, Any]) -> str:
    """Render the ledger's MEMORY dict in the appendix's layout (positions to 0.1 px, rests aligned)."""
    if "objects" not in memory:
        raise PromptError("memory has no 'objects' list")
    objs = list(memory["objects"])
    all_rests = [r for o in objs for r in (o.get("rests") or [])]
    width = max((len(_interval(r["t"]) + ",") for r in all_rests), default=0) + 1
    blocks = []
    for o in objs:
        for k in _OBJ_HEAD:
            if k not in o:
                raise PromptError(f"memory object {o.get('id', '?')!r} lacks field {k!r}")
        line1 = f'{{"id": {_val(o["id"])}, "description": {_val(o["description"])}, "position": {_pos(o["position"])}'
        mid = [k for k in o if k not in _OBJ_HEAD + _OBJ_TAIL]
        parts = [line1]
        if mid:
            parts.append("   " + ", ".join(f'"{k}": {_val(o[k])}' for k in mid))
        rests = o.get("rests")
        if rests is not None:
            rl = [f'{{"t": {(_interval(r["t"]) + ",").ljust(width)}"position": {_pos(r["position"])}}}' for r in rests]
            parts.append('   "rests": [' + (",\n" + " " * 13).join(rl) + "]")
        if o.get("events") is not None:
            parts.append('   "events": ' + _val(o["events"]))
        blocks.append("  " + ",\n".join(parts) + "}")
    out = '{"objects": [\n' + ",\n".join(blocks) + "]"
    for k, v in memory.items():
        if k == "objects":
            continue
        out += f',\n "{k}": ' + (_num(v) if isinstance(v, float) else _val(v))
    return out + "}"


# ----------------------------------------------------------------------------- prompt text
def _as_completed(c: Any, i: int) -> Completed:
    if isinstance(c, Completed):
        return c
    if isinstance(c, Mapping):
        try:
            step = c["step"] if "step" in c else Step(c.get("action", ""), c.get("obj"), c["subgoal"], c.get("event", ""))
            return Completed(step, int(c["t"]))
        except KeyError as e:
            raise PromptError(f"completed[{i}] lacks field {e.args[0]!r}") from None
    if isinstance(c, (tuple, list)) and len(c) == 2 and isinstance(c[0], Step):
        return Completed(c[0], int(c[1]))
    raise PromptError(f"completed[{i}] must be Completed, (Step, t) or a dict, got {type(c).__name__}")


def _step_line(i: int, s: Step) -> str:
    return f"  {i}. {s.subgoal}" + (f" (obj {s.obj})" if s.obj else "")


def build_prompt(memory: Mapping[str, Any], completed: Sequence[Any], remaining: Optional[Sequence[Step]],
                 gripper: Optional[str], instruction: str, *, first_decision: Optional[bool] = None) -> str:
    """The user message text of one decision.

    completed: steps confirmed this episode (``Completed`` or ``(Step, t)`` or dicts with subgoal/obj/t).
    remaining: the rest of the previous plan (carry mode); None when no plan is carried.
    gripper: the held id, or None / "" when empty.
    first_decision: shown as "none: this is the first decision" when no plan is carried; defaults to
    ``not completed`` (redecide mode shows "none: re-deciding from scratch" later)."""
    if not isinstance(instruction, str) or not instruction.strip():
        raise PromptError("instruction must be a non-empty string")
    done = [_as_completed(c, i) for i, c in enumerate(completed)]
    lines = ["MEMORY:", format_memory(memory), "", "COMPLETED THIS EPISODE:"]
    if done:
        lines += [_step_line(i + 1, c.step) + f", confirmed at t={c.t}" for i, c in enumerate(done)]
    else:
        lines.append("  " + NO_COMPLETED)
    lines += ["", "YOUR REMAINING PLAN FROM THE PREVIOUS DECISION:"]
    if remaining is None:
        first = (not done) if first_decision is None else first_decision
        lines.append("  " + (FIRST_DECISION if first else NOT_CARRIED))
    elif not remaining:
        lines.append("  " + PLAN_FINISHED)
    else:
        lines += [_step_line(i + 1, s) for i, s in enumerate(remaining)]
    lines += ["", f"GRIPPER NOW: {'holding ' + gripper if gripper else 'empty'}", "",
              f"Instruction: {instruction.strip()}", "", CLOSING]
    return "\n".join(lines)


def system_message() -> str:
    """The system message: role, the executor vocabulary, the reply format and the validation rules."""
    tmpl = "\n".join(f"- {t.text}   (action: {t.action})" for t in vocab.TEMPLATES)
    slots = "\n".join(f"- {{{k}}}: {', '.join(v)}" for k, v in vocab.SLOT_VALUES.items())
    return f"""You are the high-level planner of a robot arm. At every step boundary you read the robot's \
object memory (MEMORY), the steps completed so far, your remaining plan from the previous decision, the \
gripper state, the task instruction and an annotated camera frame in which each tracked object is marked \
with its id letter. You output the remaining steps for the low-level policy.

Memory: positions are image [x, y] pixels; "rests" are the stationary intervals of an object (ticks, mean \
position); two positions are the same place when closer than near_px. A covered object's position is \
where its cover is now. "events" are intervals of an object's appearance changes ("highlighted", \
"recoloured") and of its being seen moving ("moving"): a gap between two rests at the same place with no \
"moving" event in it was not seen as a move (the arm may only have hidden the object). "demonstration" is \
a transcript of the demonstration video: trust it for the order \
of events and repetition counts, but resolve every place and target by co-location of rests.

Every subgoal must be one of these sentences, with <> where the executor fills the object's live \
coordinate (never write coordinates yourself):
{tmpl}
Slot values:
{slots}

Reply: you may think in free text first, then give exactly one JSON object and nothing after it:
{{"steps": [{{"action": "<the sentence's action>", "obj": "<tracked id whose position fills <>; two ids \
as \\"C,D\\" for two slots; null when the sentence has no <>>", "subgoal": "<sentence>"}}]}}
Rules: the action must be the sentence's action; picks and places alternate so the gripper never holds two \
objects (take GRIPPER NOW into account); obj must be a tracked id. Output only the steps still to do. An \
empty list {{"steps": []}} hands control to the policy's own memory: use it when the instruction asks to \
reproduce a motion, a pattern, a route, a manner or a timing, or when nothing is left to do."""


def reprompt_message(error: str) -> str:
    return (f"Your reply was rejected: {error}\nReply again with exactly one JSON object "
            '{"steps": [...]} following the rules.')


# ----------------------------------------------------------------------------- parsing a prompt back
@dataclasses.dataclass
class PromptView:
    """What a prompt says, parsed back from its text (all a rule planner may read)."""
    memory: Dict[str, Any]
    completed: List[Completed]
    remaining: Optional[List[Step]]
    gripper: Optional[str]
    instruction: str


_SECTIONS = ("MEMORY:", "COMPLETED THIS EPISODE:", "YOUR REMAINING PLAN FROM THE PREVIOUS DECISION:",
             "GRIPPER NOW:", "Instruction:")
_STEP_RE = re.compile(r"^\s*\d+\.\s+(?P<sub>.*?)(?:\s+\(obj (?P<obj>[^)]*)\))?(?:,\s*confirmed at t=(?P<t>-?\d+))?\s*$")


def _parse_steps(block: str, what: str) -> List[tuple]:
    out = []
    for ln in block.strip().splitlines():
        m = _STEP_RE.match(ln)
        if not m:
            raise PromptError(f"{what}: cannot read line {ln.strip()!r}")
        sub = m.group("sub")
        try:
            t = vocab.parse(sub).template
            step = Step(t.action, m.group("obj"), sub, t.event)
        except vocab.VocabError:
            step = Step("", m.group("obj"), sub, "")
        out.append((step, m.group("t")))
    return out


def parse_prompt(text: str) -> PromptView:
    """Inverse of ``build_prompt``. Raises PromptError naming the section that does not parse."""
    pos = []
    for name in _SECTIONS:
        i = text.find(name, pos[-1] if pos else 0)
        if i < 0:
            raise PromptError(f"prompt has no {name!r} section")
        pos.append(i)
    chunk = [text[pos[k] + len(_SECTIONS[k]):(pos[k + 1] if k + 1 < len(pos) else len(text))] for k in range(len(pos))]
    try:
        memory = json.loads(chunk[0].strip(), strict=False)
    except json.JSONDecodeError as e:
        raise PromptError(f"MEMORY is not JSON: {e}") from None
    if not isinstance(memory, dict) or not isinstance(memory.get("objects"), list):
        raise PromptError("MEMORY must be a JSON object with an 'objects' list")
    comp_txt = chunk[1].strip()
    completed = [] if comp_txt.startswith("none") else [
        Completed(s, int(t) if t is not None else -1) for s, t in _parse_steps(comp_txt, "COMPLETED THIS EPISODE")]
    rem_txt = chunk[2].strip()
    if rem_txt == PLAN_FINISHED:
        remaining: Optional[List[Step]] = []
    elif rem_txt.startswith("none"):
        remaining = None
    else:
        remaining = [s for s, _ in _parse_steps(rem_txt, "REMAINING PLAN")]
    g = chunk[3].strip()
    if g == "empty":
        gripper = None
    elif g.startswith("holding"):
        gripper = g[len("holding"):].strip() or "?"
    else:
        raise PromptError(f"GRIPPER NOW must be 'empty' or 'holding X', got {g!r}")
    instr = chunk[4].strip()
    if instr.endswith(CLOSING):
        instr = instr[: -len(CLOSING)].strip()
    return PromptView(memory, completed, remaining, gripper, instr)


def tracker_view(memory: Mapping[str, Any]) -> Dict[str, Any]:
    """The paper's Tracker ablation: current positions only (no rests, covers, events or transcript)."""
    keep = ("id", "description", "position", "visible")
    return {"objects": [{k: o[k] for k in keep if k in o} for o in memory["objects"]],
            **({"near_px": memory["near_px"]} if "near_px" in memory else {})}
