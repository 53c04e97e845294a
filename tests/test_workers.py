"""``--workers N`` (``ledger_jax.workers``): a scheduler process and one child process per task.

Real run (one module fixture, CPU physics, 1 episode per task, batch 1): ``sweep.main`` with
``--workers 2`` over PickXtimes, SwingXtimes and StopCube, where the StopCube child is made to
crash at start (injected through ``workers.CHILD_MAIN``: it raises before importing anything). StopCube
and PickXtimes start first (the most expensive by measured seconds per episode); StopCube fails at
once, SwingXtimes takes its worker and runs beside PickXtimes. Meanwhile a
one-process sweep (workers = 1) of PickXtimes runs in a subprocess as the reference: the merged
PickXtimes record must equal it.

Scheduler-only checks (resume, stop) use fake children (a few lines of Python, no JAX) that
append a real record to their part file, so they cost no compile.
"""
import contextlib
import dataclasses
import io
import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from ledger_jax import config as C
from ledger_jax import results as R
from ledger_jax import sweep
from ledger_jax import workers as W

TASKS = ("PickXtimes", "SwingXtimes")
REF = "PickXtimes"      # the one-process reference runs this task only (one compile less on CI's 2 cores)
BAD = "StopCube"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMON = ["--episodes", "1", "--batch", "1", "--backend", "cpu", "--no-progress"]
CRASH = textwrap.dedent(f"""
    import sys
    if {BAD!r} in sys.argv:
        raise RuntimeError("injected worker failure")
    from ledger_jax import sweep
    sys.exit(sweep.main())
""")


