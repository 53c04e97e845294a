"""The rule-based planner behind the ``ledger`` and ``tracker-only`` backends (host code).

It reads only the prompt text an LLM would get (``parse_prompt``): the MEMORY JSON, the completed
steps, the carried plan, the gripper line and the instruction. No task name, simulator or ground
truth. The rules are the paper's:

- a covered object's target is its current ``position`` (the track follows its cover);
- "the target right before/after the press", "the n-th target it was placed on", "the same block":
  placements are the cube's rests co-located with a target standing there at that time; event
  order (the press) comes from the transcript, places from co-location; when the transcript names a
  different object than the rests, the rests win;
- counts ("three times", "one red cube") are counted from confirmed completions;
- it defers (empty plan) when the instruction asks to reproduce a motion, a pattern, a route, a
  manner or a timing, and when nothing is left to do.

``history=False`` is the paper's tracker-only row: on Permanence and Reference it chooses among the
current tracks (positions only: no rests, covers, events or transcript); on Counting and Imitation it
gives no subgoals (the counting families defer too, ``TRACKER_DEFER_RULES``).

Instruction families follow the paper's instruction table (colours, counts, ordinals vary).
"""
from __future__ import annotations

import dataclasses
import re
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from envs import vocab
from ledger_jax.planner import evidence as ev
from ledger_jax.planner.prompt import PromptView, parse_prompt, tracker_view
from ledger_jax.planner.types import Completed, Step
from ledger_jax.planner.validate import steps_json

_NUMBERS = {"one": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7, "eight": 8, "nine": 9,
            "ten": 10, "once": 1, "twice": 2, "thrice": 3, "a": 1, "an": 1}
_NUMBERS.update({o: i + 1 for i, o in enumerate(vocab.ORDINALS)})

# (pattern, what the instruction asks for) -> defer to the policy's own memory.
DEFER_RULES: Tuple[Tuple[re.Pattern, str], ...] = tuple((re.compile(p, re.I), why) for p, why in (
    (r"same manner|in the same way", "a manner to reproduce"),
    (r"same pattern|retrace", "a pattern to retrace"),
    (r"same path|same route|navigate around", "a route to follow"),
    (r"back-and-forth|swing", "a motion to repeat"),
    (r"just as it|reaches the target for the|at the right (?:time|moment)", "a timing"),
    (r"same end|same side of the box|insert it", "a grasp and insertion to reproduce"),
))


# The tracker-only row (the paper's "Tracker"): on Counting and Imitation the policy acts from its own
# memory with no subgoal. Imitation (and SwingXtimes, StopCube) defer under DEFER_RULES already; these
# are the counting families the ledger plans from its completed steps.
TRACKER_DEFER_RULES: Tuple[Tuple[re.Pattern, str], ...] = tuple((re.compile(p, re.I), why) for p, why in (
    (r"into the bin", "a count to keep"),
    (r"repeating this action|place it on the target", "a count to keep"),
))


def _num(word: str) -> Optional[int]:
    word = word.lower()
    return int(word) if word.isdigit() else _NUMBERS.get(word)


def _step(text: str, obj: Optional[str], **slots: str) -> Step:
    t = vocab.TEMPLATE_BY_TEXT[text]
    return Step(t.action, obj, vocab.format_subgoal(t, **slots), t.event)


@dataclasses.dataclass
class Scene:
    """The parsed prompt plus derived lookups; ``history`` is False for the tracker-only view."""
    view: PromptView
    objs: List[ev.Obj]
    near_px: float
    transcript: ev.Transcript
    history: bool
    notes: List[str] = dataclasses.field(default_factory=list)

    def of_kind(self, kind: str, color: Optional[str] = None) -> List[ev.Obj]:
        return [o for o in self.objs if o.kind == kind and (color is None or o.color == color)]

    def by_id(self, oid: Optional[str]) -> Optional[ev.Obj]:
        return next((o for o in self.objs if o.id == oid), None)

    @property
    def done(self) -> List[Completed]:
        return self.view.completed

    def done_of(self, action: str, obj: Optional[str] = None) -> List[Completed]:
        return [c for c in self.done if c.step.action == action and (obj is None or obj in c.step.objs)]

    def exec_start(self) -> Optional[int]:
        """First confirmed tick of this episode's execution (rests after it are our own doing)."""
        ts = [c.t for c in self.done if c.t >= 0]
        return min(ts) if ts else None

    def carried_objs(self, action: str) -> List[str]:
        return [o for s in (self.view.remaining or []) if s.action == action for o in s.objs]

    def note(self, msg: str) -> None:
        self.notes.append(msg)


