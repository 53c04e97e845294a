"""The planner's prompt: the paper appendix's layout, exactly, and its inverse parser."""
import re

import pytest

from envs import vocab
from ledger_jax.planner import (Completed, Step, build_prompt, format_memory, make_planner, parse_prompt,
                                system_message, tracker_view, Decision)
from ledger_jax.planner.prompt import PromptError
from datafiles import data_file

# Appendix "The ledger as the planner reads it", copied from the paper with the line-wrapped
# demonstration string joined (test_appendix_copy_matches_paper checks the copy).
APPENDIX_PROMPT = r"""MEMORY:
{"objects": [
  {"id": "A", "description": "red cube (small red cube)", "position": [142.5, 73.3],
   "visible": true, "covered_since": 35,
   "rests": [{"t": [1, 99],    "position": [142.5, 76.5]},
             {"t": [112, 141], "position": [117.6, 86.3]},
             {"t": [162, 170], "position": [142.5, 73.4]}]},
  {"id": "B", "description": "green cube (small green cube)", "position": [119.1, 93.4],
   "visible": true, "covered_since": 35,
   "rests": [{"t": [1, 88],    "position": [119.0, 93.4]},
             {"t": [111, 142], "position": [144.8, 79.9]},
             {"t": [162, 170], "position": [119.1, 93.3]}]},
  {"id": "C", "description": "blue cube (small blue cube)", "position": [120.4, 127.8],
   "visible": true, "covered_since": 35,
   "rests": [{"t": [1, 170],   "position": [120.4, 128.0]}]}],
 "near_px": 12.8,
 "demonstration": "The robot arm lifts the red cube (A) and places it on top of the green cube (B), then lifts both cubes together and sets them down next to the blue cube (C). Finally, the robot arm presses down on the stacked cubes (A and B) while they remain in place beside C.\n\nPress timing, answered separately: There is no pressing action observed in the video. All movements involve lifting and placing the cubes, but none of the objects are pressed down by the robot arm. Therefore, no object is pressed, and there is no sequence of placements immediately before or after a press."}

COMPLETED THIS EPISODE:
  none yet

YOUR REMAINING PLAN FROM THE PREVIOUS DECISION:
  none: this is the first decision

GRIPPER NOW: empty

Instruction: watch the video carefully, then pick up the container hiding the green cube

Resolve the referents from the memory and output the remaining steps."""
SECOND_DECISION_COMPLETED = ("  1. pick up the container at <> that hides the green cube (obj B), confirmed at t=257")


def test_appendix_copy_matches_paper():
    tex = open(data_file("ledger-paper-appendix.tex")).read()
    i = tex.index("\\begin{verbatim}\nMEMORY:")
    block = tex[i + len("\\begin{verbatim}\n"):tex.index("\\end{verbatim}", i)].rstrip("\n")
    a = block.index('"demonstration": "')
    b = block.index('"}', a)
    assert block[:a] + re.sub(r"\n\s+", " ", block[a:b]) + block[b:] == APPENDIX_PROMPT
    assert SECOND_DECISION_COMPLETED in tex


def test_build_prompt_reproduces_the_appendix_exactly():
    view = parse_prompt(APPENDIX_PROMPT)
    assert [o["id"] for o in view.memory["objects"]] == ["A", "B", "C"]
    assert view.completed == [] and view.remaining is None and view.gripper is None
    assert view.instruction == "watch the video carefully, then pick up the container hiding the green cube"
    assert build_prompt(view.memory, [], None, None, view.instruction) == APPENDIX_PROMPT


def test_ledger_planner_on_the_appendix_prompt():
    planner = make_planner("ledger")
    (r,) = planner.decide_batch_sync([Decision(0, APPENDIX_PROMPT, ["A", "B", "C"], None)])
    assert r.status == "ok" and r.errors == []
    assert [(s.action, s.obj, s.subgoal, s.event) for s in r.steps] == [
        ("pick", "B", "pick up the container at <> that hides the green cube", "grasp")]
    live = {o["id"]: o["position"] for o in parse_prompt(APPENDIX_PROMPT).memory["objects"]}
    assert r.steps[0].ground(live).subgoal == "pick up the container at <93, 119> that hides the green cube"
    assert r.steps[0].ground({"B": [119.1, 93.4]}).subgoal == "pick up the container at <93, 119> that hides the green cube"


def test_second_decision_of_the_appendix_defers():
    view = parse_prompt(APPENDIX_PROMPT)
    step = Step("pick", "B", "pick up the container at <> that hides the green cube", "grasp")
    prompt = build_prompt(view.memory, [Completed(step, 257)], [], "B", view.instruction)
    assert SECOND_DECISION_COMPLETED + "\n" in prompt
    assert "GRIPPER NOW: holding B\n" in prompt
    assert "YOUR REMAINING PLAN FROM THE PREVIOUS DECISION:\n  none: the previous plan is finished\n" in prompt
    back = parse_prompt(prompt)
    assert back.completed == [Completed(step, 257)] and back.remaining == [] and back.gripper == "B"
    (r,) = make_planner("ledger").decide_batch_sync([Decision(0, prompt, ["A", "B", "C"], "B")])
    assert r.status == "ok" and r.steps == [] and r.deferred


