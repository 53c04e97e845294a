"""End to end: ``ledger_jax.sweep`` on a real task (CPU physics), resume, interrupt, batch-size invariance.

One demonstration task (VideoUnmask: demo -> transcript -> ledger planner -> scripted pick),
a few episodes, so the whole file compiles each batch size once. Compiling a runner costs more than
its episodes on CI's 2 cores (about 40-65 s against 5 s an episode), so the tests reuse the module
run's runner (batch 2, one video: ``harness.run_task`` caches runners in-process by task, batch, ...)
wherever the batch is not what they test: the resume asks for two more episodes (batch 2, not 1), and
the resume of the killed subprocess's sweep runs at batch 2 (the subprocess itself ran batch 1).
"""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from ledger_jax import config as C
from ledger_jax import results as R
from ledger_jax import sweep

TASK = "VideoUnmask"


def _cfg(out, **kw):
    base = dict(tasks=(TASK,), episodes=3, seeds=(7,), batch=2, backend="cpu", out=str(out), videos=1)
    base.update(kw)
    return C.SweepConfig(**base)


def _key(r):
    return (r["seed"], r["index"], r["status"], r["reason"], r["steps"], r["demo_steps"],
            tuple(d.get("subgoal") for d in r["decisions"]))


_ENV = []


def _env():
    if not _ENV:
        import envs
        _ENV.append(envs.make(TASK, backend="cpu"))
    return _ENV[0]


def _named_cube(rec):
    """Slot of the cube the instruction names (VideoUnmask's first pick)."""
    import numpy as np
    task = _env().task
    ep = task.episode(rec["split"], rec["seed"], rec["index"])
    return int(task.slots("cube")[int(np.asarray(ep.p["target_cube"])[0])])


def _picked_cube(rec):
    """Slot of the cube nearest (in the front image) to where the first pick was grounded (its filled
    subgoal; the episode succeeds on the lift, before that step's boundary is confirmed); the cubes
    stay where they are in VideoUnmask, 11 cm apart, and their containers come straight down."""
    import re

    import numpy as np
    env = _env()
    ep = env.task.episode(rec["split"], rec["seed"], rec["index"])
    s = env.reset(ep, demo=False)
    picks = [d for d in rec["decisions"] if d.get("subgoal", "").startswith("pick up the container at <")]
    y, x = map(int, re.search(r"<(\d+), (\d+)>", picks[0]["subgoal"]).groups())
    cubes = [int(c) for c in env.task.slots("cube") if bool(ep.obj_active[int(c)])]
    d = [np.linalg.norm(np.asarray(env.pixel_of(s, c)) - [y, x]) for c in cubes]
    assert min(d) < 15, d
    return cubes[int(np.argmin(d))]


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "run"
    res = sweep.run(_cfg(out), progress=False)
    return out, res


def test_outputs_are_consistent(first_run):
    out, res = first_run
    recs = R.read_episodes(str(out / "episodes.jsonl"))
    assert len(recs) == 3 and sorted(r["index"] for r in recs) == [0, 1, 2]
    on_disk = json.load(open(out / "results.json"))
    t = on_disk["tasks"][TASK]
    assert t["episodes"] == 3
    # successes with a privileged part running (R.is_assisted) count apart, in assisted_rate
    assert t["success_rate"] == pytest.approx(sum(r["status"] == "success" and not R.is_assisted(r) for r in recs) / 3)
    assert t["success_rate"] + t["assisted_rate"] == pytest.approx(sum(r["status"] == "success" for r in recs) / 3)
    assert on_disk["suites"]["Permanence"] == pytest.approx(t["success_rate"])
    assert on_disk["metadata"]["config"]["planner"] == "ledger"
    tm = on_disk["metadata"]["timing"][TASK]           # where the wall time went
    assert tm["episodes"] == 3 and tm["chunks"] > 0 and "interrupted" not in tm
    assert tm["device_s"] > 0 and tm["host_s"] >= 0
    assert tm["device_s"] + tm["host_s"] == pytest.approx(tm["steady_s"], abs=0.01)
    assert tm["plan_wait_slot_steps"] == 0      # the ledger planner's plans are applied before the next chunk
    for r in recs:
        assert r["demo_steps"] > 0                      # the demonstration was played first
        assert r["decisions"], "every episode starts with a decision"
        d0 = r["decisions"][0]
        assert len(d0["prompt_sha"]) == 16 and d0["status"] == "ok"
        # The ledger planner grounds a container pick at a live <y, x>.
        assert d0["subgoal"].startswith("pick up the container at <")
    # Every episode succeeds: the task fails any lift of another container, so the one lifted is
    # the right one; and the pick was grounded at the named cube's place (nearest of the three).
    assert [r["status"] for r in recs] == ["success"] * 3, [(r["status"], r["reason"]) for r in recs]
    for r in recs:
        assert _picked_cube(r) == _named_cube(r)
    for f in ("table.md", "variance.md", "summary.png"):
        assert os.path.getsize(out / f) > 0
    assert "Video Umsk" in open(out / "table.md").read()
    # --videos 1: the first episode is filmed (annotated front frame + ledger panel), every 2nd step.
    import cv2
    vids = sorted((out / "videos").glob("*.mp4"))
    assert [v.name for v in vids] == [f"{TASK}_seed7_ep0.mp4"]
    cap = cv2.VideoCapture(str(vids[0]))
    n, w = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
    ep0 = [r for r in recs if r["index"] == 0][0]
    assert w == 256 + 320 and abs(n - (ep0["steps"] + ep0["demo_steps"]) / 2) <= 2