def _order(cands: Sequence[ev.Obj], prefer: Sequence[str]) -> List[ev.Obj]:
    """Candidates in the carried plan's order first (a stable choice across decisions), then by id."""
    rank = {o: i for i, o in enumerate(prefer)}
    return sorted(cands, key=lambda o: (rank.get(o.id, len(rank)), o.id))


def _press(button: str, k: int, n_buttons: int) -> Step:
    """A press that does not end the task: ``press the button at <>`` for a lone button when the
    vocabulary has it (the tasks' extension), else ``press the {first|second} button at <>``."""
    if n_buttons == 1 and "press the button at <>" in vocab.TEMPLATE_BY_TEXT:
        return _step("press the button at <>", button)
    return _step("press the {which} button at <>", button, which=("first", "second")[min(k, 1)])


def _button(sc: Scene) -> Optional[ev.Obj]:
    b = sc.of_kind("button")
    if not b:
        sc.note("no button is tracked")
    return b[0] if b else None


# ----------------------------------------------------------------------------- families
MAX_REVEAL_WAITS = 4
MAX_MOTION_WAITS = 10   # remain steps (about 30 ticks each) while covers move: 3 swaps of 50 ticks fit


def _waits_since_last_press(sc: Scene) -> int:
    """Remain steps confirmed after the last confirmed press (all of them when nothing was pressed):
    each phase of an episode (before the next press, after the last one) has its own wait budget."""
    t_press = max((c.t for c in sc.done_of("press")), default=None)
    return len([c for c in sc.done_of("remain") if t_press is None or c.t > t_press])


def plan_unmask(sc: Scene, instr: str) -> List[Step]:
    colors = re.findall(r"container hiding the (\w+) cube", instr)
    n_press = 2 if re.search(r"both buttons|two buttons", instr) else (1 if re.search(r"press the button", instr) else 0)
    steps: List[Step] = []
    held = sc.view.gripper
    buttons = sc.of_kind("button")
    pressed = {o for c in sc.done_of("press") for o in c.step.objs}
    n_done = len(sc.done_of("press"))
    for b in buttons:
        if n_done >= n_press:
            break
        if b.id in pressed:
            continue
        steps.append(_press(b.id, n_done, n_press))
        n_done += 1
    if n_done < n_press:
        sc.note(f"the instruction needs {n_press} button press(es) but only {len(buttons)} button(s) are tracked")
        return []
    waited = _waits_since_last_press(sc)
    if steps and pressed and sc.history and waited < MAX_REVEAL_WAITS:
        # A press is done and another is due, but cubes are in view with no container over them: the
        # press's reveal has the containers up. The arm's way to the next button crosses the table
        # through them (it knocked them off their cubes), and from the camera a raised container can
        # stand in front of the button, so the press is grounded on the container. Wait until they
        # are down again (bounded), as for a pick.
        open_cubes = [o for o in sc.of_kind("cube") if o.covered_since is None and o.id != held]
        if open_cubes:
            sc.note(", ".join(f"{o.id} ({o.color} cube)" for o in open_cubes) + " in view with no container over "
                    f"it: the containers are up after the press; waiting before the next press "
                    f"({waited + 1} of {MAX_REVEAL_WAITS})")
            return [_step("remain static", None)]
    if not steps and colors:
        now = ev.now_tick(sc.objs)
        moving = [o for o in sc.of_kind("cube") if o.id != held and ev.in_motion(o, now)]
        if moving and waited < MAX_MOTION_WAITS:
            # Covers are still moving (a swap in progress): their cubes' positions are not final,
            # and a container grasped mid-swap is the wrong one or a collision. Wait and re-decide.
            sc.note(", ".join(f"{o.id} ({o.color} cube) moved since t={o.rests[-1].end if o.rests else '?'}"
                              for o in moving) + f" (now t={now}): waiting until the scene is still "
                    f"({waited + 1} of {MAX_MOTION_WAITS})")
            return [_step("remain static", None)]
    for c in colors:
        cubes = sc.of_kind("cube", c)
        if not cubes:
            if not steps and n_press and waited < MAX_REVEAL_WAITS:
                # Pressed, and the reveal has not shown the cube yet: wait and re-decide (bounded).
                sc.note(f"the {c} cube is not tracked yet; waiting for the reveal ({waited + 1} of {MAX_REVEAL_WAITS})")
                return [_step("remain static", None)]
            sc.note(f"the {c} cube is not tracked yet; planning up to it")
            break
        cube = cubes[0]
        if sc.done_of("pick", cube.id):
            continue
        if sc.history and not steps and cube.covered_since is None and cube.id != held and waited < MAX_MOTION_WAITS:
            # The cube is in view: no container hides it now (a reveal still has the containers
            # up). Grasping then reaches into the moving covers; wait until one comes down over it.
            sc.note(f"{cube.id} ({c} cube) is in view, no container over it yet: waiting "
                    f"({waited + 1} of {MAX_MOTION_WAITS})")
            return [_step("remain static", None)]
        sc.note(f"{cube.id} ({c} cube): its position is where its cover sits now"
                + (f", covered since t={cube.covered_since}" if cube.covered_since is not None else ""))
        if held:
            steps.append(_step("put down the container", held))
        steps.append(_step("pick up the container at <> that hides the {color} cube", cube.id, color=c))
        held = cube.id
    return steps


