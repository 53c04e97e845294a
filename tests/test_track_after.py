"""The pixel tracker run after each chunk (the CPU default, ``device.track``) gives the records of the
tracker run inside the chunk (``LEDGER_JAX_TRACK_AFTER=0``): VideoRepick, whose decisions depend on
the tracks (two identical cubes), 2 test episodes, ledger planner, pixels: status, reason, steps,
every decision (subgoal, tick, prompt hash, plan) and every completed step, episode by episode."""
import json
import os

from ledger_jax import config as C
from ledger_jax import results as R
from ledger_jax import sweep


def _key(r):
    return (r["status"], r["reason"], r["steps"], r["demo_steps"], r["completed"],
            [(d.get("subgoal"), d.get("tick"), d.get("prompt_sha"), json.dumps(d.get("plan"))) for d in r["decisions"]])


def test_tracker_after_the_chunk_gives_the_same_records(tmp_path, monkeypatch):
    from ledger_jax.harness import scheduler as S
    runs = {}
    for flag in ("1", "0"):
        monkeypatch.setenv("LEDGER_JAX_TRACK_AFTER", flag)
        assert S.track_after() is (flag == "1")
        out = tmp_path / f"after{flag}"
        cfg = C.SweepConfig(tasks=("VideoRepick",), episodes=2, seeds=(7,), batch=2, backend="cpu",
                            perception="pixels", out=str(out), videos=0)
        sweep.run(cfg, progress=False)
        runs[flag] = {(r["seed"], r["index"]): r for r in R.read_episodes(os.path.join(out, "episodes.jsonl"))}
    assert len(runs["1"]) == 2 and sorted(runs["1"]) == sorted(runs["0"])
    for k in runs["0"]:
        assert _key(runs["1"][k]) == _key(runs["0"][k]), k
    assert sum(len(r["decisions"]) for r in runs["0"].values()) >= 4    # the tracks fed several decisions
