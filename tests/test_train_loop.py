"""``ledger_jax.train`` end to end on CPU (config ``tiny``, batch 2, the in-memory fixture dataset).

Two runs of 40 steps: A uninterrupted with the frames rendered inside the step (the device path),
B with host images, stopped by SIGTERM at step 20 and resumed. Their losses match step for step
(same data order, dropout, noise: both the resume and the two image paths are checked at once),
and so do the final weights. Around them: the output files, the evaluation hook, loading a run
with ``--policy pi05 --checkpoint RUN``, bad input (another run's folder, another config's
checkpoint, a dataset of other shapes, a NaN loss) and the checkpoint export in 16 MB parts.
"""
import json
import os
import signal

import jax
import ml_dtypes
import numpy as np
import pytest

from ledger_jax.train import config as TC
from ledger_jax.train import data as D
from ledger_jax.train import export as EX
from ledger_jax.train import loop as L
from ledger_jax.train import metrics as MET
from policies.pi05.checkpoint import CheckpointError
from train_fixture import FixtureDataset

STEPS, SAVE, APART = 40, 20, 10


def _tcfg(**kw):
    return TC.get("tiny").replace(batch=2, steps=STEPS, save_every=SAVE, log_every=1, keep=3, progress=False,
                                  eval_every=SAVE, eval_tasks="PickXtimes", eval_episodes=1, **kw)


class FakeSweep:
    """Stands in for the sweep child process: records the command, writes a results.json."""

    def __init__(self):
        self.calls = []

    def __call__(self, cmd, log_path):
        self.calls.append(cmd)
        out = cmd[cmd.index("--out") + 1]
        with open(os.path.join(out, "results.json"), "w") as f:
            json.dump({"tasks": {"PickXtimes": {"success_rate": 0.25 * len(self.calls)}}}, f)
        return 0


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    ds = FixtureDataset()
    sweep = FakeSweep()
    a = L.train(_tcfg(), str(root / "A"), dataset=ds, eval_runner=sweep)

    def stop_at(step):
        if step == SAVE:   # the loop's handler must be in place, else the signal ends this process
            assert callable(signal.getsignal(signal.SIGTERM)), signal.getsignal(signal.SIGTERM)
            signal.raise_signal(signal.SIGTERM)
    b1 = L.train(_tcfg(images="host"), str(root / "B"), dataset=ds, eval_runner=FakeSweep(), on_step=stop_at)
    b2 = L.train(_tcfg(images="host"), str(root / "B"), dataset=ds, eval_runner=FakeSweep(), resume=True)
    # C: rendered on the device by a program of its own before the step (``images="device-apart"``)
    c = L.train(_tcfg(images="device-apart").replace(eval_every=0, steps=APART), str(root / "C"), dataset=ds)
    return dict(root=root, ds=ds, a=a, b1=b1, b2=b2, c=c, sweep=sweep)


def _losses(run_dir):
    return {r["step"]: r["loss"] for r in MET.read(os.path.join(run_dir, "metrics.jsonl"))}


def _state(step_dir):
    return EX._read_state(step_dir)[2]


def test_resume_matches_the_uninterrupted_run(runs):
    a, b1, b2 = runs["a"], runs["b1"], runs["b2"]
    assert (a.status, a.step) == ("done", STEPS)
    assert (b1.status, b1.step) == ("interrupted", SAVE) and "SIGTERM" in b1.message
    assert (b2.status, b2.step) == ("done", STEPS)
    la, lb = _losses(a.out), _losses(b2.out)
    assert sorted(lb) == list(range(1, STEPS + 1))             # the resumed run's lines, each step once
    np.testing.assert_allclose([lb[s] for s in range(1, STEPS + 1)], [la[s] for s in range(1, STEPS + 1)],
                               rtol=1e-2)                       # bf16 compute
    assert la[STEPS] < la[1]                                    # it learns
    sa, sb = _state(a.checkpoint), _state(b2.checkpoint)
    assert int(sa["step"]) == int(sb["step"]) == STEPS
    fa = EX.flat_with_paths({"params": sa["params"], "ema": sa["ema"]})
    fb = EX.flat_with_paths({"params": sb["params"], "ema": sb["ema"]})
    diff = max(np.abs(np.asarray(fa[k]) - np.asarray(fb[k])).max() for k in fa)
    # against what 20 steps change: the weights at step 20
    s20 = EX.flat_with_paths(_state(os.path.join(a.out, "checkpoints", str(SAVE)))["params"])
    moved = max(np.abs(np.asarray(s20[k]) - np.asarray(v)).max() for k, v in EX.flat_with_paths(sa["params"]).items())
    assert diff < moved / 50, (diff, moved)


