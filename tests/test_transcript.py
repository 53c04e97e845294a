"""The event-log transcript: order, wording, press timing, error injection, adapters."""
import numpy as np
import pytest

from ledger_jax.ledger.transcript import (PRESS_HEADER, Captioner, Demonstration, EventLogCaptioner,
                                          VideoVLMCaptioner, inject_errors, transcribe, validate_events)

OBJS = {"A": "red cube (small red cube)", "B": "red cube (small red cube)", "C": "green cube (small green cube)",
        "D": "purple target (flat purple target)", "E": "button (round red button)"}
EVENTS = [{"t": 5, "kind": "grasp", "obj": "A"}, {"t": 20, "kind": "place", "obj": "A", "onto": "D"},
          {"t": 40, "kind": "press", "obj": "E"}, {"t": 50, "kind": "grasp", "obj": "C"},
          {"t": 60, "kind": "place", "obj": "C", "onto": "D"}, {"t": 70, "kind": "swap", "obj": "A", "onto": "B"}]


def test_account_in_order_with_letters():
    text = EventLogCaptioner().caption(Demonstration(OBJS, EVENTS))
    account, press = text.split("\n\n")
    assert account == ("The robot arm picks up the red cube (A) and places it on top of the purple target (D). "
                       "Then the robot arm presses the button (E). Then the robot arm picks up the green cube (C) "
                       "and places it on top of the purple target (D). Finally, the red cube (A) and the red cube "
                       "(B) exchange places.")
    assert press == (f"{PRESS_HEADER} Press 1: The button (E) is pressed at tick 40. Immediately before it, the "
                     "red cube (A) was placed on the purple target (D) (tick 20). Immediately after it, the green "
                     "cube (C) is placed on the purple target (D) (tick 60).")


def test_drop_and_events_from_the_simulator_kinds():
    ev = [{"t": 3, "kind": "grasp", "obj": "C"}, {"t": 9, "kind": "drop", "obj": "C", "onto": None},
          {"t": 12, "kind": "lower", "obj": "A", "onto": None}]
    account = EventLogCaptioner().caption(Demonstration(OBJS, ev)).split("\n\n")[0]
    assert account == "The robot arm picks up the green cube (C) and drops it. Then the red cube (A) is lowered."


def test_no_press_and_no_events():
    text = EventLogCaptioner().caption(Demonstration(OBJS, EVENTS[:2]))
    assert text.split("\n\n")[1].startswith(PRESS_HEADER + " There is no pressing action")
    assert EventLogCaptioner().caption(Demonstration(OBJS, [])).startswith("The demonstration shows no robot actions.")
    assert transcribe(None) is None


def test_error_injection_confuses_identical_objects():
    clean = validate_events(EVENTS, OBJS)
    assert inject_errors(clean, OBJS, 0.0) == clean
    wrong = inject_errors(clean, OBJS, 1.0, seed=3)
    # A and B are both "red cube": every mention of one becomes the other; others change to anything else
    for c, w in zip(clean, wrong):
        for f in ("obj", "onto"):
            if c.get(f) in ("A", "B"):
                assert w[f] == {"A": "B", "B": "A"}[c[f]]
            elif c.get(f) is not None:
                assert w[f] != c[f]
    # rate ~ fraction of fields changed
    many = [{"t": t, "kind": "grasp", "obj": "C"} for t in range(2000)]
    changed = np.mean([e["obj"] != "C" for e in inject_errors(many, OBJS, 0.25, seed=1)])
    assert 0.21 < changed < 0.29
    assert EventLogCaptioner(error_rate=1.0, seed=3).caption(Demonstration(OBJS, EVENTS)) != \
        EventLogCaptioner().caption(Demonstration(OBJS, EVENTS))


def test_bad_events_name_the_field():
    with pytest.raises(ValueError, match=r"events\[0\].kind.*'grasp'"):
        validate_events([{"t": 1, "kind": "grasps", "obj": "A"}], OBJS)
    with pytest.raises(ValueError, match=r"events\[0\].onto"):
        validate_events([{"t": 1, "kind": "place", "obj": "A", "onto": "Z"}], OBJS)
    with pytest.raises(ValueError, match=r"events\[1\].t"):
        validate_events([{"t": 5, "kind": "grasp", "obj": "A"}, {"t": 4, "kind": "grasp", "obj": "A"}], OBJS)
    with pytest.raises(ValueError, match="rate"):
        inject_errors(EVENTS, OBJS, 1.5)


def test_video_vlm_adapter():
    seen = []

    def fake_vlm(frames, prompt):
        seen.append((frames.shape, prompt))
        return "press answer" if "pressed" in prompt else "account answer"

    cap = VideoVLMCaptioner(fake_vlm, max_frames=8)
    assert isinstance(cap, Captioner) and isinstance(EventLogCaptioner(), Captioner)
    frames = np.zeros((100, 4, 4, 3), np.uint8)
    assert transcribe(Demonstration(OBJS, frames=frames), cap) == f"account answer\n\n{PRESS_HEADER} press answer"
    assert seen[0][0] == (8, 4, 4, 3) and "A = red cube" in seen[0][1]
    with pytest.raises(ValueError, match="frames"):
        cap.caption(Demonstration(OBJS))