def test_resume_runs_only_missing_episodes(first_run):
    out, _ = first_run
    before = {(r["seed"], r["index"]): _key(r) for r in R.read_episodes(str(out / "episodes.jsonl"))}
    lines_before = open(out / "episodes.jsonl").read().count("\n")
    with pytest.raises(C.ConfigError, match="--resume"):
        sweep.run(_cfg(out, episodes=5), progress=False)
    # Two missing episodes fill the batch of 2: the module run's compiled runner is reused (a single
    # missing episode would make the runner's batch 1 and compile a new one).
    sweep.run(_cfg(out, episodes=5, resume=True), progress=False)
    recs = R.read_episodes(str(out / "episodes.jsonl"))
    assert open(out / "episodes.jsonl").read().count("\n") == lines_before + 2
    after = {(r["seed"], r["index"]): _key(r) for r in recs}
    assert set(after) == set(before) | {(7, 3), (7, 4)}
    for k, v in before.items():
        assert after[k] == v
    assert json.load(open(out / "results.json"))["tasks"][TASK]["episodes"] == 5


def test_results_do_not_depend_on_batch_size(first_run, tmp_path):
    out, _ = first_run
    ref = {(r["seed"], r["index"]): _key(r) for r in R.read_episodes(str(out / "episodes.jsonl"))
           if r["index"] < 3}
    sweep.run(_cfg(tmp_path / "b3", batch=3), progress=False)
    got = {(r["seed"], r["index"]): _key(r) for r in R.read_episodes(str(tmp_path / "b3" / "episodes.jsonl"))}
    assert got == ref


def test_plans_applied_late_change_wall_time_not_results(tmp_path, monkeypatch):
    """The rule planner treated as a remote one (its plans applied at the next chunk boundary, the
    waiting episodes frozen meanwhile) gives the same episodes step for step as applying them at
    once, but spends chunks waiting. ButtonUnmask: its episodes reach boundaries out of step."""
    from ledger_jax.planner.backends import LedgerPlanner
    cfg = dict(tasks=("ButtonUnmask",), episodes=3, batch=3, videos=0)
    at_once = sweep.run(_cfg(tmp_path / "now", **cfg), progress=False)
    monkeypatch.setattr(LedgerPlanner, "answers_at_once", False)
    late = sweep.run(_cfg(tmp_path / "late", **cfg), progress=False)
    eps = [{(r["seed"], r["index"]): _key(r) for r in R.read_episodes(str(tmp_path / d / "episodes.jsonl"))}
           for d in ("now", "late")]
    assert len(eps[0]) == 3 and eps[0] == eps[1]
    t_now, t_late = (x["metadata"]["timing"]["ButtonUnmask"] for x in (at_once, late))
    assert t_now["plan_wait_slot_steps"] == 0 < t_late["plan_wait_slot_steps"]
    assert t_now["control_steps"] < t_late["control_steps"]
    # Chunks of a fixed K steps (no early exit): the same episodes again, more control steps.
    from policies.scripted import ScriptedPolicy
    monkeypatch.setattr(LedgerPlanner, "answers_at_once", True)
    monkeypatch.setattr(ScriptedPolicy, "early_exit", False)    # (part of the policy's key: a new runner)
    fixed = sweep.run(_cfg(tmp_path / "fixed", **cfg), progress=False)
    assert {(r["seed"], r["index"]): _key(r) for r in R.read_episodes(str(tmp_path / "fixed" / "episodes.jsonl"))} == eps[0]
    t_fixed = fixed["metadata"]["timing"]["ButtonUnmask"]
    assert t_now["control_steps"] < t_fixed["control_steps"] and t_fixed["control_steps"] % 25 == 0
    assert t_now["chunks"] > t_fixed["chunks"]