def test_rendering_apart_from_the_step_trains_the_same(runs):
    """The frames rendered before the step by their own program give run A's losses (same pixels,
    same data order, same draws), and the images reach the step as the host-image batch does."""
    c = runs["c"]
    assert (c.status, c.step) == ("done", APART)
    la, lc = _losses(runs["a"].out), _losses(c.out)
    assert sorted(lc) == list(range(1, APART + 1))
    np.testing.assert_allclose([lc[s] for s in lc], [la[s] for s in lc], rtol=1e-2)
    assert lc[1] != lc[2]                                       # the losses are real steps, not one value


def test_outputs_metrics_and_evaluation_hook(runs):
    out = runs["a"].out
    recs = MET.read(os.path.join(out, "metrics.jsonl"))
    assert [r["step"] for r in recs] == list(range(1, STEPS + 1))
    for key in ("loss", "grad_norm", "lr", "samples_per_s", "mfu", "data_wait_s"):
        assert key in recs[-1], key
    assert recs[-1]["samples_per_s"] > 0 and recs[-1]["mfu"] > 0
    tcfg = TC.load(os.path.join(out, L.CONFIG_FILE))
    assert tcfg.decay_steps == STEPS                       # fixed when the run started
    from ledger_jax.train.optimizer import schedule
    lr = schedule(tcfg)
    np.testing.assert_allclose([r["lr"] for r in recs], [float(lr(s - 1)) for s in range(1, STEPS + 1)], rtol=1e-6)
    assert os.path.getsize(os.path.join(out, "loss.png")) > 1000
    assert sorted(os.listdir(os.path.join(out, "checkpoints"))) == [str(SAVE), str(STEPS)]
    # the hook ran the sweep on each saved step's weights and logged success beside the loss
    cmds = runs["sweep"].calls
    assert len(cmds) == 2 and cmds[0][cmds[0].index("--policy") + 1] == "pi05"
    assert cmds[0][cmds[0].index("--checkpoint") + 1] == os.path.join(out, "checkpoints", str(SAVE))
    by_step = {r["step"]: r for r in recs}
    assert by_step[SAVE]["eval"] == {"PickXtimes": 0.25} and by_step[STEPS]["eval"] == {"PickXtimes": 0.5}
    assert "eval" not in by_step[SAVE - 1]


def test_checkpoint_loads_as_the_pi05_policy(runs):
    from policies import pi05_spec
    from policies.pi05 import PromptTokenizer
    out = runs["a"].out
    pol = pi05_spec.load(f"{out},dtype=float32")                # a run directory: its latest step
    assert pol.cfg.name == "micro" and isinstance(pol.tokenizer, PromptTokenizer)
    st = runs["ds"].norm_stats()
    np.testing.assert_allclose(pol.norm_stats.stats["actions"]["q99"], st["actions"]["q99"], rtol=1e-6)
    ema = EX.flat_with_paths(_state(os.path.join(out, "checkpoints", str(STEPS)))["ema"])
    got = EX.flat_with_paths(pol.params)
    assert sorted(got) == sorted(ema)
    for k in ema:
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(ema[k]), err_msg=k)
    step20 = pi05_spec.load(os.path.join(out, "checkpoints", str(SAVE)) + ",dtype=float32")
    k = "PaliGemma/img/head/kernel"
    assert not np.array_equal(np.asarray(EX.flat_with_paths(step20.params)[k]), np.asarray(got[k]))


def test_refuses_another_runs_folder_and_another_config(runs):
    out = runs["a"].out
    with pytest.raises(L.TrainError, match="output folder of another run.*--resume"):
        L.train(_tcfg(), out, dataset=runs["ds"])
    with pytest.raises(CheckpointError, match=r"parameter 'PaliGemma/img/.*' has shape \(.*\), expected \(.*\)"):
        L.train(TC.get("small"), out, dataset=runs["ds"], resume=True)
    with pytest.raises(L.TrainError, match="field 'lr'"):
        L.train(_tcfg(), out, dataset=runs["ds"], resume=True, overrides={"lr": 0.5})
    with pytest.raises(L.TrainError, match="holds no training run"):
        L.train(_tcfg(), str(runs["root"] / "nothing"), dataset=runs["ds"], resume=True)


class SevenDimActions(FixtureDataset):
    def host_fields(self, samples):
        f = super().host_fields(samples)
        f["actions"] = f["actions"][..., :7]
        return f


def test_dataset_of_other_shapes_names_the_feature(tmp_path):
    with pytest.raises(D.DatasetMismatch, match=r"feature 'actions': the dataset gives shape \(20, 7\) per sample, "
                                                r"the training config 'tiny' \(model 'micro'\) expects \(20, 8\)"):
        L.train(_tcfg(), str(tmp_path / "r"), dataset=SevenDimActions(n_episodes=2))