BIN_FAR = 2.0   # x near_px: a cube this far from the bin's centre is out of it (the hole's corners lie within ~1.6)


def plan_bin_fill(sc: Scene, instr: str) -> List[Step]:
    """Counts from confirmed completions: a cube is in the bin once a put confirmed after its pick,
    unless the ledger now shows it clearly away from the bin (it fell out or was dropped on the
    way). A cube picked but never confirmed in the bin (its put did not complete) is picked again."""
    seg = instr.split("into the bin")[0]
    goals = [(_num(n), c) for n, c in re.findall(r"\b(\w+)\s+(\w+)\s+cubes?\b", seg) if _num(n) and c in vocab.COLORS]
    bins = sc.of_kind("bin")
    button = _button(sc)
    if not goals or not bins or button is None:
        sc.note("cannot read the counts, or no bin is tracked")
        return []
    the_bin = bins[0]
    in_bin: List[str] = []
    last_pick: Optional[str] = None
    for c in sc.done:
        if c.step.action == "pick":
            last_pick = c.step.objs[0] if c.step.objs else None
        elif c.step.action == "place" and last_pick is not None:
            cube = sc.by_id(last_pick)
            if cube is not None and cube.pos is not None and not ev.colocated(cube.pos, the_bin.pos, BIN_FAR * sc.near_px):
                sc.note(f"{cube.id}: its put was confirmed at t={c.t} but it lies away from the bin now; not counted")
            elif last_pick not in in_bin:
                in_bin.append(last_pick)
            last_pick = None
    done_c: Dict[str, int] = {}
    for oid in in_bin:
        col = (sc.by_id(oid) or ev.Obj("", "", None, None, None, (), (), "")).color
        done_c[col] = done_c.get(col, 0) + 1
    steps: List[Step] = []
    if sc.view.gripper:
        steps.append(_step("put it into the bin at <>", the_bin.id))
        col = (sc.by_id(sc.view.gripper) or ev.Obj("", "", None, None, None, (), (), "")).color
        done_c[col] = done_c.get(col, 0) + 1
    if sc.done_of("press"):
        return []
    prefer = sc.carried_objs("pick")
    for n, col in goals:
        have = done_c.get(col, 0)
        cands = [o for o in sc.of_kind("cube", col)
                 if o.id not in in_bin and o.id != sc.view.gripper and not ev.colocated(o.pos, the_bin.pos, sc.near_px)]
        for k, cube in enumerate(_order(cands, prefer)[: max(n - have, 0)]):
            steps.append(_step("pick up the {idx} {color} cube at <>", cube.id, idx=vocab.ordinal(have + k + 1), color=col))
            steps.append(_step("put it into the bin at <>", the_bin.id))
        if len(cands) < n - have:
            sc.note(f"only {len(cands)} {col} cube(s) left outside the bin for {n - have} more")
        sc.note(f"{col}: {have} of {n} in the bin (confirmed" + (", the held one included)" if sc.view.gripper else ")"))
    steps.append(_step("press the button at <> to stop", button.id))
    return steps


