"""The event-log transcript: order, wording, press timing, error injection, adapters."""
import numpy as np
import pytest

from ledger_jax.ledger.transcript import (ERROR_KINDS, PRESS_HEADER, Captioner, Demonstration, EventLogCaptioner,
                                          OpenAICompatibleVLM, VideoVLMCaptioner, episode_seed, inject_errors,
                                          letters_by_position, transcribe, validate_events)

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
    wrong = inject_errors(clean, OBJS, 1.0, seed=3, kinds=("wrong_letter",))
    # A and B are both "red cube": every mention of one becomes the other; others change to anything else
    for c, w in zip(clean, wrong):
        for f in ("obj", "onto"):
            if c.get(f) in ("A", "B"):
                assert w[f] == {"A": "B", "B": "A"}[c[f]]
            elif c.get(f) is not None:
                assert w[f] != c[f]
    # rate ~ fraction of fields changed
    many = [{"t": t, "kind": "grasp", "obj": "C"} for t in range(2000)]
    changed = np.mean([e["obj"] != "C" for e in inject_errors(many, OBJS, 0.25, seed=1, kinds=("wrong_letter",))])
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
    with pytest.raises(ValueError, match="transcript_error_rate"):
        EventLogCaptioner(error_rate=-0.1)
    with pytest.raises(ValueError, match="'missed_press'"):
        inject_errors(EVENTS, OBJS, 0.1, kinds=("missed_presses",))


def _long_log(n):
    """n distinct events (tick, object and kind tell them apart), every third a press."""
    kinds = ("grasp", "place", "press")
    return [{"t": t, "kind": kinds[t % 3], "obj": "ABCDE"[t % 5], "onto": None} for t in range(n)]


def test_error_kinds_at_their_rates_seeded_per_episode():
    log = _long_log(3000)
    r = 0.2
    errors = []
    out = inject_errors(log, OBJS, r, seed=11, log=errors)
    n_kind = {k: sum(e["kind"] == k for e in errors) for k in ERROR_KINDS}
    presses = sum(e["kind"] == "press" for e in log)
    # missed presses: each press left out with probability r
    assert 0.16 < n_kind["missed_press"] / presses < 0.24
    assert len(out) == len(log) - n_kind["missed_press"]
    assert sum(e["kind"] == "press" for e in out) == presses - n_kind["missed_press"]
    # wrong letters: each object field (one per event here) changed with probability r
    assert 0.17 < n_kind["wrong_letter"] / len(out) < 0.23
    # swapped order: each event not already swapped is exchanged with the next with probability r
    draws = len(out) - 1 - n_kind["swapped_order"]
    assert 0.17 < n_kind["swapped_order"] / draws < 0.23
    ticks = [e["t"] for e in out]
    assert ticks == sorted(ticks)                       # ticks stay in order, contents move
    # the log says what happened: each swapped pair is two neighbours' contents exchanged, the rest unmoved
    swaps = []
    only_swaps = inject_errors(log, OBJS, r, seed=11, kinds=("swapped_order",), log=swaps)
    what = lambda e: (e["kind"], e["obj"])  # noqa: E731
    pairs = {e["index"] for e in swaps} | {e["index"] + 1 for e in swaps}
    assert all(what(only_swaps[i]) == what(log[i + 1]) and what(only_swaps[i + 1]) == what(log[i])
               for i in (e["index"] for e in swaps))
    assert all(what(only_swaps[i]) == what(log[i]) for i in range(len(log)) if i not in pairs)
    # one seed, one answer; the streams are independent: turning a kind off leaves the others as they were
    assert inject_errors(log, OBJS, r, seed=11) == out
    assert inject_errors(log, OBJS, r, seed=12) != out
    no_order = inject_errors(log, OBJS, r, seed=11, kinds=("missed_press", "wrong_letter"))
    assert inject_errors(no_order, OBJS, r, seed=11, kinds=("swapped_order",)) == out
    # per-episode seeds: stable, different per episode, and the captioner reports its errors
    assert episode_seed("VideoRepick", "test", 7, 3) == episode_seed("VideoRepick", "test", 7, 3)
    assert len({episode_seed("VideoRepick", "test", 7, i) for i in range(50)}) == 50
    cap = EventLogCaptioner(error_rate=0.5, seed=episode_seed("VideoRepick", "test", 7, 3))
    text = cap.caption(Demonstration(OBJS, EVENTS))
    assert cap.errors and text == EventLogCaptioner(0.5, cap.seed).caption(Demonstration(OBJS, EVENTS))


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