def test_a_signal_after_the_save_decision_still_leaves_the_last_step_saved(runs, tmp_path, monkeypatch):
    """SIGTERM while step 5's metrics are written (after that step's save decision): the run takes
    one more step, saves it and stops there, so the step it reports is the checkpoint it leaves."""
    write = MET.MetricsLog.write

    def write_then_signal(self, rec):
        write(self, rec)
        if rec["step"] == 5:
            signal.raise_signal(signal.SIGTERM)
    monkeypatch.setattr(MET.MetricsLog, "write", write_then_signal)
    r = L.train(_tcfg(images="host").replace(eval_every=0), str(tmp_path / "C"), dataset=runs["ds"])
    assert (r.status, r.step) == ("interrupted", 6), (r.status, r.step, r.message)
    assert r.checkpoint == os.path.join(str(tmp_path / "C"), "checkpoints", "6")
    assert sorted(os.listdir(tmp_path / "C" / "checkpoints")) == ["6"]


def test_dataset_without_finished_episodes_says_so(tmp_path):
    """A recording stopped before its first chunk was committed: the error says what happened
    (before the check, a dataset of no episodes reached the sampler)."""
    with pytest.raises(D.DatasetMismatch, match="the dataset has no finished episodes"):
        L.train(_tcfg(), str(tmp_path / "r"), dataset=FixtureDataset(n_episodes=0))


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(runs, tmp_path):
    """An episode of NaN actions: the first step whose batch holds it stops training."""
    ds = FixtureDataset()
    sampler = D.StepSampler(ds.samples(), 2, seed=0)
    seen = {}
    for s in range(STEPS):
        for e in sampler(s)[:, 0]:
            seen.setdefault(int(e), s)
    bad = max(seen, key=seen.get)              # the episode the sampler reaches last
    first = seen[bad]                          # step first + 1 trains on it
    assert first >= 2
    res = L.train(_tcfg().replace(save_every=2, eval_every=0), str(tmp_path / "nan"),
                  dataset=FixtureDataset(nan_episode=bad))
    assert res.status == "nan" and f"at step {first + 1}" in res.message
    good = 2 * (first // 2)
    assert res.step == good and f"checkpoints/{good}" in res.message
    assert sorted(int(d) for d in os.listdir(tmp_path / "nan" / "checkpoints"))[-1] == good
    rep = json.load(open(tmp_path / "nan" / f"nan_batch_{first + 1}.json"))
    assert rep["step"] == first + 1 and any(e == bad for e, _ in rep["samples"])
    assert all(np.isfinite(r["loss"]) for r in MET.read(str(tmp_path / "nan" / "metrics.jsonl")))


def test_export_in_parts_and_import_resumes(runs, tmp_path):
    src = runs["a"].out
    m = EX.export(src, str(tmp_path / "parts"), max_bytes=2 ** 16)
    assert m["optimizer"] and len(m["parts"]) > 2
    assert all(os.path.getsize(tmp_path / "parts" / p["file"]) <= 2 ** 16 for p in m["parts"])
    run = str(tmp_path / "imported")
    assert EX.import_checkpoint(run, str(tmp_path / "parts")) == STEPS
    a, b = _state(os.path.join(src, "checkpoints", str(STEPS))), _state(os.path.join(run, "checkpoints", str(STEPS)))
    for k, x in EX.flat_with_paths(a["params"]).items():
        want = np.asarray(x).astype(ml_dtypes.bfloat16).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(EX.flat_with_paths(b["params"])[k]), want, err_msg=k)
    for k, x in EX.flat_with_paths(a["opt_state"]).items():
        np.testing.assert_array_equal(np.asarray(EX.flat_with_paths(b["opt_state"])[k]), np.asarray(x), err_msg=k)
    res = L.train(_tcfg().replace(eval_every=0), run, dataset=runs["ds"], resume=True, overrides={"steps": STEPS + 1})
    assert (res.status, res.step) == ("done", STEPS + 1)
    # without the optimizer state the import starts AdamW afresh
    m2 = EX.export(src, str(tmp_path / "p2"), optimizer="no")
    assert not m2["optimizer"]
    EX.import_checkpoint(str(tmp_path / "fresh"), str(tmp_path / "p2"))
    c = _state(os.path.join(tmp_path, "fresh", "checkpoints", str(STEPS)))
    assert not np.asarray(jax.tree.leaves(c["opt_state"])[1]).any()
    # a damaged part is refused
    with open(tmp_path / "parts" / m["parts"][1]["file"], "r+b") as f:
        f.write(b"\x00\x01")
    with pytest.raises(ValueError, match="sha256"):
        EX.import_checkpoint(str(tmp_path / "x"), str(tmp_path / "parts"))


def test_cli_errors_name_the_field(tmp_path, capsys):
    from ledger_jax.train.__main__ import main
    assert main(["--config", "tinny", "--data", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "closest: 'tiny'" in capsys.readouterr().err
    assert main(["--config", "tiny", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--images", "gpu"]) == 2
    assert "field 'images'" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "r"), "--resume", "--data", str(tmp_path)]) == 2
    assert "holds no training run" in capsys.readouterr().err
    assert main(["--config", "tiny", "--data", str(tmp_path / "nodata"), "--out", str(tmp_path / "r")]) == 2
    assert "no such dataset folder" in capsys.readouterr().err
