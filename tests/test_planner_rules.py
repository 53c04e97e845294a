"""The rule planners on prompts of every task kind: first decisions, mid-episode decisions with a
carried plan and a held object, and transcripts that the rests contradict. Expected plans are
written out by hand from the instruction and the memory."""
import pytest

from ledger_jax.planner import Completed, Decision, Step, build_prompt, make_planner, parse_prompt
from ledger_jax.planner.evidence import parse_transcript

from envs import vocab as _vocab

BUTTON = "button (red button)"
# a press that does not end the task, on a lone button (the tasks' vocabulary extension when present)
LONE_PRESS = "press the button at <>" if "press the button at <>" in _vocab.TEMPLATE_BY_TEXT else "press the first button at <>"
TARGET = "target (purple target)"


def obj(i, desc, pos, rests=(), covered=None, events=None):
    o = {"id": i, "description": desc, "position": list(pos), "visible": True, "covered_since": covered,
         "rests": [{"t": list(t), "position": list(p)} for t, p in rests]}
    if events:
        o["events"] = [{"t": list(t), "kind": k} for t, k in events]
    return o


def cube(i, color, pos, rests=None, **kw):
    return obj(i, f"{color} cube (small {color} cube)", pos, rests if rests is not None else [((1, 100), pos)], **kw)


def mem(*objs, demo=None):
    return {"objects": list(objs), "near_px": 12.8, "demonstration": demo}


def S(action, o, sub):
    return (action, o, sub)


def decide(name, memory, instruction, completed=(), remaining=None, gripper=None):
    prompt = build_prompt(memory, list(completed), remaining, gripper, instruction)
    ids = [o["id"] for o in memory["objects"]]
    (r,) = make_planner(name).decide_batch_sync([Decision(0, prompt, ids, gripper)])
    assert r.status == "ok", r.errors
    return [(s.action, s.obj, s.subgoal) for s in r.steps]


def done(action, o, sub, t):
    from envs import vocab
    return Completed(Step(action, o, sub, vocab.parse(sub).template.event), t)


def steps(*triples):
    from envs import vocab
    return [Step(a, o, s, vocab.parse(s).template.event) for a, o, s in triples]


# ----------------------------------------------------------------------------- Counting
BIN_MEM = mem(cube("A", "red", (60, 150)), cube("B", "red", (80, 160)), cube("C", "blue", (100, 150)),
              cube("D", "green", (120, 160)), obj("E", "bin (board with a hole)", (150, 100), [((1, 100), (150, 100))]),
              obj("F", BUTTON, (200, 120), [((1, 100), (200, 120))]))
BIN_INSTR = "put two red cubes and one blue cube into the bin, then press the button to stop"


def test_bin_fill_first_decision():
    assert decide("ledger", BIN_MEM, BIN_INSTR) == [
        S("pick", "A", "pick up the first red cube at <>"), S("place", "E", "put it into the bin at <>"),
        S("pick", "B", "pick up the second red cube at <>"), S("place", "E", "put it into the bin at <>"),
        S("pick", "C", "pick up the first blue cube at <>"), S("place", "E", "put it into the bin at <>"),
        S("press", "F", "press the button at <> to stop")]


def test_bin_fill_mid_episode_holding_with_carried_plan():
    m = mem(*BIN_MEM["objects"])
    m["objects"][0] = cube("A", "red", (150, 101))  # now in the bin
    comp = [done("pick", "A", "pick up the first red cube at <>", 50), done("place", "E", "put it into the bin at <>", 90),
            done("pick", "B", "pick up the second red cube at <>", 130)]
    rem = steps(("place", "E", "put it into the bin at <>"), ("pick", "C", "pick up the first blue cube at <>"),
                ("place", "E", "put it into the bin at <>"), ("press", "F", "press the button at <> to stop"))
    assert decide("ledger", m, BIN_INSTR, comp, rem, "B") == [
        S("place", "E", "put it into the bin at <>"),
        S("pick", "C", "pick up the first blue cube at <>"), S("place", "E", "put it into the bin at <>"),
        S("press", "F", "press the button at <> to stop")]
    comp += [done("place", "E", "put it into the bin at <>", 170), done("pick", "C", "pick up the first blue cube at <>", 210),
             done("place", "E", "put it into the bin at <>", 250), done("press", "F", "press the button at <> to stop", 290)]
    assert decide("ledger", m, BIN_INSTR, comp, [], None) == []


