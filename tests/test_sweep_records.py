"""A sweep's episode records do not depend on how it ran: hard kills and batch neighbours (CPU).

Two cheap tasks without a demonstration (PickXtimes, SwingXtimes), the ledger planner on the
simulator's tracks (``perception="oracle"``, see below), batch 1. One uninterrupted in-process sweep (module fixture, 2 tasks x 3 episodes) is the reference
for both tests; its batch-1 runners are reused in-process by the resume.

- Resume after ``SIGKILL`` (no handler runs, unlike SIGTERM's orderly stop): a subprocess sweep of
  the same settings is killed once an episode is on disk; a torn record is appended (what a kill in
  the middle of a write leaves); ``--resume`` then finishes the rest. Every record equals the
  uninterrupted run's, episode by episode, and the file has no unreadable line left.
- Batch independence: the same PickXtimes episodes in batches of 1, 3 and 8 with different
  neighbours (and continuous batching refilling slots) give the same records: status, reason, steps,
  every decision (prompt hash, plan, subgoal, tick) and every completed step. On the simulator's
  tracks, that is: the same episode's body positions differ between batch sizes by float rounding
  (up to 1e-5 m on PickXtimes between batches 1, 3 and 8: the executor's and controller's batched
  arithmetic), which the oracle memory's 0.1-pixel positions never show; the pixel tracker's masks
  turn it into a changed edge pixel on about 1.5% of frames and a track position 0.2 pixels off
  (docs/PERCEPTION.md), so under pixels a decision's prompt may differ between batch sizes.
- Compiling ahead changes nothing: the reference sweep (two tasks) compiles its runners in
  background threads while a task steps (``ledger_jax.compile_ahead``), the single-task sweeps of
  the batch test compile theirs in turn, and their records are compared episode by episode.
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

TASKS = ("PickXtimes", "SwingXtimes")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIMING = {"wall_s", "planner_latency_s"}      # the only fields that may differ between runs


def _cfg(out, **kw):
    base = dict(tasks=TASKS, episodes=3, seeds=(7,), batch=1, backend="cpu", out=str(out), videos=0,
                perception="oracle")
    base.update(kw)
    return C.SweepConfig(**base)


def _records(out):
    recs = R.read_episodes(os.path.join(str(out), "episodes.jsonl"))
    return {R.episode_key(r): {k: v for k, v in r.items() if k not in TIMING} for r in recs}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("records") / "ref"
    res = sweep.run(_cfg(out), progress=False)
    recs = _records(out)
    assert len(recs) == 6
    # Both tasks' programs were compiled ahead, in background threads (ledger_jax.compile_ahead):
    # their runs compiled no closed-loop chunk on the main thread.
    for t in TASKS:
        tm = res["metadata"]["timing"][t]
        assert tm["compile_ahead"]["ahead"] is True and tm["episodes"] == 3
        assert "chunk" not in tm["compile_programs_s"], tm["compile_programs_s"]
    return recs


def test_resume_after_sigkill_equals_an_uninterrupted_run(reference, tmp_path):
    out = tmp_path / "killed"
    ep = out / "episodes.jsonl"
    cmd = [sys.executable, "-m", "ledger_jax.sweep", "--tasks", ",".join(TASKS), "--episodes", "3", "--batch", "1",
           "--backend", "cpu", "--videos", "0", "--perception", "oracle", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, env=dict(os.environ, PYTHONUNBUFFERED="1"), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    deadline = time.time() + 900
    while time.time() < deadline and proc.poll() is None:
        if ep.exists() and ep.read_text().count("\n") >= 1:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.stdout.read().decode()[-2000:]
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    kept = _records(out)
    assert 1 <= len(kept) < 6                                # killed mid-run
    assert all(reference[k] == v for k, v in kept.items())   # what it finished is already right
    # a kill in the middle of a write leaves the start of a record without its newline
    missing = sorted(set(reference) - set(kept))
    torn = json.dumps({**reference[missing[0]], "wall_s": 1.0}, sort_keys=True)
    with open(ep, "a") as f:
        f.write(torn[: len(torn) // 2])
    with pytest.warns(UserWarning, match="unreadable|torn"):
        sweep.run(_cfg(out, resume=True), progress=False)
    assert _records(out) == reference                        # episode by episode
    lines = ep.read_text().splitlines()
    assert len(lines) == 6 and all(json.loads(line) for line in lines)   # the torn line is gone
    res = json.load(open(out / "results.json"))
    assert {t: res["tasks"][t]["episodes"] for t in TASKS} == {t: 3 for t in TASKS}


def test_records_do_not_depend_on_batch_or_neighbours(reference, tmp_path):
    ref = {k: v for k, v in reference.items() if k[0] == "PickXtimes"}          # batch 1: episodes 0-2
    runs = {}
    for batch, offset, n in ((3, 1, 6), (8, 0, 10)):
        # batch 3 over episodes 1-6 (neighbours 2, 3 first, slots refilled as episodes end);
        # batch 8 over episodes 0-9 (eight at once, then two refills)
        sweep.run(_cfg(tmp_path / f"b{batch}", tasks=("PickXtimes",), batch=batch, episodes=n, episode_offset=offset),
                  progress=False)
        runs[batch] = _records(tmp_path / f"b{batch}")
        assert len(runs[batch]) == n
    assert sum(r["status"] == "success" for r in runs[8].values()) >= 5   # episodes that reach the goal
    assert all(len(r["decisions"]) >= 3 for r in runs[8].values())
    for batch, recs in runs.items():
        for k in set(recs) & set(ref):
            assert recs[k] == ref[k], (batch, k)
    for k in set(runs[3]) & set(runs[8]):
        assert runs[3][k] == runs[8][k], k
    assert len(set(runs[3]) & set(runs[8])) == 6 and len(set(runs[8]) & set(ref)) == 3