def plan_pick_xtimes(sc: Scene, instr: str) -> List[Step]:
    m = re.search(r"pick up the (\w+) cube", instr)
    n = re.search(r"repeating this action (\w+)(?: times?)?", instr)
    color = m.group(1) if m else None
    reps = _num(n.group(1)) if n else 1
    cubes = sc.of_kind("cube", color)
    targets = sc.of_kind("target")
    button = _button(sc)
    if color not in vocab.COLORS or not cubes or not targets or button is None or not reps:
        sc.note("the cube, the target or the button is not tracked")
        return []
    if sc.done_of("press"):
        return []
    cube, target = cubes[0], targets[0]
    k = len(sc.done_of("pick", cube.id))
    sc.note(f"{cube.id} ({color} cube) picked {k} of {reps} times (confirmed)")
    steps: List[Step] = []
    if sc.view.gripper:
        steps.append(_step("place the {color} cube onto the target at <>", target.id, color=color))
    for i in range(k + 1, reps + 1):
        steps.append(_step("pick up the {color} cube at <> for the {nth} time", cube.id, color=color, nth=vocab.ordinal(i)))
        steps.append(_step("place the {color} cube onto the target at <>", target.id, color=color))
    steps.append(_step("press the button at <> to stop", button.id))
    return steps


MAX_HIGHLIGHT_WAITS = 4


def plan_pick_highlight(sc: Scene, instr: str) -> List[Step]:
    button = _button(sc)
    if button is None:
        return []
    steps: List[Step] = []
    if not sc.done_of("press"):
        steps.append(_press(button.id, 0, 1))
    lit = sorted((o for o in sc.of_kind("cube") if any("highlight" in e[2] for e in o.events)),
                 key=lambda o: (min(e[0] for e in o.events if "highlight" in e[2]), o.id))
    if not lit:
        # The highlights come a little after the press: wait (and re-decide) a bounded number of
        # times before deferring to the policy's own memory.
        waited = len(sc.done_of("remain"))
        if not steps and sc.history and waited < MAX_HIGHLIGHT_WAITS:
            sc.note(f"no highlighted cube recorded yet; waiting ({waited + 1} of {MAX_HIGHLIGHT_WAITS})")
            return [_step("remain static", None)]
        sc.note("no highlighted cube recorded yet" + ("" if steps else "; deferring"))
        return steps
    picked = [o for c in sc.done_of("pick") for o in c.step.objs]
    todo = [o for o in lit if o.id not in picked and o.id != sc.view.gripper]
    sc.note("highlighted: " + ", ".join(f"{o.id} ({o.color} cube)" for o in lit))
    held = sc.view.gripper
    n = len([o for o in lit if o.id in picked])
    for o in todo:
        if held:
            steps.append(_step("put down the cube", held))
        n += 1
        if o.color:
            steps.append(_step("pick up the {idx} highlighted cube at <>, which is {color}", o.id,
                               idx=vocab.ordinal(n), color=o.color))
        else:
            steps.append(_step("pick up the correct cube at <> for the {nth} time", o.id, nth=vocab.ordinal(n)))
        held = o.id
    return steps


