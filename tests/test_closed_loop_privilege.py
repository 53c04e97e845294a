"""The privilege settings through the real closed loop: a default-style sweep (CPU physics, planner
ledger, scripted executor, perception ``auto``) of one demonstration task, two episodes at batch 2.
Its results carry the resolved settings (pixels at the CPU defaults: 128 x 128, every 4th step, no
shadow rays; deferral hold) and the assisted accounting; the same episodes run again with other
per-frame instance labels (another relabelling key, the same compiled programs) give the same
MEMORY JSON at every decision and the same outcome."""
import dataclasses
import json

import jax
import numpy as np
import pytest

import envs
from ledger_jax import config as C
from ledger_jax import job as J
from ledger_jax import results as R
from ledger_jax import sweep
from ledger_jax.harness import scheduler as S

TASK = "VideoUnmaskSwap"
EPISODES = ((7, 0), (7, 1))


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("default")
    cfg = C.SweepConfig(tasks=(TASK,), episodes=len(EPISODES), batch=len(EPISODES), backend="cpu", out=str(out))
    sweep.run(cfg, progress=False)
    recs = {(r["seed"], r["index"]): r for r in R.read_episodes(str(out / "episodes.jsonl"))}
    return cfg, out, recs


def test_results_carry_the_resolved_settings_and_assisted_rates(default_run):
    cfg, out, recs = default_run
    res = json.load(open(out / "results.json"))
    c = res["metadata"]["config"]
    assert {k: c[k] for k in ("perception", "on_defer", "perception_res", "perception_every", "perception_shadows",
                              "captioner", "transcript_error_rate")} == \
        {"perception": "pixels", "on_defer": "hold", "perception_res": 128, "perception_every": 4,
         "perception_shadows": "off", "captioner": "event_log", "transcript_error_rate": 0.0}
    assert sorted(recs) == list(EPISODES)
    for r in recs.values():
        assert (r["perception"], r["on_defer"], r["assisted"], r["assists"], r["privileged_steps"]) == \
            ("pixels", "hold", False, [], 0)
        assert r["transcript"] == {"captioner": "event_log", "error_rate": 0.0, "errors": 0}
    t = res["tasks"][TASK]
    wins = sum(r["status"] == "success" for r in recs.values())
    assert (t["success_rate"], t["assisted_rate"], t["assisted_episodes"]) == (wins / len(recs), 0.0, 0)
    # Every grounded pick names the object its pixel landed on and the oracle's choice at that moment.
    picks = [d for r in recs.values() for d in r["decisions"] if d.get("subgoal", "").startswith("pick")]
    assert picks and all(isinstance(d.get("target_slot"), int) and isinstance(d.get("oracle_slot"), int)
                         for d in picks)
    errs = sum(d["target_slot"] != d["oracle_slot"] for d in picks)
    assert t["identity_errors"]["decisions"] >= len(picks) and t["identity_errors"]["errors"] >= errs
    table = open(out / "table.md").read()
    assert "perception pixels" in table and "deferral hold still" in table
    assert "assisted: 0 of 2" in table


def test_memory_is_the_same_under_other_frame_labels(default_run, monkeypatch, tmp_path):
    """Another relabelling key permutes every frame's instance labels differently; the tracker sees
    the same segments under other numbers, so every decision's prompt (MEMORY JSON included, hashed)
    and every outcome are the same."""
    from ledger_jax.ledger.perception import frame_key
    cfg, _, base = default_run
    original = S.episode_key

    def other(seed, index):
        return jax.random.fold_in(original(seed, index), 12345)
    n_labels = 1 + envs.TASKS[TASK].scene.nobj
    for t in (0, 4, 8):     # the labels differ on the frames the tracker sees
        a, b = (np.asarray(jax.random.permutation(frame_key(k(7, 0), t), n_labels)) for k in (original, other))
        assert not np.array_equal(a, b)
    monkeypatch.setattr(S, "episode_key", other)
    run_cfg = dataclasses.replace(C.resolved(cfg), out=str(tmp_path))
    recs, n_runners = [], len(S._RUNNERS)
    S.run_task(envs.TASKS[TASK], run_cfg, J.make_planner(run_cfg), J.make_policy(run_cfg), list(EPISODES),
               recs.append)
    assert len(S._RUNNERS) == n_runners              # the sweep's runner: the same compiled programs
    for r in recs:
        b = base[(r["seed"], r["index"])]
        assert [d["prompt_sha"] for d in r["decisions"]] == [d["prompt_sha"] for d in b["decisions"]]
        assert [d.get("target_slot") for d in r["decisions"]] == [d.get("target_slot") for d in b["decisions"]]
        assert (r["status"], r["reason"], r["steps"]) == (b["status"], b["reason"], b["steps"])
