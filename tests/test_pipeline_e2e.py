"""The learned-policy pipeline end to end on CPU, through the three command lines' entry functions in
one process: ``python -m ledger_jax.record`` (2 VideoUnmask train episodes, states format, 64x64),
``python -m ledger_jax.train`` (config ``tiny``, 2 steps of batch 2 on that dataset, read from disk)
and ``python -m ledger_jax.sweep --policy pi05 --checkpoint RUN --planner oracle`` (1 test episode).
Success is not expected; each stage's files are checked against independent readers (the ``.npz``
arrays with NumPy, the weights with orbax), and the sweep's policy against the saved weights.

Cost: settings that repeat other files' programs, which the test session's persistent compilation
cache then compiles once: the recorder's episode sampler of ``tests/test_record.py`` (VideoUnmask,
train, batch 2); the training step of ``tests/test_train_loop.py`` (``tiny``, batch 2, 64x64 host
images: ``--images host`` re-renders the frames on the host, and its learning-rate schedule decays
over 40 steps, ``--decay-steps 40``); the sweep's renders and physics chunk of
``tests/test_harness_pi05.py`` (VideoUnmask, seed 7, batch 1, the rollout cut to ``LIMIT`` control
steps by patching ``envs.tasks.base.EPISODE_LIMIT`` for this module's one sweep). 64 is the smallest
side of those that the micro model's 56x56 input does not upsample.
"""
import json
import os

import ml_dtypes
import numpy as np
import pytest

from envs.tasks import base as TB
from ledger_jax import job as J
from ledger_jax.harness import scheduler

TASK, RES, STEPS, LIMIT = "VideoUnmask", 64, 2, 48


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    from ledger_jax.record.__main__ import main as record
    from ledger_jax.sweep import main as sweep
    from ledger_jax.train.__main__ import main as train
    root = tmp_path_factory.mktemp("pipeline")
    ds, run, out = str(root / "demos"), str(root / "run"), str(root / "eval")
    assert record(["--tasks", TASK, "--split", "train", "--episodes", "2", "--seeds", "0", "--format", "states",
                   "--backend", "cpu", "--res", str(RES), "--batch", "2", "--chunk", "50", "--no-progress",
                   "--out", ds]) == 0
    assert train(["--config", "tiny", "--data", ds, "--steps", str(STEPS), "--batch", "2", "--images", "host",
                  "--decay-steps", "40", "--no-progress", "--out", run]) == 0
    loaded = {}

    def make_policy(cfg, load=True):          # the policy the sweep loads, kept for the weight check
        loaded["policy"] = make(cfg, load)
        return loaded["policy"]

    make = J.make_policy
    mp = pytest.MonkeyPatch()
    mp.setattr(TB, "EPISODE_LIMIT", LIMIT)
    mp.setattr(J, "make_policy", make_policy)
    try:
        assert sweep(["--policy", "pi05", "--checkpoint", run, "--planner", "oracle", "--tasks", TASK,
                      "--split", "test", "--episodes", "1", "--seeds", "7", "--batch", "1", "--backend", "cpu",
                      "--no-progress", "--out", out]) == 0
    finally:
        mp.undo()
        for key in [k for k, r in scheduler._RUNNERS.items() if r.loaded is loaded.get("policy")]:
            scheduler._RUNNERS.pop(key)      # compiled with the patched limit: not for other tests
    return dict(ds=ds, run=run, out=out, policy=loaded["policy"], step_dir=os.path.join(run, "checkpoints", str(STEPS)))


def _jsonl(path):
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _arrays(ds):
    return [np.load(os.path.join(ds, f"states/chunk-000/episode_{k:06d}.npz")) for k in range(2)]


def test_dataset_has_two_whole_episodes(pipeline):
    ds = pipeline["ds"]
    info = json.load(open(os.path.join(ds, "meta/info.json")))
    eps = _jsonl(os.path.join(ds, "meta/episodes.jsonl"))
    assert info["total_episodes"] == 2 and info["formats"] == ["states"]
    assert [(e["task"], e["split"], e["seed"], e["index"]) for e in eps] == [(TASK, "train", 0, 0), (TASK, "train", 0, 1)]
    assert [a["status"] for a in _jsonl(os.path.join(ds, "meta/attempts.jsonl"))] == ["success"] * 2
    for ep, a in zip(eps, _arrays(ds)):
        T = ep["length"]
        assert T > ep["demo_length"] > 0
        assert a["state"].shape == a["action"].shape == (T, 8) and np.isfinite(a["state"]).all()
        assert a["xpos"].shape[0] == a["rgba_index"].shape[0] == T
        assert int(a["is_demo"].sum()) == ep["demo_length"] and a["is_demo"][:ep["demo_length"]].all()
        assert np.ptp(a["state"][:, :7], axis=0).max() > 0.1           # the robot moved
    assert info["total_frames"] == sum(e["length"] for e in eps)