def _demo_pick(sc: Scene, cands: Sequence[ev.Obj]) -> Optional[ev.Obj]:
    """The cube picked in the demonstration: the first candidate to leave its rest; the transcript
    (first pick naming a candidate) is used only when the rests are silent, or, where the tracker
    records motion, to choose a candidate whose rests show an earlier gap that nobody saw (a pick
    hidden from the camera, or the arm hiding it) over the first one seen moving."""
    known = ev.records_motion(sc.objs)
    firsts = [(ev.first_move(o, sc.near_px, motion_known=known), o.id, o) for o in cands]
    movers = [m for m in firsts if m[0] is not None]
    said = next((l for e in sc.transcript.events if e.kind == "pick" for l in e.letters
                 if l in {o.id for o in cands}), None)
    first = min(movers) if movers else None
    if sc.history and first and known and said and said != first[1]:
        t_gap = ev.first_gap(sc.by_id(said), sc.near_px)
        if t_gap is not None and t_gap < first[0]:
            sc.note(f"{said} was out of sight from t={t_gap}, before {first[1]} was seen moving "
                    f"(t={first[0]}); the transcript says {said}: the block picked before")
            return sc.by_id(said)
    if sc.history and first:
        obj = first[2]
        sc.note(f"{obj.id} left its rest first (t={first[0]}): the block picked before"
                + (f"; the transcript says {said}, the rests contradict it" if said and said != obj.id else ""))
        return obj
    if said:
        sc.note(f"the transcript says {said} was picked")
        return sc.by_id(said)
    if cands:
        sc.note(f"no record of the earlier pick; guessing {cands[0].id}")
        return cands[0]
    return None


def plan_repick(sc: Scene, instr: str) -> List[Step]:
    m = re.search(r"for (\w+) times?|(\w+) times", instr)
    reps = _num(next(g for g in m.groups() if g)) if m else 1
    col = re.search(r"same (\w+) (?:block|cube)", instr)
    cands = sc.of_kind("cube", col.group(1) if col and col.group(1) in vocab.COLORS else None)
    cube = _demo_pick(sc, cands)
    button = _button(sc)
    if cube is None or button is None or not reps:
        return []
    if sc.done_of("press"):
        return []
    k = len(sc.done_of("pick", cube.id))
    sc.note(f"{cube.id} picked {k} of {reps} times (confirmed)")
    steps: List[Step] = []
    if sc.view.gripper:
        steps.append(_step("put down the cube", sc.view.gripper))
    for i in range(k + 1, reps + 1):
        steps.append(_step("pick up the correct cube at <> for the {nth} time", cube.id, nth=vocab.ordinal(i)))
        steps.append(_step("put down the cube", cube.id))
    steps.append(_step("press the button at <> to stop", button.id))
    return steps


def _place_steps(sc: Scene, cube: ev.Obj, target: ev.Obj) -> List[Step]:
    if sc.done_of("place"):
        return []
    steps = []
    if not sc.view.gripper:
        if cube.color:
            steps.append(_step("pick up the {color} cube at <> for the {nth} time", cube.id, color=cube.color, nth="first"))
        else:
            steps.append(_step("pick up the correct cube at <> for the {nth} time", cube.id, nth="first"))
    steps.append(_step("place the cube onto the correct target at <>", target.id))
    return steps


def _cube_and_places(sc: Scene, instr: str) -> Tuple[Optional[ev.Obj], List[ev.Placement], List[ev.Obj]]:
    m = re.search(r"place the (\w+) cube", instr)
    cubes = sc.of_kind("cube", m.group(1) if m and m.group(1) in vocab.COLORS else None)
    targets = sc.of_kind("target")
    if not cubes or not targets:
        sc.note("the cube or the targets are not tracked")
        return None, [], targets
    cube = cubes[0]
    places = ev.placements(cube, targets, sc.near_px, before=sc.exec_start()) if sc.history else []
    if places:
        sc.note(f"{cube.id} rested on " + ", ".join(f"{p.target} (t={p.start}-{p.end})" for p in places))
    return cube, places, targets


def _transcript_targets(sc: Scene, targets: Sequence[ev.Obj]) -> List[str]:
    ids = {t.id for t in targets}
    return [l for e in sc.transcript.events if e.kind == "place" for l in e.letters if l in ids]


