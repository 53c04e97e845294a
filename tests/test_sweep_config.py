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


def _rec(task, seed, idx, ok, calls=2, **kw):
    return {"task": task, "split": "test", "seed": seed, "index": idx, "status": "success" if ok else "fail",
            "planner_calls": calls, "decisions": [{}] * calls, "steps": 100, "assisted": False, "assists": [], **kw}


def test_aggregate_matches_hand_computation():
    recs = [_rec("BinFill", 7, 0, True), _rec("BinFill", 7, 1, False), _rec("BinFill", 42, 0, True),
            _rec("BinFill", 42, 1, True), _rec("VideoUnmask", 7, 0, True), _rec("VideoUnmask", 7, 1, True),
            _rec("VideoUnmask", 42, 0, False), _rec("VideoUnmask", 42, 1, False, calls=4)]
    suites = {k: v.suite for k, v in REG.items()}
    res = R.aggregate(recs, suites)
    assert res["tasks"]["BinFill"]["success_rate"] == pytest.approx(0.75)
    assert res["tasks"]["BinFill"]["stderr"] == pytest.approx(math.sqrt(0.75 * 0.25 / 4))
    assert res["tasks"]["BinFill"]["per_seed"] == {"7": {"success_rate": 0.5, "assisted_rate": 0.0, "episodes": 2},
                                                   "42": {"success_rate": 1.0, "assisted_rate": 0.0, "episodes": 2}}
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


def test_assisted_episodes_are_counted_apart():
    """Successes with a privileged part running count in assisted_rate, not success_rate; suites and Avg
    are over unassisted successes; the table marks the assisted share and names the run's settings."""
    recs = [_rec("BinFill", 7, 0, True), _rec("BinFill", 7, 1, True, assisted=True, assists=["expert"]),
            _rec("BinFill", 7, 2, False, assisted=True, assists=["expert"]), _rec("BinFill", 7, 3, False),
            _rec("VideoUnmask", 7, 0, True, assisted=True, assists=["perception"]),
            _rec("VideoUnmask", 7, 1, True, assisted=True, assists=["perception", "planner"])]
    meta = {"config": {"planner": "ledger", "policy": "scripted", "perception": "pixels", "on_defer": "hold",
                       "transcript_error_rate": 0.1}}
    res = R.aggregate(recs, {k: v.suite for k, v in REG.items()}, meta)
    b, u = res["tasks"]["BinFill"], res["tasks"]["VideoUnmask"]
    assert (b["success_rate"], b["assisted_rate"], b["assisted_episodes"]) == (0.25, 0.25, 2)
    assert (u["success_rate"], u["assisted_rate"]) == (0.0, 1.0)
    assert u["assists"] == {"perception": 2, "planner": 1} and b["assists"] == {"expert": 2}
    assert b["stderr"] == pytest.approx(math.sqrt(0.25 * 0.75 / 4))
    assert res["suites"] == {"Counting": 0.25, "Permanence": 0.0} and res["avg"] == pytest.approx(0.125)
    assert res["suites_assisted"] == {"Counting": 0.25, "Permanence": 1.0} and res["avg_assisted"] == 0.625
    assert res["per_seed"]["7"] == {"Counting": 0.25, "Permanence": 0.0, "Avg": 0.125}
    table = R.main_table(res, "Ledger")
    assert "| Ledger | 25.0 (25.0 assisted) | 0.0 (100.0 assisted) | 25.0 (25.0 assisted) | 0.0 (100.0 assisted) " \
           "| 12.5 (62.5 assisted) |" in table
    assert ("planner ledger · policy scripted · perception pixels (rendered frames, identity-free masks) · "
            "deferral hold still · transcript event log, error rate 0.1") in table.split("\n")[0]
    assert "assisted: 4 of 6" in table
    # No assisted success: plain cells.
    plain = R.main_table(R.aggregate(recs[:1] + recs[3:4], {"BinFill": "Counting"}), "Tracker")
    assert "| Tracker | 50.0 | 50.0 | 50.0 |" in plain


def test_old_records_load_and_are_assisted_where_they_were():
    """Records written before the accounting fields: every decision then read the simulator's tracks
    (perception), the empty subgoal ran the expert (privileged_steps), the oracle planner is ground truth."""
    old = [{"task": "BinFill", "split": "test", "seed": 7, "index": 0, "status": "success", "planner": "ledger",
            "planner_calls": 3, "decisions": [{"tick": 1}], "privileged_steps": 0},
           {"task": "BinFill", "split": "test", "seed": 7, "index": 1, "status": "success", "planner": "ledger",
            "planner_calls": 0, "decisions": [], "privileged_steps": 0},
           {"task": "BinFill", "split": "test", "seed": 7, "index": 2, "status": "success", "planner": "oracle",
            "planner_calls": 0, "decisions": [], "privileged_steps": 4}]
    assert [R.episode_assists(r) for r in old] == [["perception"], [], ["expert", "planner"]]
    res = R.aggregate(old, {"BinFill": "Counting"}, {"config": {"planner": "ledger", "policy": "scripted"}})
    t = res["tasks"]["BinFill"]
    assert (t["success_rate"], t["assisted_rate"]) == (pytest.approx(1 / 3), pytest.approx(2 / 3))
    # the settings an old run's config lacks are those the harness had then
    assert res["settings"]["perception"] == "oracle" and res["settings"]["on_defer"] == "oracle"
    assert "perception oracle (simulator tracks) · deferral oracle expert" in R.main_table(res, "Ledger")
    # "auto" perception is pixels but for the oracle planner; a learned policy's deferral is its own memory
    auto = R.run_settings({"config": {"planner": "ledger", "policy": "pi05", "perception": "auto", "on_defer": "hold"}})
    assert auto["perception"] == "pixels" and "deferral the policy's own memory" in R.settings_line(auto)
    assert R.run_settings({"config": {"planner": "oracle", "perception": "auto"}})["perception"] == "oracle"