def test_bin_fill_cube_dropped_on_the_way_is_picked_again():
    """A cube picked and then lost before its put confirmed (the harness records no completion for a
    release step whose object slipped out): it is not in the bin, so it is picked again and the
    press waits. The old rule skipped every cube ever picked and pressed one red cube short."""
    m = mem(*BIN_MEM["objects"])
    m["objects"][0] = cube("A", "red", (95, 120))     # fell on the table on the way to the bin
    comp = [done("pick", "A", "pick up the first red cube at <>", 50)]
    rem = steps(("place", "E", "put it into the bin at <>"), ("pick", "B", "pick up the second red cube at <>"),
                ("place", "E", "put it into the bin at <>"), ("pick", "C", "pick up the first blue cube at <>"),
                ("place", "E", "put it into the bin at <>"), ("press", "F", "press the button at <> to stop"))
    assert decide("ledger", m, BIN_INSTR, comp, rem, None) == [
        S("pick", "B", "pick up the first red cube at <>"), S("place", "E", "put it into the bin at <>"),
        S("pick", "A", "pick up the second red cube at <>"), S("place", "E", "put it into the bin at <>"),
        S("pick", "C", "pick up the first blue cube at <>"), S("place", "E", "put it into the bin at <>"),
        S("press", "F", "press the button at <> to stop")]


def test_bin_fill_confirmed_put_but_cube_away_from_the_bin_is_not_counted():
    """A put confirmed, yet the ledger shows the cube far from the bin (it bounced out or slipped):
    the count comes from the ledger's evidence, not the confirmation alone."""
    m = mem(*BIN_MEM["objects"])
    m["objects"][0] = cube("A", "red", (95, 120))
    m["objects"][1] = cube("B", "red", (162, 104))    # in the bin, off its centre (12.6 px)
    comp = [done("pick", "A", "pick up the first red cube at <>", 50), done("place", "E", "put it into the bin at <>", 90),
            done("pick", "B", "pick up the second red cube at <>", 130), done("place", "E", "put it into the bin at <>", 170)]
    got = decide("ledger", m, BIN_INSTR, comp, None, None)
    assert got == [S("pick", "A", "pick up the second red cube at <>"), S("place", "E", "put it into the bin at <>"),
                   S("pick", "C", "pick up the first blue cube at <>"), S("place", "E", "put it into the bin at <>"),
                   S("press", "F", "press the button at <> to stop")]


PX_MEM = mem(cube("A", "red", (60, 150)), cube("B", "green", (90, 150)), obj("C", TARGET, (130, 120), [((1, 100), (130, 120))]),
             obj("D", BUTTON, (200, 120)))
PX_INSTR = ("pick up the green cube and place it on the target, repeating this action three times, "
            "then press the button to stop")


@pytest.mark.parametrize("carry", [True, False])
def test_pick_xtimes_counts_confirmed_completions(carry):
    first = decide("ledger", PX_MEM, PX_INSTR)
    assert first[0] == S("pick", "B", "pick up the green cube at <> for the first time")
    assert [a for a, _, _ in first] == ["pick", "place"] * 3 + ["press"]
    assert first[-2] == S("place", "C", "place the green cube onto the target at <>")
    comp = [done("pick", "B", "pick up the green cube at <> for the first time", 40),
            done("place", "C", "place the green cube onto the target at <>", 80),
            done("pick", "B", "pick up the green cube at <> for the second time", 120)]
    rem = steps(*first[3:]) if carry else None
    assert decide("ledger", PX_MEM, PX_INSTR, comp, rem, "B") == [
        S("place", "C", "place the green cube onto the target at <>"),
        S("pick", "B", "pick up the green cube at <> for the third time"),
        S("place", "C", "place the green cube onto the target at <>"),
        S("press", "D", "press the button at <> to stop")]


@pytest.mark.parametrize("instruction", [
    "pick up the green cube, move it to the top of the right-side target, then move it to the top of the left-side "
    "target, repeating this back-and-forth motion two times, finally press the button to stop",
    "press the button to stop the cube just as it reaches the target for the fourth time",
    "watch the video carefully, then move the cube to the target in the same manner as before",
    "watch the video carefully, then grasp the same end of the same peg you've picked before and insert it into the "
    "same side of the box",
    "watch the video carefully, then use the stick attached to the robot to retrace the same pattern",
    "watch the video carefully, then use the stick attached to the robot to navigate around the sticks on the table, "
    "following the same path",
])
@pytest.mark.parametrize("planner", ["ledger", "tracker-only"])
def test_defers_on_motion_pattern_route_manner_timing(instruction, planner):
    assert decide(planner, PX_MEM, instruction) == []


