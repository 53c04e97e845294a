"""Config loading/validation and results aggregation (host code of the sweep)."""
import json
import math
import os

import pytest

from ledger_jax import config as C
from ledger_jax import results as R


class _T:
    def __init__(self, suite):
        self.suite = suite


REG = {"BinFill": _T("Counting"), "PickXtimes": _T("Counting"), "VideoUnmask": _T("Permanence"),
       "VideoRepick": _T("Reference")}


def test_shipped_configs_load_and_validate():
    names = C.available_configs()
    assert {"smoke", "paper", "oracle", "tracker-only", "decision-loop-ablation"} <= set(names)
    paper = C.load_file("paper")
    assert paper.episodes == 50 and paper.seeds == (7, 42, 0) and paper.tasks == ("all",)
    assert C.load_file("oracle").planner == "oracle"
    assert C.load_file("tracker-only").planner == "tracker-only"
    # The embedded default equals the shipped smoke config.
    smoke = C.load_file("smoke")
    default = C.SweepConfig()
    for f in ("tasks", "split", "episodes", "seeds", "planner", "policy", "backend", "decision_loop"):
        assert getattr(smoke, f) == getattr(default, f), f


def test_unknown_field_is_named_with_suggestion(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('episdoes = 3\n')
    with pytest.raises(C.ConfigError, match=r"unknown field 'episdoes'.*did you mean 'episodes'"):
        C.load_file(str(p))


def test_bad_values_name_the_field():
    with pytest.raises(C.ConfigError, match=r"'backend'.*'mjxx'.*did you mean 'mjx'"):
        C.from_mapping({"backend": "mjxx"})
    with pytest.raises(C.ConfigError, match=r"'episodes'"):
        C.from_mapping({"episodes": "many"})
    with pytest.raises(C.ConfigError, match=r"'batch': must be >= 1"):
        C.from_mapping({"batch": 0})
    with pytest.raises(C.ConfigError, match=r"'decision_loop'.*carry"):
        C.from_mapping({"decision-loop": "carri"})
    with pytest.raises(C.ConfigError, match="not found"):
        C.load_file("no-such-config")


def test_cli_strings_coerce():
    cfg = C.from_mapping({"seeds": "7,42,0", "tasks": "BinFill, Permanence", "resume": "true", "episodes": "5"})
    assert cfg.seeds == (7, 42, 0) and cfg.tasks == ("BinFill", "Permanence") and cfg.resume and cfg.episodes == 5


def test_resolve_tasks_expands_suites_and_rejects_unknown():
    assert C.resolve_tasks(["all"], REG) == tuple(REG)
    assert C.resolve_tasks(["Counting", "VideoRepick"], REG) == ("BinFill", "PickXtimes", "VideoRepick")
    assert C.resolve_tasks(["counting", "BinFill"], REG) == ("BinFill", "PickXtimes")
    with pytest.raises(C.ConfigError, match=r"unknown task 'VideoUnmsk'.*did you mean 'VideoUnmask'"):
        C.resolve_tasks(["VideoUnmsk"], REG)


def _rec(task, seed, idx, ok, calls=2):
    return {"task": task, "split": "test", "seed": seed, "index": idx, "status": "success" if ok else "fail",
            "planner_calls": calls, "decisions": [{}] * calls, "steps": 100}


def test_aggregate_matches_hand_computation():
    recs = [_rec("BinFill", 7, 0, True), _rec("BinFill", 7, 1, False), _rec("BinFill", 42, 0, True),
            _rec("BinFill", 42, 1, True), _rec("VideoUnmask", 7, 0, True), _rec("VideoUnmask", 7, 1, True),
            _rec("VideoUnmask", 42, 0, False), _rec("VideoUnmask", 42, 1, False, calls=4)]
    suites = {k: v.suite for k, v in REG.items()}
    res = R.aggregate(recs, suites)
    assert res["tasks"]["BinFill"]["success_rate"] == pytest.approx(0.75)
    assert res["tasks"]["BinFill"]["stderr"] == pytest.approx(math.sqrt(0.75 * 0.25 / 4))
    assert res["tasks"]["BinFill"]["per_seed"] == {"7": {"success_rate": 0.5, "episodes": 2},
                                                   "42": {"success_rate": 1.0, "episodes": 2}}
    assert res["suites"] == {"Counting": 0.75, "Permanence": 0.5}
    assert res["avg"] == pytest.approx(0.625)
    # Seed 7: Counting .5, Permanence 1 -> Avg .75; seed 42: Counting 1, Permanence 0 -> Avg .5
    assert res["per_seed"]["7"]["Avg"] == pytest.approx(0.75)
    assert res["per_seed"]["42"]["Avg"] == pytest.approx(0.5)
    assert res["planner_calls_per_episode"] == pytest.approx(18 / 8)
    var = R.variance_table(res, "Ledger")
    assert "62.5 ± 12.5" in var  # mean of .75/.5, population std .125
    table = R.main_table(res, "Ledger")
    assert "| Ledger | 75.0 | 50.0 | 75.0 | 50.0 | 62.5 |" in table


def test_episode_log_survives_torn_line_and_dedups(tmp_path):
    p = str(tmp_path / "episodes.jsonl")
    R.append_episode(p, _rec("BinFill", 7, 0, True))
    R.append_episode(p, _rec("BinFill", 7, 1, False))
    with open(p, "a") as f:
        f.write('{"task": "BinFill", "split": "te')  # killed mid-write
    with pytest.warns(UserWarning, match="unreadable"):
        recs = R.read_episodes(p)
    assert sorted(r["index"] for r in recs) == [0, 1]


def test_append_after_a_torn_line_loses_nothing(tmp_path):
    """The first record appended after a kill mid-write must not be glued onto the torn fragment
    (it would be unreadable too, and a finished episode lost): the fragment is cut off first. A
    last record that lost only its newline is kept."""
    p = str(tmp_path / "episodes.jsonl")
    R.append_episode(p, _rec("BinFill", 7, 0, True))
    with open(p, "a") as f:
        f.write('{"task": "BinFill", "split": "te')
    with pytest.warns(UserWarning, match="torn"):
        R.append_episode(p, _rec("BinFill", 7, 1, False))
    R.append_episode(p, _rec("BinFill", 7, 2, True))
    lines = open(p).read().splitlines()
    assert len(lines) == 3 and [json.loads(l)["index"] for l in lines] == [0, 1, 2]
    with open(p, "a") as f:                         # a whole record without its newline
        f.write(json.dumps(_rec("BinFill", 7, 3, True)))
    R.append_episode(p, _rec("BinFill", 7, 4, True))
    assert sorted(r["index"] for r in R.read_episodes(p)) == [0, 1, 2, 3, 4]


def test_write_all_outputs(tmp_path):
    recs = [_rec("BinFill", 7, 0, True), _rec("VideoRepick", 7, 0, False)]
    res = R.write_all(str(tmp_path), recs, {k: v.suite for k, v in REG.items()}, {"x": 1}, "Ledger")
    on_disk = json.load(open(tmp_path / "results.json"))
    assert on_disk["avg"] == res["avg"] == 0.5
    assert on_disk["tasks"]["BinFill"]["episodes"] == 1
    for f in ("table.md", "variance.md", "summary.png"):
        assert os.path.getsize(tmp_path / f) > 0
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]