def test_identity_errors_count_grounded_decisions_against_the_oracle():
    decs = [{"target_slot": 3, "oracle_slot": 3}, {"target_slot": 4, "oracle_slot": 3},
            {"target_slot": 5, "oracle_slot": None}, {"subgoal": ""}]
    recs = [_rec("VideoRepick", 7, 0, True, decisions=decs), _rec("VideoRepick", 7, 1, False,
                                                                 decisions=[{"target_slot": 1, "oracle_slot": 2}])]
    res = R.aggregate(recs, {"VideoRepick": "Reference"})
    assert res["tasks"]["VideoRepick"]["identity_errors"] == {"decisions": 3, "errors": 2, "rate": pytest.approx(2 / 3)}
    assert res["identity_errors"]["errors"] == 2
    assert "Identity errors: 2 of 3 grounded decisions" in R.main_table(res, "Ledger")
    assert R.aggregate([_rec("BinFill", 7, 0, True)], {"BinFill": "Counting"})[
        "tasks"]["BinFill"]["identity_errors"] == {"decisions": 0, "errors": 0, "rate": None}


def test_table_names_and_order_come_from_the_task_registry():
    """results' task order, suite order and column names are the registry's (no copy of its own):
    a task's ``short`` heads its column, in the paper's order, grouped by the registry's suites."""
    import envs
    from envs.tasks.base import SUITES
    assert R.task_order() == tuple(envs.TASKS) and R.suite_order() == tuple(SUITES)
    recs = [_rec(t, 7, 0, True) for t in reversed(list(envs.TASKS))]
    res = R.aggregate(recs, {t: envs.TASKS[t].suite for t in envs.TASKS})
    head = next(l for l in R.main_table(res, "Ledger").splitlines() if l.startswith("| Method"))
    cols = [c.strip() for c in head.strip("|").split("|")][1:17]
    want = [envs.TASKS[t].short for s in SUITES for t in envs.TASKS if envs.TASKS[t].suite == s]
    assert cols == want and len(set(cols)) == 16 and "Video Umsk" in cols


def test_summary_legend_stays_off_the_bars():
    """The legend is outside the axes (it covered RouteStick's bar when it sat inside), the assisted part
    is drawn hatched on top of the unassisted bar, and the title names the settings."""
    import matplotlib.pyplot as plt
    tasks = list(R.task_order())
    suites = dict(zip(tasks, ["Counting"] * 4 + ["Permanence"] * 4 + ["Reference"] * 4 + ["Imitation"] * 4))
    recs = [_rec(t, 7, 0, True, assisted=t == "RouteStick", assists=["expert"] if t == "RouteStick" else [])
            for t in tasks]
    res = R.aggregate(recs, suites, {"config": {"planner": "ledger", "policy": "scripted", "on_defer": "oracle"}})
    fig, ax, legend = R.summary_figure(res, "Ledger")
    try:
        fig.canvas.draw()
        r = fig.canvas.get_renderer()
        assert legend.get_window_extent(r).x0 >= ax.get_window_extent(r).x1
        bars = [p for p in ax.patches if p.get_height() > 0]
        hatched = [p for p in bars if p.get_hatch()]
        assert len(hatched) == 1 and hatched[0].get_y() == 0.0 and hatched[0].get_height() == 100.0
        assert "deferral oracle expert" in ax.get_title()
    finally:
        plt.close(fig)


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


def test_privilege_flags_are_named_in_errors():
    """Bad privilege settings from the command line name the flags; shipped configs resolve them."""
    from ledger_jax import sweep
    with pytest.raises(C.ConfigError, match=r"unknown value 'pixel'; valid: auto, oracle, pixels \(closest: 'pixels'\)"):
        sweep.load_config(["--perception", "pixel"])
    with pytest.raises(C.ConfigError, match=r"--on-defer\).*valid: oracle, hold"):
        sweep.load_config(["--on-defer", "expert"])
    with pytest.raises(C.ConfigError, match=r"field 'on_defer' \(--on-defer\) = 'oracle' with field 'policy' "
                                            r"\(--policy\) = 'pi05'"):
        sweep.load_config(["--on-defer", "oracle", "--policy", "pi05"])
    cfg, _ = sweep.load_config(["--config", "oracle", "--backend", "cpu"])
    r = C.resolved(cfg)
    assert (r.perception, r.on_defer) == ("oracle", "oracle")
    r = C.resolved(C.SweepConfig(backend="cpu"))
    assert (r.perception, r.on_defer, r.perception_res, r.perception_every, r.perception_shadows) == \
        ("pixels", "hold", 128, 4, "off")
    r = C.resolved(C.SweepConfig(backend="mjx"))
    assert (r.perception_res, r.perception_every, r.perception_shadows) == (256, 1, "on")