def plan_place_button(sc: Scene, instr: str) -> List[Step]:
    after = re.search(r"right after|after the button", instr) is not None
    cube, places, targets = _cube_and_places(sc, instr)
    if cube is None:
        return []
    chosen: Optional[str] = None
    press_t = next((e[0] for b in sc.of_kind("button") for e in b.events if "press" in e[2]), None) \
        or sc.transcript.press_tick()
    if places and press_t is not None:
        pick = [p for p in places if p.start > press_t][:1] if after else [p for p in places if p.start < press_t][-1:]
        chosen = pick[0].target if pick else None
        sc.note(f"press at t={press_t}")
    elif places and sc.transcript.has_press():
        evs = [e.kind for e in sc.transcript.events if e.kind in ("place", "press")]
        n_before = evs.index("press") if "press" in evs else len(evs)
        n_before = sum(1 for k in evs[:n_before] if k == "place")
        i = n_before if after else n_before - 1
        chosen = places[i].target if 0 <= i < len(places) else None
        sc.note(f"the transcript puts {n_before} placement(s) before the press")
    elif places:
        chosen = (places[-1] if after else places[0]).target
        sc.note("no press timing in the memory; taking the " + ("last" if after else "first") + " placement")
    if chosen is None:
        said = _transcript_targets(sc, targets)
        chosen = (said[-1] if after else said[0]) if said else targets[0].id
        sc.note(f"no placement found by co-location; using {'the transcript' if said else 'a guess'}: {chosen}")
    return _place_steps(sc, cube, sc.by_id(chosen))


def plan_place_order(sc: Scene, instr: str) -> List[Step]:
    m = re.search(r"on the (\w+) target", instr)
    word = m.group(1) if m else "first"
    cube, places, targets = _cube_and_places(sc, instr)
    if cube is None:
        return []
    seq = [p.target for p in places] or _transcript_targets(sc, targets)
    if not places:
        sc.note("no placement found by co-location; " + ("using the transcript" if seq else "guessing"))
    if not seq:
        seq = [targets[0].id]
    idx = len(seq) - 1 if word == "last" else (_num(word) or 1) - 1
    chosen = seq[min(idx, len(seq) - 1)]
    sc.note(f"the {word} target: {chosen}")
    return _place_steps(sc, cube, sc.by_id(chosen))


# (pattern, handler), tried in order after the defer rules.
FAMILIES: Tuple[Tuple[re.Pattern, Callable[[Scene, str], List[Step]]], ...] = tuple(
    (re.compile(p, re.I), f) for p, f in (
        (r"container hiding", plan_unmask),
        (r"highlight", plan_pick_highlight),
        (r"into the bin", plan_bin_fill),
        (r"same block|previously picked|repeatedly pick", plan_repick),
        (r"button was pressed|before the button|after the button", plan_place_button),
        (r"previously placed|target it was", plan_place_order),
        (r"repeating this action|place it on the target", plan_pick_xtimes),
    ))


def plan(view: PromptView, *, history: bool = True) -> Tuple[List[Step], List[str]]:
    """Steps and the reasoning notes for one parsed prompt. ``history=False``: the tracker-only view."""
    memory = view.memory if history else tracker_view(view.memory)
    objs = [ev.parse_object(o) for o in memory["objects"] if isinstance(o, dict) and "id" in o]
    transcript = ev.parse_transcript(memory.get("demonstration") if history else None)
    sc = Scene(view, objs, float(memory.get("near_px") or ev.DEFAULT_NEAR_PX), transcript, history)
    instr = " ".join(view.instruction.lower().split())
    for rx, why in DEFER_RULES + (() if history else TRACKER_DEFER_RULES):
        if rx.search(instr):
            return [], [f"the instruction asks for {why}: deferring to the policy's own memory"]
    for rx, handler in FAMILIES:
        if rx.search(instr):
            steps = handler(sc, instr)
            if not steps:
                sc.note("nothing left to ground: deferring to the policy's own memory")
            return steps, sc.notes
    return [], ["no rule reads this instruction: deferring to the policy's own memory"]


def reply(prompt: str, *, history: bool = True) -> str:
    """The rule planner's full reply text: reasoning notes, then the JSON object."""
    steps, notes = plan(parse_prompt(prompt), history=history)
    return "referents: " + "; ".join(notes or ["-"]) + "\n\n" + steps_json(steps)