def _key(r):
    return (r["task"], r["seed"], r["index"], r["status"], r["reason"], r["steps"], r["demo_steps"],
            tuple((d.get("subgoal"), d.get("status"), d.get("prompt_sha")) for d in r["decisions"]),
            tuple((c["subgoal"], c["obj"], c["t"]) for c in r["completed"]))


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    root = tmp_path_factory.mktemp("workers")
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")
    ref = subprocess.Popen([sys.executable, "-m", "ledger_jax.sweep", "--tasks", REF, *COMMON,
                            "--out", str(root / "ref")], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    err = io.StringIO()
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAX_PLATFORMS", "cpu")
        mp.setattr(W, "CHILD_MAIN", ["-c", CRASH])
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = sweep.main(["--tasks", ",".join(TASKS + (BAD,)), *COMMON, "--workers", "2",
                             "--out", str(root / "w2")])
    log = ref.communicate(timeout=900)[0]
    assert ref.returncode == 0, log[-3000:]
    return {"root": root, "out": root / "w2", "rc": rc, "stderr": err.getvalue(),
            "ref": {R.episode_key(r): r for r in R.read_episodes(str(root / "ref" / "episodes.jsonl"))}}


def test_two_workers_give_the_one_process_records_merged(real):
    out = real["out"]
    merged = R.read_episodes(str(out / "episodes.jsonl"))
    assert sorted(_key(r) for r in merged if r["task"] == REF) == sorted(_key(r) for r in real["ref"].values())
    assert len(real["ref"]) == 1
    assert {r["task"] for r in merged} == set(TASKS) and all(r["steps"] > 100 for r in merged)
    # One part file per task, named by its position in envs.TASKS (the same for any N).
    import envs
    for t in TASKS:
        part = R.read_episodes(str(out / f"episodes.part-{list(envs.TASKS).index(t)}.jsonl"))
        assert [r["task"] for r in part] == [t]
    res = json.load(open(out / "results.json"))
    assert set(res["tasks"]) == set(TASKS) and res["episodes"] == 2
    assert res["suites"]["Counting"] == pytest.approx(sum(r["status"] == "success" for r in merged) / 2)
    table = open(out / "table.md").read()
    assert "Pick Xtimes" in table and "Swing Xtimes" in table
    m = res["metadata"]
    assert m["workers"] == 2 and m["config"]["workers"] == 2 and m["config"]["tasks"] == list(TASKS + (BAD,))
    assert m["throughput"]["episodes"] == 2 and m["throughput"]["wall_s"] > 0
    assert set(m["timing"]) == set(TASKS)                 # the children's per-task timing
    # Each child ran the parent's config: only its task, workers and resume differ.
    same = lambda c: {k: v for k, v in c.items() if k not in ("tasks", "workers", "resume")}
    child = json.load(open(out / "meta.part-1.json"))["config"]
    assert same(child) == same(m["config"]) and (child["tasks"], child["workers"]) == (["PickXtimes"], 1)
    for t in TASKS:
        assert m["timing"][t]["episodes"] == 1 and m["timing"][t]["chunks"] > 0
    runs = {r["task"]: r for r in m["worker_runs"]}
    assert [runs[t]["status"] for t in TASKS] == ["ok", "ok"] and all(runs[t]["episodes"] == 1 for t in TASKS)
    # The children's traced-program caches, summed: each child traced and stored its task's programs.
    assert m["export_cache"]["dir"] and m["export_cache"]["exported"] > 0 and m["export_cache"]["failed"] == 0
    # Longest first by measured seconds per episode: StopCube and PickXtimes start at once, SwingXtimes
    # waits for a free worker (StopCube's crash); PickXtimes and SwingXtimes then run at once.
    import envs
    order = W.schedule({t: [(7, 0)] for t in TASKS + (BAD,)}, envs.TASKS)
    assert order == [BAD, "PickXtimes", "SwingXtimes"]
    first, second, third = (runs[t] for t in order)
    assert second["start_s"] < first["end_s"] and first["start_s"] < second["end_s"]
    assert third["start_s"] >= min(first["end_s"], second["end_s"])
    a, b = runs["PickXtimes"], runs["SwingXtimes"]
    assert b["start_s"] < a["end_s"] and a["start_s"] < b["end_s"]


def test_a_failed_worker_is_reported_and_the_others_merged(real):
    out = real["out"]
    assert real["rc"] == 1
    log = str(out / "logs" / f"{BAD}.log")
    assert f"worker for task {BAD} failed (exit 1); log: {log}" in real["stderr"]
    assert "injected worker failure" in open(log).read()
    run = [r for r in json.load(open(out / "results.json"))["metadata"]["worker_runs"] if r["task"] == BAD]
    assert [(r["status"], r["returncode"], r["episodes"]) for r in run] == [("failed", 1, 0)]
    assert "injected worker failure" not in open(out / "logs" / "PickXtimes.log").read()


# ----------------------------------------------------------------------------- fake children (no JAX)
FAKE = textwrap.dedent("""
    import json, os, signal, sys, time
    argv = sys.argv[1:]
    task, part = argv[argv.index("--tasks") + 1], int(argv[argv.index("--worker-part") + 1])
    out = json.load(open(argv[argv.index("--config") + 1]))["out"]
    stopped = []
    signal.signal(signal.SIGTERM, lambda s, f: stopped.append(s))
    print("MPS_PIPE=" + os.environ.get("CUDA_MPS_PIPE_DIRECTORY", ""))
    rec = json.load(open(os.environ["FAKE_RECORDS"]))[task]
    with open(os.path.join(out, f"episodes.part-{part}.jsonl"), "a") as f:
        f.write(json.dumps(rec) + "\\n")
    if os.environ.get("FAKE_MODE") == "stop":
        if task == os.environ["FAKE_STOPPER"]:   # the stop comes once the other child is ready (its record is written)
            other = os.path.join(out, "episodes.part-" + os.environ["FAKE_OTHER_PART"] + ".jsonl")
            while not (os.path.exists(other) and os.path.getsize(other)):
                time.sleep(0.02)
            os.kill(os.getppid(), signal.SIGTERM)
        t0 = time.time()
        while not stopped and time.time() - t0 < 60:
            time.sleep(0.05)
        print("fake worker got SIGTERM" if stopped else "fake worker never got SIGTERM")
        sys.exit(130)
""")


@pytest.fixture
def fake(real, tmp_path, monkeypatch):
    recs = {r["task"]: r for r in R.read_episodes(str(real["out"] / "episodes.jsonl"))}
    recs[BAD] = dict(recs["PickXtimes"], task=BAD)
    path = tmp_path / "records.json"
    path.write_text(json.dumps(recs))
    monkeypatch.setenv("FAKE_RECORDS", str(path))
    monkeypatch.setattr(W, "CHILD_MAIN", ["-c", FAKE])
    return recs


def _cfg(out, **kw):
    return C.SweepConfig(tasks=TASKS + (BAD,), episodes=1, batch=1, backend="cpu", out=str(out), **kw)


def test_resume_starts_only_the_tasks_left(real, fake, tmp_path):
    """A directory whose part files hold PickXtimes and StopCube: a resume with another N starts
    only SwingXtimes; a second resume starts nothing; the merge keeps every record once."""
    out = tmp_path / "resume"
    out.mkdir()
    for t, p in (("PickXtimes", 1), (BAD, 3)):
        R.append_episode(str(out / f"episodes.part-{p}.jsonl"), fake[t])
    with pytest.raises(C.ConfigError, match="field 'out'.*--resume"):
        W.run(_cfg(out, workers=3), progress=False)
    res = W.run(_cfg(out, workers=3, resume=True), progress=False)
    assert sorted(os.listdir(out / "logs")) == ["SwingXtimes.log", "worker-config.json"]
    assert [r["task"] for r in res["metadata"]["worker_runs"]] == ["SwingXtimes"]
    merged = R.read_episodes(str(out / "episodes.jsonl"))
    assert sorted(_key(r) for r in merged) == sorted(_key(fake[t]) for t in TASKS + (BAD,))
    res = W.run(_cfg(out, workers=2, resume=True), progress=False)
    assert res["metadata"]["worker_runs"] == [] and res["episodes"] == 3


def test_stop_forwards_sigterm_waits_and_merges(fake, tmp_path, monkeypatch):
    """SIGTERM to the scheduler (sent by one of its children): the running children get SIGTERM,
    the queued task never starts, what they finished is merged, then KeyboardInterrupt."""
    import envs
    first, second, queued = W.schedule({t: [(7, 0)] for t in TASKS + (BAD,)}, envs.TASKS)
    monkeypatch.setenv("FAKE_MODE", "stop")
    monkeypatch.setenv("FAKE_STOPPER", second)
    monkeypatch.setenv("FAKE_OTHER_PART", str(W.part_index(first, envs.TASKS)))
    out = tmp_path / "stop"
    with pytest.raises(KeyboardInterrupt):
        W.run(_cfg(out, workers=2), progress=False)
    for t in (first, second):
        assert "fake worker got SIGTERM" in open(out / "logs" / f"{t}.log").read()
    assert not (out / "logs" / f"{queued}.log").exists()
    res = json.load(open(out / "results.json"))
    assert set(res["tasks"]) == {first, second}
    assert sorted((r["task"], r["status"]) for r in res["metadata"]["worker_runs"]) == sorted(
        (t, "stopped") for t in (first, second))


FAKE_MPS = textwrap.dedent("""\
    #!{python}
    import json, os, sys
    with open(os.environ["FAKE_MPS_LOG"], "a") as f:
        f.write(json.dumps({{"argv": sys.argv[1:], "stdin": "" if "-d" in sys.argv else sys.stdin.read(),
                            "pipe": os.environ.get("CUDA_MPS_PIPE_DIRECTORY")}}) + "\\n")
""")


def test_workers_on_a_gpu_backend_run_under_a_private_mps_daemon(fake, tmp_path, monkeypatch):
    """mps = 'auto' with a GPU backend and nvidia-cuda-mps-control on PATH (a fake one that logs
    its calls): one daemon is started before the children, every child gets its pipe directory,
    and it is told to quit at the end; metadata.mps says so. On the cpu backend nothing starts."""
    bin_dir, log = tmp_path / "bin", tmp_path / "mps.jsonl"
    bin_dir.mkdir()
    exe = bin_dir / "nvidia-cuda-mps-control"
    exe.write_text(FAKE_MPS.format(python=sys.executable))
    exe.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("FAKE_MPS_LOG", str(log))
    monkeypatch.delenv("CUDA_MPS_PIPE_DIRECTORY", raising=False)
    out = tmp_path / "mps"
    res = W.run(dataclasses.replace(_cfg(out, workers=2), backend="mjx"), progress=False)
    calls = [json.loads(line) for line in log.read_text().splitlines()]
    assert [c["argv"] for c in calls] == [["-d"], []] and calls[1]["stdin"].strip() == "quit"
    pipe = calls[0]["pipe"]
    assert pipe and calls[1]["pipe"] == pipe and not os.path.exists(pipe)      # removed after quit
    for t in TASKS + (BAD,):
        assert f"MPS_PIPE={pipe}" in open(out / "logs" / f"{t}.log").read()
    assert res["metadata"]["mps"] == "on (private daemon)"
    log.unlink()
    res = W.run(_cfg(tmp_path / "cpu", workers=2), progress=False)             # backend cpu
    assert not log.exists() and res["metadata"]["mps"] == "off (backend cpu)"
    assert "MPS_PIPE=\n" in open(tmp_path / "cpu" / "logs" / "PickXtimes.log").read()


# ----------------------------------------------------------------------------- config (no processes)
def test_bad_workers_values_name_the_field(tmp_path, capsys):
    for bad in (0, -2):
        with pytest.raises(C.ConfigError, match="field 'workers': must be >= 1"):
            C.from_mapping({"workers": bad})
    with pytest.raises(C.ConfigError, match="field 'workers'"):
        C.from_mapping({"workers": "two"})
    for devices in (2, "all"):
        with pytest.raises(C.ConfigError, match="field 'workers'.*field 'devices'"):
            C.from_mapping({"workers": 2, "devices": devices, "batch": 2})
    assert C.from_mapping({"workers": 4}).workers == 4 and C.SweepConfig().workers == 1
    rc = sweep.main(["--workers", "2", "--num-hosts", "2", "--host-index", "0", "--coordinator", "127.0.0.1:1",
                     "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "field 'workers'" in err and "--num-hosts 2" in err


def test_most_expensive_tasks_start_first():
    import envs
    pending = {t: [(7, 0)] for t in ("PickXtimes", "InsertPeg", "VideoUnmask", "SwingXtimes")}
    pending["BinFill"] = []
    # measured seconds per episode (MEASURED_S_PER_EPISODE): InsertPeg 2.20, VideoUnmask 1.17, PickXtimes 0.96, SwingXtimes 0.45
    assert W.schedule(pending, envs.TASKS) == ["InsertPeg", "VideoUnmask", "PickXtimes", "SwingXtimes"]
    pending["SwingXtimes"] = [(7, i) for i in range(10)]          # ten episodes outweigh one
    assert W.schedule(pending, envs.TASKS)[0] == "SwingXtimes"
    # the slowest measured task has no demonstration: the static estimate alone put it last
    full = {t: [(7, i) for i in range(50)] for t in envs.TASKS}
    assert W.schedule(full, envs.TASKS)[0] == "ButtonUnmaskSwap"
    assert sorted(W.MEASURED_S_PER_EPISODE) == sorted(envs.TASKS)
    # a task with no measurement falls back to (demo + ROLLOUT_STEPS) x S_PER_STATIC_STEP
    import types
    reg = dict(envs.TASKS)
    reg["NewTask"] = types.SimpleNamespace(demo_steps=900)
    cost = W.task_cost(reg["NewTask"], 3, "NewTask")
    assert cost == pytest.approx(3 * (900 + W.ROLLOUT_STEPS) * W.S_PER_STATIC_STEP)
    order = W.schedule({"NewTask": [(7, 0)], "InsertPeg": [(7, 0)], "PatternLock": [(7, 0)]}, reg)
    assert order == ["NewTask", "InsertPeg", "PatternLock"]          # 2.52 s > 2.20 s > 0.31 s
    assert W.part_index("PickXtimes", envs.TASKS) == 1
