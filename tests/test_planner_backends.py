"""Registry, oracle backend, decision-loop names and the one-prompt CLI."""
import json
import subprocess
import sys

import pytest

from llm_server import API_KEY, Behaviour, FakeLLMServer
from ledger_jax.planner import (DECISION_LOOPS, PLANNERS, Decision, Step, check_decision_loop, make_planner)
from ledger_jax.planner.__main__ import main
from test_planner_prompt import APPENDIX_PROMPT


def test_registry_names_and_helpful_errors():
    assert set(PLANNERS) == {"ledger", "tracker-only", "none", "oracle", "openai", "anthropic"}
    from ledger_jax.planner import planner_label
    assert [planner_label(n) for n in ("ledger", "tracker-only", "none", "oracle", "openai", "mine")] == \
        ["Ledger", "Tracker", "FrameSamp", "Oracle", "openai", "mine"]
    assert [n for n, c in PLANNERS.items() if c.takes_options] == ["openai", "anthropic"]
    assert [n for n, c in PLANNERS.items() if c.needs_oracle] == ["oracle"]
    assert [n for n, c in PLANNERS.items() if c.never_grounds] == ["none"]
    with pytest.raises(KeyError, match=r"unknown planner 'leger'; valid: ledger, "):
        make_planner("leger")
    with pytest.raises(KeyError, match=r"valid: tracker-only"):
        make_planner("tracker_only")
    with pytest.raises(TypeError, match="takes no options"):
        make_planner("ledger", model="x")


def test_none_never_grounds():
    """``none`` (the FrameSamp row): the empty plan for every decision, counted, no LLM request."""
    from ledger_jax.planner import Accounting
    p = make_planner("none")
    assert p.never_grounds and p.answers_at_once and not make_planner("ledger").never_grounds
    acc = Accounting()
    rs = p.decide_batch_sync([Decision(i, APPENDIX_PROMPT, ["A", "B", "C"], None, accounting=acc) for i in range(3)])
    assert [(r.episode_id, r.status, r.steps) for r in rs] == [(0, "ok", []), (1, "ok", []), (2, "ok", [])]
    assert (acc.decisions, acc.calls) == (3, 0)
    with pytest.raises(TypeError, match="takes no options"):
        make_planner("none", model="x")


def test_decision_loop_names():
    assert set(DECISION_LOOPS) == {"once", "redecide", "carry"}
    assert check_decision_loop("carry") == "carry"
    with pytest.raises(ValueError, match="closest: 'redecide'"):
        check_decision_loop("re-decide")


def test_oracle_returns_the_ground_truth_steps():
    gt = [Step("pick", "B", "pick up the container at <> that hides the green cube", "grasp"),
          {"subgoal": "put down the container", "obj": "B"}]
    (r,) = make_planner("oracle").decide_batch_sync([Decision(3, APPENDIX_PROMPT, ["A", "B", "C"], None, oracle_steps=gt)])
    assert r.status == "ok" and r.steps[0] == gt[0]
    assert (r.steps[1].action, r.steps[1].event) == ("put down", "release")
    with pytest.raises(ValueError, match="oracle_steps"):
        make_planner("oracle").decide_batch_sync([Decision(4, APPENDIX_PROMPT, ["A"], None)])


def test_decision_errors_name_the_field():
    import numpy as np
    with pytest.raises(ValueError, match="prompt"):
        Decision(0, "", ["A"])
    with pytest.raises(ValueError, match="image"):
        Decision(0, "x", ["A"], image=np.zeros((4, 4), np.float32))


def test_cli_prints_reply_then_plan_json(tmp_path):
    f = tmp_path / "prompt.txt"
    f.write_text(APPENDIX_PROMPT)
    out = subprocess.run([sys.executable, "-m", "ledger_jax.planner", "--planner", "ledger", "--prompt-file", str(f)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert "referents: B" in out.stdout
    assert json.loads(lines[-1]) == {"steps": [{"action": "pick", "obj": "B",
                                                "subgoal": "pick up the container at <> that hides the green cube"}]}


def test_cli_invalid_plan_exits_non_zero(tmp_path, capsys):
    f = tmp_path / "prompt.txt"
    f.write_text(APPENDIX_PROMPT)
    s = FakeLLMServer(default=Behaviour(reply='{"steps": [{"action": "pick", "obj": "Q", "subgoal": "pick up the first red cube at <>"}]}'))
    s.start()
    try:
        rc = main(["--planner", "openai", "--prompt-file", str(f), "--option", f"base_url={s.openai_url}",
                   "--option", f"api_key={API_KEY}", "--option", "max_reprompts=1", "--option", "backoff_s=0"])
    finally:
        s.stop()
    cap = capsys.readouterr()
    assert rc == 1 and "invalid_plan" in cap.err and "'Q' is not a tracked id" in cap.err
    assert cap.out.count("--- reply") == 2 and len(s.requests) == 2


def test_cli_bad_arguments(tmp_path, capsys):
    assert main(["--planner", "nope", "--prompt-file", "x"]) == 2
    assert "unknown planner" in capsys.readouterr().err
    f = tmp_path / "p.txt"
    f.write_text("hello")
    assert main(["--prompt-file", str(f)]) == 2
    assert "MEMORY" in capsys.readouterr().err


def test_async_planner_loop_closes_cleanly():
    """The harness's planner loop (host thread): ``close`` cancels a batch still waiting and lets a
    worker thread of the loop's default executor finish before the loop is closed (a thread
    finishing after ``loop.close`` would call into a closed loop: 'Event loop is closed')."""
    import asyncio
    import concurrent.futures
    import threading
    import time

    from ledger_jax.harness.planning import AsyncPlanner
    done = threading.Event()

    class Slow:
        async def decide_batch(self, decisions):
            if decisions == ["executor"]:   # a blocking call in the default executor, as getaddrinfo runs
                loop = asyncio.get_running_loop()
                return await loop.run_in_executor(None, lambda: (time.sleep(0.3), done.set()))
            await asyncio.sleep(60)

    ap = AsyncPlanner(Slow())
    stuck, blocking = ap.submit(["stuck"]), ap.submit(["executor"])
    time.sleep(0.05)
    ap.close()
    assert ap.loop.is_closed() and not ap.thread.is_alive()
    assert done.is_set()                     # the executor's thread ran to its end before the close
    with pytest.raises(concurrent.futures.CancelledError):
        stuck.result(timeout=1)
    assert blocking.cancelled()               # cancelled while its executor thread was still running
