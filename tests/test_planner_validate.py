"""Strict reply validation: accepted plans, every rejection with its message, and a fuzzed parser."""
import json

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from envs import vocab
from ledger_jax.planner import PlanError, Step, validate

IDS = ["A", "B", "C", "D"]


def reply(*steps, pre="thinking...\n"):
    return pre + json.dumps({"steps": [dict(zip(("action", "obj", "subgoal"), s)) for s in steps]})


def test_accepts_a_plan_with_free_text_before():
    r = reply(("pick", "B", "pick up the container at <> that hides the green cube"),
              ("put down", "B", "put down the container"),
              ("pick", "C", "Pick up the container at <> that hides the blue cube."))
    steps = validate(r, IDS, None)
    assert steps == [Step("pick", "B", "pick up the container at <> that hides the green cube", "grasp"),
                     Step("put down", "B", "put down the container", "release"),
                     Step("pick", "C", "pick up the container at <> that hides the blue cube", "grasp")]


def test_empty_plan_is_a_valid_deferral():
    assert validate('defer to memory {"steps": []}', IDS, "B") == []


def test_gripper_state_is_taken_into_account():
    place = ("place", "D", "place the cube onto the correct target at <>")
    assert validate(reply(place), IDS, "A")[0].obj == "D"
    with pytest.raises(PlanError, match="needs a held object but the gripper is empty"):
        validate(reply(place), IDS, None)
    with pytest.raises(PlanError, match="step 1 \\(pick\\) needs an empty gripper but it holds A"):
        validate(reply(("pick", "B", "pick up the green cube at <> for the first time")), IDS, "A")


def test_two_slot_template_takes_two_ids():
    r = reply(("push", "A,D", "close the gripper and push the cube at <> to the target at <>"))
    assert validate(r, IDS, None)[0].objs == ("A", "D")
    r = json.dumps({"steps": [{"action": "hook", "obj": ["A", "D"],
                               "subgoal": "hook the cube at <> to the target at <> with the peg"}]})
    assert validate(r, IDS, "C")[0].obj == "A,D"


@pytest.mark.parametrize("text,msg", [
    ("no json here", "no JSON object"),
    ('{"plan": []}', "no JSON object"),
    ('{"steps": []} {"steps": []}', "2 JSON objects"),
    ('{"steps": []} and then more', "text after the JSON object"),
    ('{"steps": [], "why": 1}', "unexpected top-level key"),
    ('{"steps": {}}', '"steps" must be a list'),
    ('{"steps": ["pick"]}', "step 1 must be an object"),
    ('{"steps": [{"action": "pick", "obj": "A"}]}', r"missing key\(s\) \['subgoal'\]"),
    ('{"steps": [{"action": "remain", "obj": null, "subgoal": "remain static", "t": 1}]}', "unexpected key"),
    (reply(("pick", "A", "grab the red thing at <>")), "matches no template.*closest"),
    (reply(("pick", "A", "pick up the container at <93, 119> that hides the green cube")), "write <> for coordinates"),
    (reply(("place", "A", "pick up the container at <> that hides the green cube")), "does not match the subgoal's action 'pick'"),
    (reply(("pick", "Z", "pick up the container at <> that hides the green cube")), "obj 'Z' is not a tracked id"),
    (reply(("pick", None, "pick up the container at <> that hides the green cube")), "1 <> slot"),
    (reply(("push", "A", "close the gripper and push the cube at <> to the target at <>")), "2 <> slot"),
    (reply(("pick", "A", "pick up the first red cube at <>"), ("pick", "B", "pick up the second red cube at <>")),
     "step 2 \\(pick\\) needs an empty gripper but it holds A"),
    (reply(("pick", "A", "pick up the purple-ish cube at <> for the first time")), "matches no template"),
    ('{"steps": [{"action": 3, "obj": "A", "subgoal": "remain static"}]}', "must be strings"),
    ('{"steps": [{"action": "remain", "obj": 7, "subgoal": "remain static"}]}', "obj must be a tracked id"),
])
def test_rejections_say_why(text, msg):
    with pytest.raises(PlanError, match=msg):
        validate(text, IDS, None)


def test_code_fence_after_the_object_is_tolerated():
    assert validate('```json\n{"steps": []}\n```', IDS, None) == []


_sentences = st.sampled_from([t.text.replace("{", "").replace("}", "") for t in vocab.TEMPLATES] +
                             [vocab.format_subgoal(t, **{k: vocab.SLOT_VALUES[k][0] for k in t.slots})
                              for t in vocab.TEMPLATES])
_json_steps = st.lists(st.fixed_dictionaries({
    "action": st.one_of(st.sampled_from(vocab.ACTIONS), st.text(max_size=8)),
    "obj": st.one_of(st.none(), st.sampled_from(IDS + ["Z", "A,B"]), st.integers(), st.lists(st.text(max_size=2))),
    "subgoal": st.one_of(_sentences, st.text(max_size=40)),
}), max_size=6).map(lambda s: json.dumps({"steps": s}))
_json_any = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True), st.text(max_size=10)),
                         lambda c: st.lists(c, max_size=4) | st.dictionaries(st.sampled_from(["steps", "action", "obj", "subgoal", "x"]), c, max_size=4),
                         max_leaves=20).map(json.dumps)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pre=st.text(max_size=60), body=st.one_of(_json_steps, _json_any, st.text(max_size=200)),
       post=st.sampled_from(["", "\n", "```", " trailing", "}"]), gripper=st.sampled_from([None, "A", "Z"]))
def test_fuzzed_replies_accept_or_reject_with_a_message(pre, body, post, gripper):
    try:
        steps = validate(pre + body + post, IDS, gripper)
    except PlanError as e:
        assert str(e)
    else:
        assert isinstance(steps, list)
        for s in steps:
            t = vocab.parse(s.subgoal, filled=False).template
            assert s.action == t.action and all(o in IDS for o in s.objs)


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=80).map(lambda b: b.decode("latin-1")))
def test_fuzzed_bytes_never_crash(text):
    try:
        validate(text, IDS, None)
    except PlanError:
        pass