@pytest.mark.parametrize("memory,instruction", [(BIN_MEM, BIN_INSTR), (PX_MEM, PX_INSTR)])
def test_tracker_only_gives_no_subgoals_on_counting(memory, instruction):
    """The paper's tracker-only row: on Counting the policy acts from its own memory (the ledger plans)."""
    assert decide("ledger", memory, instruction)
    assert decide("tracker-only", memory, instruction) == []


# ----------------------------------------------------------------------------- Permanence
def _appendix_memory():
    from test_planner_prompt import APPENDIX_PROMPT
    return parse_prompt(APPENDIX_PROMPT).memory


SWAP_INSTR = ("watch the video carefully, then pick up the container hiding the green cube, finally pick up another "
              "container hiding the blue cube")


@pytest.mark.parametrize("planner", ["ledger", "tracker-only"])
def test_unmask_swap_two_picks_and_mid_episode(planner):
    m = _appendix_memory()
    assert decide(planner, m, SWAP_INSTR) == [
        S("pick", "B", "pick up the container at <> that hides the green cube"),
        S("put down", "B", "put down the container"),
        S("pick", "C", "pick up the container at <> that hides the blue cube")]
    comp = [done("pick", "B", "pick up the container at <> that hides the green cube", 257)]
    assert decide(planner, m, SWAP_INSTR, comp, steps(("put down", "B", "put down the container")), "B") == [
        S("put down", "B", "put down the container"),
        S("pick", "C", "pick up the container at <> that hides the blue cube")]


def test_button_unmask_plans_the_press_then_the_revealed_cube():
    containers = [obj(i, "container (grey container)", p, [((1, 50), p)]) for i, p in (("A", (80, 120)), ("B", (120, 120)))]
    instr = "first press the button, then pick up the container hiding the red cube"
    before = mem(*containers, obj("C", BUTTON, (200, 130)))
    assert decide("ledger", before, instr) == [S("press", "C", LONE_PRESS)]
    after = mem(*containers, obj("C", BUTTON, (200, 130)), cube("D", "red", (120, 121), covered=140),
                cube("E", "blue", (80, 119), covered=140))
    comp = [done("press", "C", "press the first button at <>", 90)]
    assert decide("ledger", after, instr, comp, [], None) == [
        S("pick", "D", "pick up the container at <> that hides the red cube")]
    # pressed, but the reveal has not shown the red cube yet: wait and re-decide, a bounded number of times
    assert decide("ledger", before, instr, comp, [], None) == [S("remain", None, "remain static")]
    waits = comp + [done("remain", None, "remain static", 100 + 30 * k) for k in range(4)]
    assert decide("ledger", before, instr, waits, [], None) == []


def test_button_unmask_swap_presses_both_buttons():
    m = mem(cube("A", "red", (60, 120), covered=30), cube("B", "green", (100, 120), covered=30),
            cube("C", "blue", (140, 120), covered=30), obj("D", BUTTON, (190, 100)), obj("E", "button (blue button)", (190, 150)))
    instr = ("first press both buttons on the table, then pick up the container hiding the blue cube, finally pick up "
             "another container hiding the green cube")
    full = decide("ledger", m, instr)
    assert full == [S("press", "D", "press the first button at <>"), S("press", "E", "press the second button at <>"),
                    S("pick", "C", "pick up the container at <> that hides the blue cube"),
                    S("put down", "C", "put down the container"),
                    S("pick", "B", "pick up the container at <> that hides the green cube")]
    comp = [done("press", "D", "press the first button at <>", 60)]
    assert decide("ledger", m, instr, comp, steps(*full[1:]), None) == full[1:]