def test_deterministic_sets_xla_flags_before_jax_starts():
    """--deterministic adds XLA's deterministic-ops flag to XLA_FLAGS when JAX has not started its
    backend yet (a fresh process); the flag reaches XLA (which accepts it on CPU too)."""
    import subprocess
    import sys
    code = ("import os; from ledger_jax import config as C, sweep; "
            "cfg, _ = sweep.load_config(['--deterministic', '--tasks', 'BinFill']); assert cfg.deterministic; "
            "os.environ['XLA_FLAGS'] = '--xla_cpu_enable_fast_math=false'; sweep.apply_xla_flags(cfg); "
            "sweep.apply_xla_flags(cfg); import jax; jax.numpy.ones(2).sum().block_until_ready(); "
            "print(os.environ['XLA_FLAGS'])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split("\n")[-2] == "--xla_cpu_enable_fast_math=false --xla_gpu_deterministic_ops=true"


def test_deterministic_after_jax_started_is_a_named_error(monkeypatch):
    import jax
    from ledger_jax import sweep
    jax.numpy.ones(1).block_until_ready()          # this process's backend is running
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    with pytest.raises(C.ConfigError, match=r"field 'deterministic'.*XLA_FLAGS=--xla_gpu_deterministic_ops=true"):
        sweep.apply_xla_flags(C.SweepConfig(deterministic=True))
    sweep.apply_xla_flags(C.SweepConfig())            # off: nothing to do
    monkeypatch.setenv("XLA_FLAGS", sweep.DETERMINISTIC_FLAG)
    sweep.apply_xla_flags(C.SweepConfig(deterministic=True))   # already set by the user: fine
    with pytest.raises(C.ConfigError, match=r"'deterministic'"):
        C.from_mapping({"deterministic": "maybe"})


def test_backend_auto_is_resolved_once():
    """``auto`` becomes the backend it means here, in this process or asked of a child process (the
    ``--workers`` parent never starts JAX's backend); the MPS helper refuses the unresolved name."""
    from envs.physics import resolve_backend
    from ledger_jax import mps as M
    here = resolve_backend("auto")
    assert C.resolved(C.SweepConfig()).backend == here
    assert C.resolved(C.SweepConfig(), in_child=True).backend == here
    assert C.resolved(C.SweepConfig(backend="mjx")).backend == "mjx"
    with pytest.raises(ValueError, match="'backend': resolve 'auto' first"):
        M.Mps("auto", 2, "auto")
    assert C.valid_names("backend")[0] == "auto" and "cpu" in C.valid_names("backend")


def test_job_preparation_refuses_a_started_out_and_resumes_it(tmp_path):
    """``job.prepare`` (shared by the sweep and the ``--workers`` parent): any part file left in
    ``out`` means a started sweep; with ``resume`` its episodes count as done."""
    from ledger_jax import job as J
    out = tmp_path / "out"
    out.mkdir()
    R.append_episode(str(out / "episodes.part-3.jsonl"), dict(_rec("BinFill", 7, 1, True), suite="Counting"))
    cfg = C.SweepConfig(tasks=("BinFill", "Permanence"), episodes=2, out=str(out))
    with pytest.raises(C.ConfigError, match="field 'out'.*already holds episodes.part-3.jsonl; pass --resume"):
        J.prepare(cfg, load_policy=False)
    import dataclasses
    job = J.prepare(dataclasses.replace(cfg, resume=True), load_policy=False)
    assert job.tasks[0] == "BinFill" and set(job.tasks[1:]) == {"VideoUnmask", "ButtonUnmask", "VideoUnmaskSwap",
                                                                "ButtonUnmaskSwap"}
    assert job.pending["BinFill"] == [(7, 0)] and job.pending["VideoUnmask"] == [(7, 0), (7, 1)]
    assert [r["index"] for r in job.in_scope] == [1] and job.suites["BinFill"] == "Counting"
    assert job.policy is None and job.planner.name == "ledger"
    with pytest.raises(C.ConfigError, match="field 'policy'.*unknown policy 'scripte'"):
        J.prepare(dataclasses.replace(cfg, policy="scripte", resume=True), load_policy=False)