def test_openai_compatible_vlm_sends_the_frames(monkeypatch):
    from llm_server import API_KEY, Behaviour, FakeLLMServer
    monkeypatch.setenv("OPENAI_API_KEY", API_KEY)
    srv = FakeLLMServer(Behaviour(reply="the robot arm picks up the red cube (A)")).start()
    try:
        vlm = OpenAICompatibleVLM(model="qwen3-vl", base_url=srv.openai_url)
        frames = np.random.default_rng(0).integers(0, 255, (50, 16, 16, 3), dtype=np.uint8)
        cap = VideoVLMCaptioner(vlm, max_frames=6)
        text = cap.caption(Demonstration(OBJS, frames=frames))
        assert text == f"the robot arm picks up the red cube (A)\n\n{PRESS_HEADER} the robot arm picks up the red cube (A)"
        assert len(srv.requests) == 2
        content = srv.requests[0]["body"]["messages"][0]["content"]
        assert content[0]["type"] == "text" and "A = red cube" in content[0]["text"]
        images = [c for c in content if c["type"] == "image_url"]
        assert len(images) == 6 and all(c["image_url"]["url"].startswith("data:image/png;base64,") for c in images)
        import base64

        import cv2
        png = base64.b64decode(images[-1]["image_url"]["url"].split(",", 1)[1])
        last = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        np.testing.assert_array_equal(last, frames[-1])          # the last frame, RGB, unchanged
        with pytest.raises(ValueError, match="frames"):
            vlm(frames[0], "x")
    finally:
        srv.stop()


def test_letters_by_position_name_what_the_tracks_show():
    """Slots become the letters of the tracks drawn nearest to them at the event's tick; a tracker that
    swapped two identities hands the swap on to the transcript."""
    obj_xy = np.array([[[10, 10], [50, 50], [90, 90]]] * 3, np.float32)        # 3 frames, 3 objects
    obj_xy[2, 0] = [60, 10]                                                     # object 0 moved by tick 3
    tracks = np.array([[[11, 10], [50, 52], [200, 200]]] * 3, np.float32)
    tracks[2, 0] = [61, 11]
    valid = np.array([[True, True, False]] * 3)
    ev = [{"t": 1, "kind": "grasp", "obj": 0, "onto": None}, {"t": 2, "kind": "place", "obj": 0, "onto": 1},
          {"t": 2, "kind": "press", "obj": 2, "onto": None}, {"t": 3, "kind": "grasp", "obj": 0, "onto": 2}]
    got = letters_by_position(ev, obj_xy, tracks, valid, ["A", "B", "C"], 12.8)
    assert got == [{"t": 1, "kind": "grasp", "obj": "A", "onto": None}, {"t": 2, "kind": "place", "obj": "A", "onto": "B"},
                   {"t": 3, "kind": "grasp", "obj": "A", "onto": None}]                 # object 2: no track near it
    swapped = tracks[:, [1, 0, 2]]
    assert [e["obj"] for e in letters_by_position(ev, obj_xy, swapped, valid, ["A", "B", "C"], 12.8)] == ["B", "B", "B"]


def test_the_runs_captioner_from_its_settings(monkeypatch):
    """``harness.episodes.make_captioner``: the event log at the run's error rate, seeded per episode,
    or the video VLM through the configured OpenAI-compatible server."""
    from llm_server import API_KEY, Behaviour, FakeLLMServer
    from ledger_jax.harness.episodes import make_captioner
    from ledger_jax.privilege import resolve
    seed = episode_seed("VideoRepick", "test", 7, 3)
    cap = make_captioner(resolve("ledger", "scripted", False, transcript_error_rate=0.5), seed)
    ref = EventLogCaptioner(error_rate=0.5, seed=seed)
    assert cap.caption(Demonstration(OBJS, EVENTS)) == ref.caption(Demonstration(OBJS, EVENTS))
    assert cap.errors == ref.errors and cap.errors                   # the same seeded errors were made
    monkeypatch.setenv("OPENAI_API_KEY", API_KEY)
    srv = FakeLLMServer(Behaviour(reply="the robot arm presses the button (E)")).start()
    try:
        vlm = make_captioner(resolve("ledger", "scripted", False, captioner="vlm", vlm_model="qwen3-vl",
                                     vlm_base_url=srv.openai_url), seed)
        frames = np.zeros((40, 16, 16, 3), np.uint8)
        assert vlm.caption(Demonstration(OBJS, frames=frames)).startswith("the robot arm presses the button (E)")
        assert srv.requests[0]["body"]["model"] == "qwen3-vl"
    finally:
        srv.stop()
