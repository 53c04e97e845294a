"""``python -m ledger_jax.bench compare``: per-episode differences between two sweeps, against
records built by hand (no JAX)."""
import json

from ledger_jax import results as R
from ledger_jax.bench import compare as CMP


def _rec(task, index, status="success", steps=100, subgoal="pick up the cube at <1, 2>", seed=7):
    return {"task": task, "split": "test", "seed": seed, "index": index, "status": status,
            "reason": status, "steps": steps, "wall_s": 1.0 + index,
            "decisions": [{"subgoal": subgoal, "tick": 1}], "completed": [{"subgoal": subgoal, "obj": "A", "t": 9}]}


def test_counts_differences_status_changes_and_rates(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    ra = [_rec("PickXtimes", 0), _rec("PickXtimes", 1), _rec("PickXtimes", 2), _rec("StopCube", 0), _rec("StopCube", 1)]
    rb = [_rec("PickXtimes", 0, steps=100),                       # same (wall time differs: ignored)
          _rec("PickXtimes", 1, steps=101),                       # differs, same status
          _rec("PickXtimes", 2, status="fail"),                    # status changed
          _rec("StopCube", 0, subgoal="press the button at <3, 4>"),  # another subgoal
          _rec("StopCube", 5)]                                     # only in B
    rb[0]["wall_s"] = 99.0
    for d, recs in ((a, ra), (b, rb)):
        for r in recs:
            R.append_episode(str(d / "episodes.jsonl"), r)
    res = CMP.compare(CMP.load(str(a)), CMP.load(str(b / "episodes.jsonl")))
    assert (res["common"], res["only_a"], res["only_b"], res["differ"], res["status_changed"]) == (4, 1, 1, 3, 1)
    assert res["identical"] is False
    assert res["tasks"]["PickXtimes"] == {"common": 3, "differ": 2, "status_changed": 1,
                                          "success_rate_a": 1.0, "success_rate_b": round(2 / 3, 4)}
    assert res["tasks"]["StopCube"]["differ"] == 1 and res["tasks"]["StopCube"]["status_changed"] == 0
    assert CMP.compare(CMP.load(str(a)), CMP.load(str(a)))["identical"] is True
    import gzip
    with gzip.open(tmp_path / "b.jsonl.gz", "wt") as f:
        f.write((b / "episodes.jsonl").read_text())
    assert CMP.compare(CMP.load(str(a)), CMP.load(str(tmp_path / "b.jsonl.gz")))["differ"] == 3
    assert CMP.main([str(a), str(b), "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0].startswith("4 episodes in both (1 only in A, 1 only in B): 3 differ, 1 changed status")
    assert json.loads(out[-1])["differ"] == 3
    assert CMP.main([str(tmp_path / "missing"), str(b)]) == 2
    assert "no such sweep directory" in capsys.readouterr().err