def test_kill_keeps_finished_episodes_and_files_whole(tmp_path, first_run):
    # ``first_run`` is requested so that the subprocess (batch 2, one video: the module run's settings)
    # finds the module run's programs in the session's caches (traced programs and XLA's) and the
    # in-process resume below reuses its compiled runner, instead of compiling a runner for batch 1.
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "ledger_jax.sweep", "--tasks", TASK, "--episodes", "4", "--batch", "2",
           "--videos", "1", "--backend", "cpu", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    ep = out / "episodes.jsonl"
    deadline = time.time() + 900
    while time.time() < deadline and proc.poll() is None:
        if ep.exists() and ep.read_text().count("\n") >= 1:
            break
        time.sleep(1)
    assert proc.poll() is None, proc.stdout.read().decode()[-2000:]
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=300)
    log = proc.stdout.read().decode()
    assert proc.returncode == 130, log[-2000:]
    assert "interrupted" in log
    recs = R.read_episodes(str(ep))
    assert 1 <= len(recs) < 4
    res = json.load(open(out / "results.json"))            # whole, parseable, and matches the log
    assert res["tasks"][TASK]["episodes"] == len(recs)
    tm = res["metadata"]["timing"][TASK]                   # the stopped task's timing is kept too
    assert tm["interrupted"] is True and tm["episodes"] == len(recs) and tm["chunks"] > 0
    # Resume finishes the rest without redoing what was kept.
    kept = {(r["seed"], r["index"]) for r in recs}
    sweep.run(_cfg(out, episodes=4, resume=True), progress=False)
    recs2 = R.read_episodes(str(ep))
    assert sorted(r["index"] for r in recs2) == [0, 1, 2, 3]
    assert kept <= {(r["seed"], r["index"]) for r in recs2}


def test_bad_inputs_are_named():
    with pytest.raises(C.ConfigError, match=r"unknown task 'VideoUnmsk'.*did you mean 'VideoUnmask'"):
        sweep.run(_cfg("/tmp/never", tasks=("VideoUnmsk",)), progress=False)
    with pytest.raises(C.ConfigError, match=r"planner.*unknown planner 'ledgr'"):
        sweep.run(_cfg("/tmp/never", planner="ledgr"), progress=False)
    with pytest.raises(C.ConfigError, match=r"policy.*unknown policy 'scripte'"):
        sweep.run(_cfg("/tmp/never", policy="scripte"), progress=False)
    with pytest.raises(SystemExit):  # argparse names the flag
        sweep.main(["--episodes", "zero"])


def test_llm_planner_through_the_sweep_on_loopback(tmp_path, monkeypatch):
    """--planner openai against a real HTTP server on 127.0.0.1 (answering with the ledger rules): the
    harness sends the prompt text and the annotated front frame, and the plan drives the episode."""
    import base64

    import numpy as np
    from llm_server import FakeLLMServer

    server = FakeLLMServer().start()
    try:
        monkeypatch.setenv("OPENAI_API_KEY", "test-key")
        # Two episodes in a batch of 2 with one video, as the module run: its XLA programs are reused
        # from the compile cache (the planner changes no device program).
        res = sweep.run(_cfg(tmp_path / "llm", episodes=2, planner="openai", planner_model="fake-model",
                             planner_base_url=server.openai_url), progress=False)
        assert server.requests, "no request reached the server"
        body = server.requests[0]["body"]
        content = [p for m in body["messages"] if m["role"] == "user" for p in (m["content"] if isinstance(
            m["content"], list) else [{"type": "text", "text": m["content"]}])]
        texts = [p["text"] for p in content if p.get("type") == "text"]
        images = [p["image_url"]["url"] for p in content if p.get("type") == "image_url"]
        assert any(t.startswith("MEMORY:") for t in texts)
        assert images and images[0].startswith("data:image/png;base64,")
        import cv2
        img = cv2.imdecode(np.frombuffer(base64.b64decode(images[0].split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (256, 256, 3) and img.std() > 5          # a real rendered frame
        recs = R.read_episodes(str(tmp_path / "llm" / "episodes.jsonl"))
        assert len(recs) == 2
        for rec in recs:
            assert rec["decisions"][0]["status"] == "ok" and rec["llm_requests"] >= 1
            assert rec["decisions"][0]["subgoal"].startswith("pick up the container at <")
        assert res["tasks"][TASK]["episodes"] == 2
    finally:
        server.stop()