def test_remaining_plan_block_and_round_trip():
    view = parse_prompt(APPENDIX_PROMPT)
    rem = [Step("put down", "B", "put down the container", "release"),
           Step("pick", "C", "pick up the container at <> that hides the blue cube", "grasp")]
    done = [(Step("pick", "B", "pick up the container at <> that hides the green cube", "grasp"), 257)]
    prompt = build_prompt(view.memory, done, rem, "B", view.instruction)
    assert ("YOUR REMAINING PLAN FROM THE PREVIOUS DECISION:\n  1. put down the container (obj B)\n"
            "  2. pick up the container at <> that hides the blue cube (obj C)\n") in prompt
    back = parse_prompt(prompt)
    assert back.remaining == rem
    assert build_prompt(back.memory, back.completed, back.remaining, back.gripper, back.instruction) == prompt
    redecide = build_prompt(view.memory, done, None, "B", view.instruction)
    assert "  none: re-deciding from scratch\n" in redecide and parse_prompt(redecide).remaining is None


def test_format_memory_rounds_and_aligns():
    mem = {"objects": [{"id": "A", "description": "button (a red button)", "position": [10.04, 20.96],
                        "visible": False, "covered_since": None,
                        "rests": [{"t": [1, 5], "position": [10.0, 21.0]}, {"t": [100, 1200], "position": [3, 4.25]}],
                        "events": [{"t": [10, 100], "kind": "highlighted"}]}],
           "near_px": 12.0, "demonstration": None}
    text = format_memory(mem)
    assert text == ('{"objects": [\n'
                    '  {"id": "A", "description": "button (a red button)", "position": [10.0, 21.0],\n'
                    '   "visible": false, "covered_since": null,\n'
                    '   "rests": [{"t": [1, 5],      "position": [10.0, 21.0]},\n'
                    '             {"t": [100, 1200], "position": [3, 4.2]}],\n'
                    '   "events": [{"t": [10, 100], "kind": "highlighted"}]}],\n'
                    ' "near_px": 12.0,\n'
                    ' "demonstration": null}')
    import json
    assert json.loads(text)["objects"][0]["events"][0]["kind"] == "highlighted"


def test_tracker_view_keeps_only_current_positions():
    mem = parse_prompt(APPENDIX_PROMPT).memory
    tv = tracker_view(mem)
    assert set(tv) == {"objects", "near_px"}
    assert all(set(o) == {"id", "description", "position", "visible"} for o in tv["objects"])
    assert tv["objects"][1]["position"] == [119.1, 93.4]


def test_system_message_states_the_vocabulary_and_format():
    s = system_message()
    for t in vocab.TEMPLATES:
        assert t.text in s
    assert '{"steps": []}' in s and '"action"' in s and "<>" in s


@pytest.mark.parametrize("bad,field", [
    (APPENDIX_PROMPT.replace("MEMORY:", "MEM:"), "MEMORY:"),
    (APPENDIX_PROMPT.replace('"objects": [', '"objects": ', 1), "MEMORY"),
    (APPENDIX_PROMPT.replace("GRIPPER NOW: empty", "GRIPPER NOW: maybe"), "GRIPPER"),
    (APPENDIX_PROMPT.replace("  none yet", "  fly away"), "COMPLETED"),
])
def test_parse_prompt_names_the_bad_part(bad, field):
    with pytest.raises(PromptError, match=field):
        parse_prompt(bad)


def test_build_prompt_errors_name_the_field():
    mem = parse_prompt(APPENDIX_PROMPT).memory
    with pytest.raises(PromptError, match="instruction"):
        build_prompt(mem, [], None, None, "  ")
    with pytest.raises(PromptError, match=r"completed\[0\].*'t'"):
        build_prompt(mem, [{"subgoal": "remain static"}], None, None, "x")
    with pytest.raises(PromptError, match="position"):
        build_prompt({"objects": [{"id": "A", "description": "cube"}]}, [], None, None, "x")


def test_ground_two_slots_and_errors():
    s = Step("push", "C,D", "close the gripper and push the cube at <> to the target at <>", "arrive")
    assert s.ground({"C": [10.4, 20.6], "D": [30, 40]}) == Step(
        "push", "C,D", "close the gripper and push the cube at <21, 10> to the target at <40, 30>", "arrive")
    with pytest.raises(ValueError, match="'D'"):
        s.ground({"C": [1, 2], "D": None})
    assert Step("put down", "B", "put down the cube", "release").ground({}).subgoal == "put down the cube"