def test_button_unmask_swap_waits_for_the_reveal_before_the_second_press():
    """The first press starts the reveal: the containers rise off the cubes for about 48 ticks, so
    just after it the cubes are in view with no container over them. Pressing the second button
    then sends the arm across the table through the raised containers (it knocked them off their
    cubes: container_before_press, wrong_container, timeouts) and a raised container can stand in
    front of that button in the camera (the press grounded on the container). The planner waits
    (bounded) until the containers are down; the waits before the second press do not use up the
    budget for the live swaps after it."""
    instr = ("first press both buttons on the table, then pick up the container hiding the blue cube, finally pick up "
             "another container hiding the green cube")
    buttons = [obj("D", BUTTON, (197, 84), [((1, 63), (197, 84))]),
               obj("E", "button (blue button)", (55, 86), [((1, 63), (55, 86))])]
    comp = [done("press", "D", "press the first button at <>", 63)]
    carried = steps(("press", "E", "press the second button at <>"),
                    ("pick", "C", "pick up the container at <> that hides the blue cube"))
    revealed = mem(*buttons, cube("A", "red", (90, 120), [((55, 63), (90, 120))]),
                   cube("B", "green", (128, 118), [((55, 63), (128, 118))]),
                   cube("C", "blue", (166, 116), [((55, 63), (166, 116))]))
    assert decide("ledger", revealed, instr, comp, carried, None) == [S("remain", None, "remain static")]
    # the containers came down over the cubes: press the second button
    covered = mem(*buttons, *[dict(o, covered_since=92) for o in revealed["objects"][2:]])
    waited = comp + [done("remain", None, "remain static", 93)]
    after = [S("press", "E", "press the second button at <>"),
             S("pick", "C", "pick up the container at <> that hides the blue cube"),
             S("put down", "C", "put down the container"),
             S("pick", "B", "pick up the container at <> that hides the green cube")]
    assert decide("ledger", covered, instr, waited, [], None) == after
    # bounded: after 4 waits the press goes ahead even with a cube in view
    waits = comp + [done("remain", None, "remain static", 93 + 30 * k) for k in range(4)]
    assert decide("ledger", revealed, instr, waits, [], None) == after
    # the swaps after the second press have their own budget of 10 waits
    both = comp + [done("remain", None, "remain static", 93), done("remain", None, "remain static", 123),
                   done("press", "E", "press the second button at <>", 185)]
    swapping = mem(*buttons, cube("A", "red", (90, 120), [((55, 90), (90, 120))], covered=92),
                   cube("C", "blue", (150, 118), [((55, 190), (166, 116))], covered=92))
    nine = both + [done("remain", None, "remain static", 215 + 30 * k) for k in range(9)]
    assert decide("ledger", swapping, instr, nine, [], None) == [S("remain", None, "remain static")]


def test_button_unmask_waits_while_the_named_cube_is_in_view():
    """Just after the press the reveal has the containers up: the named cube is in view (no cover),
    so there is no container over it to grasp yet. The planner waits (bounded) until one covers it."""
    instr = "first press the button, then pick up the container hiding the red cube"
    comp = [done("press", "C", LONE_PRESS, 63)]
    revealed = mem(obj("C", BUTTON, (200, 130), [((1, 63), (200, 130))]), cube("D", "red", (120, 121), [((55, 63), (120, 121))]))
    assert decide("ledger", revealed, instr, comp, [], None) == [S("remain", None, "remain static")]
    waits = comp + [done("remain", None, "remain static", 93 + 30 * k) for k in range(10)]
    assert decide("ledger", revealed, instr, waits, [], None) == [
        S("pick", "D", "pick up the container at <> that hides the red cube")]


def test_button_unmask_swap_waits_while_the_covers_move():
    """After both presses the swaps run live: a covered cube whose track left its last rest before
    now (tracks follow their covers) is moving, so the planner remains static and re-decides
    (bounded) instead of reaching for a container mid-swap; once every cube rests, it picks."""
    instr = "first press both buttons on the table, then pick up the container hiding the blue cube"
    buttons = [obj("D", BUTTON, (190, 100), [((1, 130), (190, 100))]),
               obj("E", "button (blue button)", (190, 150), [((1, 130), (190, 150))])]
    comp = [done("press", "D", "press the first button at <>", 63), done("press", "E", "press the second button at <>", 130)]
    swapping = mem(cube("A", "red", (60, 120), [((50, 90), (60, 120))], covered=90),
                   cube("C", "blue", (118, 126), [((50, 120), (140, 120))], covered=90), *buttons)
    assert decide("ledger", swapping, instr, comp, [], None) == [S("remain", None, "remain static")]
    waits = comp + [done("remain", None, "remain static", 160 + 30 * k) for k in range(10)]
    assert decide("ledger", swapping, instr, waits, [], None) == [
        S("pick", "C", "pick up the container at <> that hides the blue cube")]    # budget spent: go
    still = mem(cube("A", "red", (100, 120), [((50, 90), (60, 120)), ((140, 190), (100, 120))], covered=90),
                cube("C", "blue", (60, 120), [((50, 120), (140, 120)), ((141, 190), (60, 120))], covered=90),
                *[dict(b, rests=[{"t": [1, 190], "position": b["position"]}]) for b in buttons])
    assert decide("ledger", still, instr, comp + [done("remain", None, "remain static", 190)], [], None) == [
        S("pick", "C", "pick up the container at <> that hides the blue cube")]