def test_training_logged_every_step_and_saved_an_orbax_checkpoint(pipeline):
    run, step_dir = pipeline["run"], pipeline["step_dir"]
    recs = _jsonl(os.path.join(run, "metrics.jsonl"))
    assert [r["step"] for r in recs] == list(range(1, STEPS + 1))
    assert all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in recs)
    assert json.load(open(os.path.join(run, "train_config.json")))["batch"] == 2
    assert os.listdir(os.path.join(run, "checkpoints")) == [str(STEPS)]
    for rel in ("_CHECKPOINT_METADATA", "params/_METADATA", "params/manifest.ocdbt", "train_state/_METADATA",
                "assets/tokenizer.model"):
        assert os.path.isfile(os.path.join(step_dir, rel)), rel
    assets = os.path.join(step_dir, "assets")
    assert json.load(open(os.path.join(assets, "model_config.json")))["name"] == "micro"
    assert json.load(open(os.path.join(assets, "train_config.json")))["name"] == "tiny"
    # the norm stats: every frame of both episodes (NumPy from the .npz files)
    stats = json.load(open(os.path.join(assets, "robomme", "norm_stats.json")))["norm_stats"]
    for key, arr in (("state", "state"), ("actions", "action")):
        x = np.concatenate([a[arr] for a in _arrays(pipeline["ds"])]).astype(np.float64)
        for name, ref in (("mean", x.mean(0)), ("std", x.std(0)), ("q01", np.quantile(x, 0.01, axis=0)),
                          ("q99", np.quantile(x, 0.99, axis=0))):
            np.testing.assert_allclose(stats[key][name][:8], ref, rtol=1e-6, atol=1e-7, err_msg=f"{key}.{name}")


def test_sweep_wrote_its_table_and_the_record_names_the_checkpoint(pipeline):
    out = pipeline["out"]
    (rec,) = _jsonl(os.path.join(out, "episodes.jsonl"))
    assert (rec["task"], rec["split"], rec["policy"], rec["planner"]) == (TASK, "test", "pi05", "oracle")
    assert rec["status"] in TB.STATUS_NAMES and rec["status"] != "running" and rec["steps"] <= LIMIT
    want = {"path": os.path.abspath(pipeline["step_dir"]), "step": STEPS, "model": "micro", "train_config": "tiny"}
    assert rec["checkpoint"] == want
    res = json.load(open(os.path.join(out, "results.json")))
    assert res["tasks"][TASK]["episodes"] == 1 and res["metadata"]["checkpoint"] == want
    assert res["tasks"][TASK]["success_rate"] == float(rec["status"] == "success")
    table = open(os.path.join(out, "table.md")).read()
    assert "| Oracle |" in table


@pytest.mark.filterwarnings("ignore:Sharding info not provided:UserWarning")
def test_the_sweep_ran_the_trained_weights(pipeline):
    """Every parameter the sweep's policy holds equals the checkpoint's saved value (read with orbax),
    cast to the policy's bfloat16; a random draw of the same model does not."""
    import orbax.checkpoint as ocp
    from ledger_jax.train.export import flat_with_paths
    from policies.pi05 import Pi05Policy
    with ocp.PyTreeCheckpointer() as ck:
        saved = flat_with_paths(ck.restore(os.path.join(pipeline["step_dir"], "params"))["params"])
    model = pipeline["policy"].model
    got = flat_with_paths(model.params)
    assert sorted(got) == sorted(saved)
    for k, v in saved.items():
        want = np.asarray(v).astype(ml_dtypes.bfloat16).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(got[k]).astype(np.float32), want, err_msg=k)
    rand = flat_with_paths(Pi05Policy.random(model.cfg).params)
    k = "PaliGemma/img/head/kernel"
    assert not np.array_equal(np.asarray(rand[k]).astype(ml_dtypes.bfloat16).astype(np.float32),
                              np.asarray(got[k]).astype(np.float32))
