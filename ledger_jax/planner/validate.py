"""Strict reply parsing: free text, then exactly one JSON object ``{"steps": [...]}``; every step is
checked against the executor vocabulary, the gripper and the tracked ids (host code).

``validate`` either returns the steps or raises ``PlanError`` with a message meant to be sent back to
the model verbatim; it never raises anything else, whatever the reply (fuzzed in the tests).
"""
from __future__ import annotations

import json
import re
from typing import Any, List, Optional, Sequence, Tuple

from envs import vocab
from ledger_jax.planner.types import Step

MAX_STEPS = 64
MAX_SUBGOAL_CHARS = 200
MAX_REPLY_CHARS = 200_000
_STEP_KEYS = ("action", "obj", "subgoal")
# Step kinds that need an empty gripper / a held object (picks and places alternate).
_NEEDS_EMPTY = ("pick", "push")
_NEEDS_HELD = ("place", "put down", "insert")
_TRAILER = re.compile(r"^[\s`]*$")  # closing markdown fences after the object are tolerated


class PlanError(ValueError):
    """A reply that must not be executed; ``str(err)`` says why, for the re-prompt."""


def extract_json(reply: Any) -> dict:
    """The single ``{"steps": ...}`` object of a reply; free text may precede it, nothing may follow."""
    if not isinstance(reply, str):
        raise PlanError(f"the reply must be text, got {type(reply).__name__}")
    if len(reply) > MAX_REPLY_CHARS:
        raise PlanError(f"the reply is {len(reply)} characters; the limit is {MAX_REPLY_CHARS}")
    dec = json.JSONDecoder()
    found: List[Tuple[dict, int]] = []
    for m in re.finditer(r"\{", reply):
        try:
            obj, end = dec.raw_decode(reply, m.start())
        except (json.JSONDecodeError, RecursionError, ValueError):
            continue
        if isinstance(obj, dict) and "steps" in obj:
            if found and m.start() < found[-1][1]:
                continue  # nested inside the object already found
            found.append((obj, end))
    if not found:
        raise PlanError('no JSON object with a "steps" list found in the reply')
    if len(found) > 1:
        raise PlanError(f'the reply contains {len(found)} JSON objects with "steps"; give exactly one')
    obj, end = found[0]
    if not _TRAILER.match(reply[end:]):
        raise PlanError("text after the JSON object; the JSON object must end the reply")
    extra = sorted(set(obj) - {"steps"})
    if extra:
        raise PlanError(f"unexpected top-level key(s) {extra}; the object has only \"steps\"")
    return obj


def _objs(raw: Any, i: int) -> Tuple[str, ...]:
    if raw is None or raw == "":
        return ()
    if isinstance(raw, str):
        return tuple(o.strip() for o in raw.split(","))
    if isinstance(raw, list) and all(isinstance(o, str) for o in raw):
        return tuple(o.strip() for o in raw)
    raise PlanError(f"step {i}: obj must be a tracked id string (or null), got {raw!r}")


def validate(reply: Any, tracked_ids: Sequence[str], gripper: Optional[str]) -> List[Step]:
    """Parse and check a reply. ``gripper``: the id held now (None = empty). Raises PlanError."""
    obj = extract_json(reply)
    steps = obj["steps"]
    if not isinstance(steps, list):
        raise PlanError(f'"steps" must be a list, got {type(steps).__name__}')
    if len(steps) > MAX_STEPS:
        raise PlanError(f"{len(steps)} steps is more than the limit of {MAX_STEPS}")
    tracked = set(tracked_ids)
    held = gripper or None
    out: List[Step] = []
    for i, s in enumerate(steps, 1):
        if not isinstance(s, dict):
            raise PlanError(f"step {i} must be an object with keys {list(_STEP_KEYS)}, got {type(s).__name__}")
        missing = [k for k in ("action", "subgoal") if k not in s]
        extra = sorted(set(s) - set(_STEP_KEYS))
        if missing or extra:
            raise PlanError(f"step {i}: " + (f"missing key(s) {missing}" if missing else f"unexpected key(s) {extra}")
                            + f"; a step has exactly {list(_STEP_KEYS)}")
        sub, action = s["subgoal"], s["action"]
        if not isinstance(sub, str) or not isinstance(action, str):
            raise PlanError(f"step {i}: action and subgoal must be strings")
        if len(sub) > MAX_SUBGOAL_CHARS:
            raise PlanError(f"step {i}: subgoal is {len(sub)} characters, longer than any sentence of the vocabulary")
        try:
            parsed = vocab.parse(sub, filled=False)
        except vocab.VocabError as e:
            try:
                if vocab.parse(sub, filled=True).template.n_coords:
                    raise PlanError(f"step {i}: write <> for coordinates, the executor fills them: {sub!r}") from None
            except vocab.VocabError:
                pass
            raise PlanError(f"step {i}: {e}") from None
        t = parsed.template
        action = " ".join(action.strip().lower().split())
        if action != t.action:
            raise PlanError(f"step {i}: action {s['action']!r} does not match the subgoal's action {t.action!r}")
        ids = _objs(s.get("obj"), i)
        unknown = [o for o in ids if o not in tracked]
        if unknown:
            raise PlanError(f"step {i}: obj {unknown[0]!r} is not a tracked id (tracked: {sorted(tracked)})")
        if t.n_coords and len(ids) != t.n_coords:
            raise PlanError(f"step {i}: the subgoal has {t.n_coords} <> slot(s) but obj names {len(ids)} id(s)")
        if t.action in _NEEDS_EMPTY and held is not None:
            raise PlanError(f"step {i} ({t.action}) needs an empty gripper but it holds {held}; "
                            "place or put it down first")
        if t.action in _NEEDS_HELD and held is None:
            raise PlanError(f"step {i} ({t.action}) needs a held object but the gripper is empty")
        if t.action == "pick":
            held = ids[0] if ids else "?"
        elif t.action in _NEEDS_HELD:
            held = None
        out.append(Step(t.action, ",".join(ids) or None, vocab.normalise(sub), t.event))
    return out


def steps_json(steps: Sequence[Step]) -> str:
    """The canonical one-line reply for a list of steps."""
    return json.dumps({"steps": [s.to_json() for s in steps]})