# ----------------------------------------------------------------------------- Reference
HL_INSTR = ("first press the button, then pick up all cubes that have been highlighteted with white areas on the table")


def test_pick_highlight_press_then_highlighted_cubes():
    plain = mem(cube("A", "red", (60, 150)), cube("B", "green", (90, 150)), cube("C", "blue", (120, 150)),
                obj("D", BUTTON, (200, 120)))
    assert decide("ledger", plain, HL_INSTR) == [S("press", "D", LONE_PRESS)]
    lit = mem(cube("A", "red", (60, 150), events=[((12, 100), "highlighted")]), cube("B", "green", (90, 150)),
              cube("C", "blue", (120, 150), events=[((10, 100), "highlighted")]), obj("D", BUTTON, (200, 120)))
    comp = [done("press", "D", "press the first button at <>", 120)]
    assert decide("ledger", lit, HL_INSTR, comp, [], None) == [
        S("pick", "C", "pick up the first highlighted cube at <>, which is blue"),
        S("put down", "C", "put down the cube"),
        S("pick", "A", "pick up the second highlighted cube at <>, which is red")]
    comp.append(done("pick", "C", "pick up the first highlighted cube at <>, which is blue", 200))
    assert decide("ledger", lit, HL_INSTR, comp, [], "C") == [
        S("put down", "C", "put down the cube"),
        S("pick", "A", "pick up the second highlighted cube at <>, which is red")]
    # the tracker view has no record of the highlights: nothing to ground after the press
    assert decide("tracker-only", lit, HL_INSTR, comp[:1], [], None) == []
    # pressed, but the highlights have not appeared yet: wait and re-decide (a bounded number of times)
    assert decide("ledger", plain, HL_INSTR, comp[:1], [], None) == [S("remain", None, "remain static")]
    waits = comp[:1] + [done("remain", None, "remain static", 130 + 30 * k) for k in range(4)]
    assert decide("ledger", plain, HL_INSTR, waits, [], None) == []


REPICK_INSTR = ("watch the video carefully, then repeatedly pick up and put down the same block that was previously "
                "picked up for three times, finally put it down and press the button to stop")
# B was picked first (its first rest ends at t=30; it is put down in place); A and C were swapped later. The transcript
# (as the ledger's captioner writes it, with an identity error) names A: the rests contradict it.
REPICK_DEMO = ("The robot arm picks up the red cube (A) and puts it down. Then the red cube (A) and the red cube (C) "
               "exchange places.\n\nPress timing, answered separately: There is no pressing action observed in the "
               "video. No object is pressed, and there is no placement immediately before or after a press.")
REPICK_MEM = mem(cube("A", "red", (140, 150), [((1, 100), (60, 150)), ((131, 200), (140, 150))]),
                 cube("B", "red", (100, 152), [((1, 30), (100, 150)), ((80, 200), (100, 152))]),
                 # C: a 2-tick occlusion blip at t=20 (the arm passing), back at the same place: not a move
                 cube("C", "red", (60, 150), [((1, 20), (140, 150)), ((23, 100), (140, 151)), ((131, 200), (60, 150))]),
                 obj("D", BUTTON, (200, 120)), demo=REPICK_DEMO)


def test_repick_trusts_the_rests_over_a_wrong_transcript():
    first = decide("ledger", REPICK_MEM, REPICK_INSTR)
    assert first == [S("pick", "B", "pick up the correct cube at <> for the first time"), S("put down", "B", "put down the cube"),
                     S("pick", "B", "pick up the correct cube at <> for the second time"), S("put down", "B", "put down the cube"),
                     S("pick", "B", "pick up the correct cube at <> for the third time"), S("put down", "B", "put down the cube"),
                     S("press", "D", "press the button at <> to stop")]
    comp = [done(*first[0], 260), done(*first[1], 300), done(*first[2], 340)]
    assert decide("ledger", REPICK_MEM, REPICK_INSTR, comp, steps(*first[3:]), "B") == first[3:]
    # without rests the transcript is all there is; with neither, the first cube is a guess
    no_rests = mem(*[dict(o, rests=[]) for o in REPICK_MEM["objects"]], demo=REPICK_DEMO)
    assert decide("ledger", no_rests, REPICK_INSTR)[0][1] == "A"
    assert decide("tracker-only", REPICK_MEM, REPICK_INSTR)[0][1] == "A"


