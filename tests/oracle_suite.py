"""Every task can be solved through the real closed loop: oracle subgoals + the scripted executor.

One sweep per suite (a module fixture in each of tests/test_oracle_{counting,permanence,reference,
imitation}.py, so the four suites' compiles spread over the test workers): CPU physics,
``--planner oracle``, one easy test episode per task, batch 1: demonstration, tracker, step
boundaries, oracle decisions and the scripted executor, exactly as ``python -m ledger_jax.sweep
--planner oracle`` runs them. Each task's runner compiles once (the cost of these files). The Oracle
row is the ceiling of the main table: an easy episode it cannot finish is a defect in the task, its
oracle or the executor, never an expected miss. The runs have the oracle config's privilege
(simulator tracks, the oracle expert on a deferral: StopCube's oracle defers to an expert timed by
the task), so every episode is assisted: its success counts as assisted, never in ``success_rate``.
"""
import json

import pytest

import envs
from ledger_jax import config as C
from ledger_jax import results as R
from ledger_jax import sweep

INDEX = 0        # test split: indices 0-25 are easy
SUITES = ("Counting", "Permanence", "Reference", "Imitation")   # one test file each


def suite_tasks(suite):
    return tuple(t for t in envs.TASKS if envs.TASKS[t].suite == suite)


def make_tests(suite):
    """The module fixture and tests of one suite's file."""
    tasks = suite_tasks(suite)

    @pytest.fixture(scope="module")
    def oracle_run(tmp_path_factory):
        out = tmp_path_factory.mktemp("oracle")
        cfg = C.SweepConfig(tasks=tasks, episodes=1, episode_offset=INDEX, seeds=(7,), batch=1,
                            backend="cpu", planner="oracle", perception="oracle", on_defer="oracle", videos=0,
                            out=str(out))
        sweep.run(cfg, progress=False)
        recs = {r["task"]: r for r in R.read_episodes(str(out / "episodes.jsonl"))}
        return recs, json.load(open(out / "results.json"))

    def test_every_task_of_the_suite_ran(oracle_run):
        recs, res = oracle_run
        assert len(tasks) == 4 and sorted(recs) == sorted(tasks)
        assert res["metadata"]["config"]["planner"] == "oracle"

    @pytest.mark.parametrize("task", sorted(tasks))
    def test_oracle_solves_an_easy_episode(oracle_run, task):
        r = oracle_run[0][task]
        assert (r["index"], r["difficulty"], r["planner"], r["policy"]) == (INDEX, "easy", "oracle", "scripted")
        assert r["status"] == "success", (r["reason"], r["steps"], [d.get("subgoal") for d in r["decisions"]])
        assert r["decisions"] and all(d["status"] == "ok" for d in r["decisions"])
        assert 0 < r["steps"] < 1300
        assert (r["demo_steps"] > 0) == envs.TASKS[task].has_demo
        assert r["assisted"] and {"planner", "perception"} <= set(r["assists"])
        assert ("expert" in r["assists"]) == (r["privileged_steps"] > 0)
        res = oracle_run[1]["tasks"][task]
        assert (res["success_rate"], res["assisted_rate"]) == (0.0, 1.0)

    return oracle_run, test_every_task_of_the_suite_ran, test_oracle_solves_an_easy_episode