def test_repick_with_moving_events_ignores_an_arm_occlusion_gap():
    """The failure of seed 7 episode 9 (CPU and MJX): the arm reaching for C hides B for 40 ticks
    from t=28, before C is lifted at 56 and put down in place; B's rest gap came first. With the
    tracker's "moving" events only C was seen moving in its gap, so C is the demonstrated pick."""
    m = mem(cube("A", "purple", (103, 66), [((1, 250), (103, 66))]),
            cube("B", "purple", (126, 84), [((1, 28), (126, 84)), ((71, 250), (126, 84))]),
            cube("C", "purple", (130, 104), [((1, 56), (129, 104)), ((97, 250), (130, 104))],
                 events=[((57, 76), "moving"), ((79, 97), "moving")]),
            obj("D", BUTTON, (205, 85)),
            demo="The robot arm picks up the purple cube (C) and drops it.")
    instr = REPICK_INSTR.replace("three", "two")
    assert decide("ledger", m, instr)[0] == S("pick", "C", "pick up the correct cube at <> for the first time")
    # the pick hidden from the camera (C's gap, no motion seen), a later swap moves A elsewhere: the
    # transcript chooses C's unexplained gap over A's later move (seed 7 episodes 12 and 20)
    hidden = mem(*[dict(o, events=[]) if o["id"] == "C" else o for o in m["objects"][:3]],
                 cube("A2", "purple", (60, 66), [((1, 146), (60, 66)), ((170, 250), (100, 66))],
                      events=[((147, 168), "moving")]), obj("D", BUTTON, (205, 85)), demo=m["demonstration"])
    assert decide("ledger", hidden, instr)[0][1] == "C"
    no_transcript = dict(hidden, demonstration=None)
    assert decide("ledger", no_transcript, instr)[0][1] == "A2"
    # a memory without motion records keeps the old reading (the gap counts) and trusts the rests
    old = mem(*[{k: v for k, v in o.items() if k != "events"} for o in m["objects"]], demo=m["demonstration"])
    assert decide("ledger", old, instr)[0][1] == "B"


def test_repick_ignores_a_track_that_jumps_to_another_cube_unseen():
    """The failure of seed 0 episode 4 (CPU): three identical blue cubes; the arm reaching for B
    (lifted at 56, dropped in place at 97) hides C, whose track is re-acquired on B's cube at 97
    (never seen on the way) and back on its own at 130; after the demonstration the cubes are
    swapped (all seen moving). C's rest 'elsewhere' at t=24 is a track jump, not a pick: B is."""
    m = mem(cube("A", "blue", (125, 66), [((1, 21), (153, 66)), ((26, 69), (153, 66)), ((85, 197), (153, 66)),
                                            ((242, 250), (125, 66))],
                 events=[((198, 205), "moving"), ((211, 228), "moving"), ((235, 242), "moving")]),
            cube("B", "blue", (153, 66), [((1, 56), (129, 105)), ((97, 147), (127, 105)), ((243, 250), (153, 66))],
                 events=[((57, 76), "moving"), ((79, 97), "moving"), ((148, 155), "moving"), ((161, 170), "moving")]),
            cube("C", "blue", (129, 105), [((1, 24), (125, 66)), ((97, 129), (127, 105)), ((130, 146), (125, 66)),
                                            ((192, 250), (129, 105))],
                 events=[((147, 156), "moving"), ((158, 180), "moving"), ((185, 192), "moving")]),
            obj("D", BUTTON, (49, 83)),
            demo="The robot arm picks up the blue cube (B) and drops it.")
    assert decide("ledger", m, REPICK_INSTR)[0] == S("pick", "B", "pick up the correct cube at <> for the first time")
    # the same rests without motion records: the old reading (C left its rest first) stands
    old = mem(*[{k: v for k, v in o.items() if k != "events"} for o in m["objects"]], demo=None)
    assert decide("ledger", old, REPICK_INSTR)[0][1] == "C"


PB_T = {"B": (80, 100), "C": (130, 100), "D": (180, 100)}
# A is placed on C (t=60-100), the button E is pressed at t=120, A is placed on B (t=160-200).
# The transcript says D both times (wrong); its press paragraph gives the tick.
PB_DEMO = ("The robot arm picks up the green cube (A) and places it on top of the target (D). Then the robot arm presses "
           "the button (E). Finally, the robot arm picks up the green cube (A) and places it on top of the target (D)."
           "\n\nPress timing, answered separately: Press 1: The button (E) is pressed at tick 120. Immediately before "
           "it, the green cube (A) was placed on the target (D) (tick 60). Immediately after it, the green cube (A) is "
           "placed on the target (D) (tick 160).")


def pb_mem(demo=PB_DEMO, swap_bd=False):
    a = cube("A", "green", (80, 101), [((1, 40), (130, 180)), ((60, 100), (131, 101)), ((160, 200), (80, 101))])
    ts = []
    for i, p in PB_T.items():
        if swap_bd and i in "BD":
            q = PB_T["D" if i == "B" else "B"]
            ts.append(obj(i, TARGET, q, [((1, 210), p), ((230, 300), q)]))
        else:
            ts.append(obj(i, TARGET, p, [((1, 300), p)]))
    return mem(a, *ts, obj("E", BUTTON, (200, 160)), demo=demo)


@pytest.mark.parametrize("when,target", [("after", "B"), ("before", "C")])
@pytest.mark.parametrize("demo", [PB_DEMO, PB_DEMO.split("\n\n")[0], None], ids=["tick", "order", "none"])
def test_place_button_before_or_after_the_press(when, target, demo):
    instr = f"watch the video carefully, then place the green cube on the target right {when} the button was pressed"
    assert decide("ledger", pb_mem(demo), instr) == [
        S("pick", "A", "pick up the green cube at <> for the first time"),
        S("place", target, "place the cube onto the correct target at <>")]


def test_place_button_targets_swapped_after_the_demo_and_held_cube():
    instr = "watch the video carefully, then place the green cube on the target right after the button was pressed"
    comp = [done("pick", "A", "pick up the green cube at <> for the first time", 260)]
    rem = steps(("place", "B", "place the cube onto the correct target at <>"))
    # B now stands where D was; the placement rest is matched against B's rest at that time
    assert decide("ledger", pb_mem(swap_bd=True), instr, comp, rem, "A") == [
        S("place", "B", "place the cube onto the correct target at <>")]
    assert decide("tracker-only", pb_mem(), instr)[1][1] == "B"  # a guess: the first target


PO_DEMO = ("The robot arm picks up the red cube (A) and places it on top of the target (B). Then the robot arm picks up "
           "the red cube (A) and places it on top of the target (B). Then the robot arm presses the button (F). Finally, "
           "the robot arm picks up the red cube (A) and places it on top of the target (E).")


def po_mem():
    t = {"B": (60, 90), "C": (110, 90), "D": (160, 90), "E": (210, 90)}
    a = cube("A", "red", (110, 91), [((1, 40), (130, 180)), ((70, 100), (160, 91)), ((130, 160), (60, 91)),
                                     ((165, 170), (60, 92)), ((190, 230), (110, 91))])
    return mem(a, *[obj(i, TARGET, p, [((1, 300), p)]) for i, p in t.items()], obj("F", BUTTON, (230, 160)), demo=PO_DEMO)


@pytest.mark.parametrize("nth,target", [("first", "D"), ("second", "B"), ("third", "C"), ("last", "C")])
def test_place_order_nth_target_from_co_location(nth, target):
    instr = f"watch the video carefully, then place the red cube on the {nth} target it was previously placed on"
    assert decide("ledger", po_mem(), instr) == [
        S("pick", "A", "pick up the red cube at <> for the first time"),
        S("place", target, "place the cube onto the correct target at <>")]


def test_place_order_mid_episode_and_done():
    instr = "watch the video carefully, then place the red cube on the first target it was previously placed on"
    comp = [done("pick", "A", "pick up the red cube at <> for the first time", 300)]
    assert decide("ledger", po_mem(), instr, comp, [], "A") == [S("place", "D", "place the cube onto the correct target at <>")]
    comp.append(done("place", "D", "place the cube onto the correct target at <>", 360))
    assert decide("ledger", po_mem(), instr, comp, [], None) == []


def test_transcript_parser_reads_event_order_and_press_tick():
    t = parse_transcript(PB_DEMO)
    assert [(e.kind, e.letters) for e in t.events] == [
        ("pick", ("A",)), ("place", ("D",)), ("press", ("E",)), ("pick", ("A",)), ("place", ("D",))]
    assert t.press_tick() == 120 and t.has_press()
    t = parse_transcript(REPICK_DEMO)
    assert [e.kind for e in t.events] == ["pick", "place", "swap"] and not t.has_press()
    assert parse_transcript(None).empty


def test_transcript_of_the_ledger_captioner_is_read():
    from ledger_jax.ledger.transcript import narrate
    objs = {"A": "green cube (small green cube)", "B": TARGET, "C": TARGET, "E": BUTTON}
    ev = [{"t": 40, "kind": "grasp", "obj": "A"}, {"t": 60, "kind": "place", "obj": "A", "onto": "C"},
          {"t": 120, "kind": "press", "obj": "E"}, {"t": 140, "kind": "grasp", "obj": "A"},
          {"t": 160, "kind": "place", "obj": "A", "onto": "B"}]
    t = parse_transcript(narrate(ev, objs))
    assert [(e.kind, e.letters) for e in t.events] == [
        ("pick", ("A",)), ("place", ("C",)), ("press", ("E",)), ("pick", ("A",)), ("place", ("B",))]
    assert t.press_tick() == 120


def test_format_memory_matches_the_ledger_layout():
    from ledger_jax.ledger.memory import memory_text
    from ledger_jax.planner import format_memory
    for m in (REPICK_MEM, pb_mem(), BIN_MEM, _appendix_memory()):
        assert format_memory(m) == memory_text(m)


def test_batch_of_mixed_decisions_in_one_call():
    ps = [build_prompt(BIN_MEM, [], None, None, BIN_INSTR), build_prompt(REPICK_MEM, [], None, None, REPICK_INSTR),
          "not a prompt"]
    ds = [Decision(i, p, ["A", "B", "C", "D", "E", "F"], None) for i, p in enumerate(ps)]
    rs = make_planner("ledger").decide_batch_sync(ds)
    assert [r.episode_id for r in rs] == [0, 1, 2]
    assert [r.status for r in rs] == ["ok", "ok", "planner_error"] and "MEMORY" in rs[2].errors[0]


# Every instruction of the paper's table (colours/counts varied) on random memories: the rule
# planners always produce a plan that passes the strict validator (never invalid_plan).
PAPER_INSTRUCTIONS = [BIN_INSTR, PX_INSTR, SWAP_INSTR, HL_INSTR, REPICK_INSTR,
                      "put one red cube into the bin, then press the button to stop",
                      "watch the video carefully, then pick up the container hiding the green cube",
                      "first press the button, then pick up the container hiding the red cube",
                      "first press both buttons on the table, then pick up the container hiding the blue cube, finally "
                      "pick up another container hiding the green cube",
                      "watch the video carefully, then place the green cube on the target right after the button was pressed",
                      "watch the video carefully, then place the red cube on the first target it was previously placed on",
                      "press the button to stop the cube just as it reaches the target for the fourth time"]


def _random_memory(draw, st):
    kinds = ["red cube (small red cube)", "green cube (small green cube)", "blue cube (small blue cube)", TARGET,
             BUTTON, "bin (board with a hole)", "container (grey container)"]
    n = draw(st.integers(1, 7))
    xy = st.tuples(st.floats(0, 256, allow_nan=False), st.floats(0, 256, allow_nan=False))
    objs = []
    for k in range(n):
        rests, t = [], 1
        for _ in range(draw(st.integers(0, 3))):
            s = t + draw(st.integers(0, 30))
            e = s + draw(st.integers(0, 40))
            rests.append(((s, e), draw(xy)))
            t = e + 1
        ev = [((10, 100), "highlighted")] if draw(st.booleans()) else None
        objs.append(obj("ABCDEFG"[k], draw(st.sampled_from(kinds)), draw(xy), rests,
                        covered=draw(st.one_of(st.none(), st.integers(1, 50))), events=ev))
    demo = draw(st.sampled_from([None, PB_DEMO, REPICK_DEMO, PO_DEMO]))
    return mem(*objs, demo=demo)


def test_rule_plans_always_validate():
    from hypothesis import given, settings, strategies as st

    @settings(max_examples=80, deadline=None)
    @given(st.data())
    def run(data):
        m = _random_memory(data.draw, st)
        ids = [o["id"] for o in m["objects"]]
        instr = data.draw(st.sampled_from(PAPER_INSTRUCTIONS))
        held = data.draw(st.one_of(st.none(), st.sampled_from(ids)))
        prompt = build_prompt(m, [], None, held, instr)
        for name in ("ledger", "tracker-only"):
            (r,) = make_planner(name).decide_batch_sync([Decision(0, prompt, ids, held)])
            assert r.status == "ok", (r.errors, r.replies)
    run()
