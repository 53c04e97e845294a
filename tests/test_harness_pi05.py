"""``--policy pi05`` in the closed loop: the Flax pi0.5 port (random ``small`` weights) drives a real
task (VideoUnmask: demonstration -> ledger planner -> pi05 rollout, CPU physics) through
``ledger_jax.sweep.run``; checkpoint strings and their errors.

The rollout is cut to ``LIMIT`` control steps (``envs.tasks.base.EPISODE_LIMIT`` patched for this
module's one sweep; the sweep config has no such field) so the episode ends by timeout after
three policy chunks.
"""
import io
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import controller
from envs.tasks import base as TB
from ledger_jax import config as C
from ledger_jax import harness as H
from ledger_jax import results as R
from ledger_jax import sweep
from ledger_jax.harness import scheduler
from policies import make_policy, pi05_spec
from policies.pi05.closed_loop import Pi05LoopPolicy

TASK = "VideoUnmask"
LIMIT = 48          # three chunks of 16 rollout steps
CKPT = "random:small"


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    """One sweep; every ``before_chunk`` logs the slot's clock, phase, last ctrl and the query."""
    mp = pytest.MonkeyPatch()
    mp.setattr(TB, "EPISODE_LIMIT", LIMIT)
    log = []
    orig = Pi05LoopPolicy.before_chunk

    def logged(self, pol, start):
        s = start.env_state
        entry = dict(tick=int((s.task.demo_t + s.task.t)[0]), in_demo=bool(s.task.in_demo[0]),
                     waiting=bool(start.waiting[0]), ctrl=np.asarray(s.phys.ctrl[0]),
                     queries=self.stats["queries"])
        pol = orig(self, pol, start)
        entry.update(queried=self.stats["queries"] - entry["queries"],
                     actions=None if self.last_actions is None else np.array(self.last_actions),
                     count=int(self.mem.count[0]))
        log.append(entry)
        return pol

    mp.setattr(Pi05LoopPolicy, "before_chunk", logged)
    out = tmp_path_factory.mktemp("pi05") / "run"
    # simulator tracks: every chunk then advances 16 ticks (the pixel tracker's observation phase
    # can hold a slot a few steps after a decision), which the chunk accounting below relies on
    cfg = C.SweepConfig(tasks=(TASK,), episodes=1, seeds=(7,), batch=1, policy="pi05", checkpoint=CKPT,
                        backend="cpu", out=str(out), perception="oracle")
    try:
        res = sweep.run(cfg, progress=False)
    finally:
        mp.undo()
    key = next(k for k, r in scheduler._RUNNERS.items() if k[0] == TASK and isinstance(r.policy, Pi05LoopPolicy))
    runner = scheduler._RUNNERS.pop(key)     # compiled with the patched limit: not for other tests
    return out, res, runner, log


def test_episode_recorded_with_status(loop):
    out, res, runner, _ = loop
    (rec,) = R.read_episodes(str(out / "episodes.jsonl"))
    assert rec["policy"] == "pi05" and rec["task"] == TASK
    assert rec["checkpoint"] == {"path": CKPT, "step": None, "model": "small"}
    assert (rec["status"], rec["reason"], rec["steps"]) == ("timeout", "timeout", LIMIT)
    assert rec["demo_steps"] > 0 and rec["decisions"] and rec["decisions"][0]["status"] == "ok"
    assert rec["privileged_steps"] == 0 and rec["fallback_boundaries"] == 0
    assert json.load(open(out / "results.json"))["tasks"][TASK]["episodes"] == 1
    assert runner.K == 16                          # the executed part of the 20-step chunk
    assert runner._jit_chunk._cache_size() == 1    # the policy's new chunks keep the slots' placement


def test_one_query_per_rollout_chunk_and_actions_reach_physics(loop):
    _, _, runner, log = loop
    rollout = [e for e in log if not e["in_demo"] and not e["waiting"]]
    assert len(rollout) == LIMIT // 16
    for e in log:
        assert e["queried"] == (0 if (e["in_demo"] or e["waiting"]) else 1)
    assert runner.policy.stats["queries"] == len(rollout)
    for a, b in zip(rollout, rollout[1:] + [None]):
        acts = a["actions"]
        assert acts.shape == (1, 20, 8) and acts.dtype == np.float32 and np.isfinite(acts).all()
        # the chunk's 16th action is the last control the physics applied in that chunk
        ctrl_after = b["ctrl"] if b is not None else np.asarray(runner.slots.s.phys.ctrl[0])
        want = np.asarray(controller.joint_action_to_ctrl(runner.scene, jnp.asarray(acts[0, 15])))
        np.testing.assert_allclose(ctrl_after, want, rtol=1e-6, atol=1e-6)
        if b is not None:
            assert b["tick"] == a["tick"] + 16
    first = rollout[0]["actions"][0]
    assert not np.allclose(first[0], first[15])    # a chunk, not one repeated action


def test_frame_memory_holds_demo_and_rollout_frames(loop):
    out, _, runner, log = loop
    (rec,) = R.read_episodes(str(out / "episodes.jsonl"))
    n_demo = math.ceil(rec["demo_steps"] / 16)     # one front frame per chunk start of the demonstration
    pol = runner.policy
    assert pol.stats["demo_frames"] == n_demo
    assert pol.stats["rollout_frames"] == LIMIT // 16
    assert int(pol.mem.count[0]) == n_demo + LIMIT // 16
    demo_counts = [e["count"] for e in log if e["in_demo"]]
    assert demo_counts == list(range(1, n_demo + 1))
    # no frame while the episode waits for its first decision (state unchanged)
    assert all(e["count"] == n_demo for e in log if e["waiting"])
    # frame 0 is the first demonstration frame (the reset scene), encoded by the policy's own path
    ep = runner._jit_episodes(jnp.asarray([7], jnp.int32), jnp.asarray([0], jnp.int32))
    s0 = jax.jit(jax.vmap(runner.env.reset))(ep)
    front = np.asarray(pol.observe(s0)[0])
    ref = pol.model.add_frames(pol.model.init_memory(1), front[:, None])
    np.testing.assert_allclose(np.asarray(pol.mem.frames[0, 0]), np.asarray(ref.frames[0, 0]), rtol=1e-5,
                               atol=1e-6)
    # later frames differ from it (the demonstration robot moved)
    assert not np.allclose(np.asarray(pol.mem.frames[0, n_demo - 1]), np.asarray(ref.frames[0, 0]))


# ----------------------------------------------------------------------------- checkpoint strings

def test_checkpoint_errors(tmp_path):
    with pytest.raises(ValueError, match="needs --checkpoint"):
        make_policy("pi05")
    with pytest.raises(ValueError, match="not found"):
        make_policy("pi05", checkpoint=str(tmp_path / "none"))
    with pytest.raises(ValueError, match="small"):
        make_policy("pi05", checkpoint="random:smal")
    with pytest.raises(ValueError, match="'tokenzer' unknown; valid: tokenizer"):
        make_policy("pi05", checkpoint="random:small,tokenzer=x")
    with pytest.raises(ValueError, match="'capacity'.*expected int"):
        pi05_spec.parse("d,capacity=many")
    assert pi05_spec.parse("d,fused=1")[1] == {"fused": True}
    fast = make_policy("pi05", checkpoint="random:small,fused=1").model
    assert fast.fused_denoise and fast.unroll_expert and not fast.unroll_steps
    # a corrupt params directory: named, before anything runs
    (tmp_path / "ck" / "params").mkdir(parents=True)
    (tmp_path / "ck" / "params" / "junk").write_text("not orbax")
    (tmp_path / "ck" / "assets" / "robomme").mkdir(parents=True)
    (tmp_path / "ck" / "assets" / "robomme" / "norm_stats.json").write_text("{}")
    with pytest.raises(ValueError, match="tokenizer not found"):
        make_policy("pi05", checkpoint=str(tmp_path / "ck"))
    (tmp_path / "ck" / "paligemma_tokenizer.model").write_bytes(b"x")
    with pytest.raises(ValueError, match="params: not (a readable orbax|an openpi params) checkpoint"):
        make_policy("pi05", checkpoint=str(tmp_path / "ck"))
    (tmp_path / "ck" / "assets" / "other").mkdir()
    (tmp_path / "ck" / "assets" / "other" / "norm_stats.json").write_text("{}")
    with pytest.raises(ValueError, match="several asset ids.*other, robomme"):
        make_policy("pi05", checkpoint=str(tmp_path / "ck"))
    with pytest.raises(ValueError, match="asset ids there: robomme, other|asset ids there: other, robomme"):
        make_policy("pi05", checkpoint=str(tmp_path / "ck") + ",asset_id=robome")


def test_sweep_maps_bad_checkpoint_to_config_error(tmp_path):
    cfg = C.SweepConfig(tasks=(TASK,), episodes=1, policy="pi05", checkpoint=str(tmp_path / "missing"),
                        backend="cpu", out=str(tmp_path / "out"))
    with pytest.raises(C.ConfigError, match="field 'policy'.*not found"):
        sweep.run(cfg, progress=False)
    assert not (tmp_path / "out" / "episodes.jsonl").exists()


def test_runner_checks_memory_capacity():
    import envs
    spec = make_policy("pi05", checkpoint="random:small,capacity=16")
    cfg = C.SweepConfig(tasks=(TASK,), policy="pi05", checkpoint="random:small,capacity=16", batch=1)
    with pytest.raises(ValueError, match="memory frames but the frame memory holds 16"):
        H.TaskRunner(envs.TASKS[TASK], cfg, None, spec)


def test_openpi_checkpoint_directory(tmp_path):
    """DIR/params (openpi orbax, /value layout) + DIR/assets/<id>/norm_stats.json + a tokenizer."""
    import sentencepiece as spm
    from policies.pi05 import PromptTokenizer, get_config, save_params
    from policies.pi05.params import flatten, init_params_numpy

    cfg = get_config("small")
    params = init_params_numpy(cfg, 3, dtype=jnp.float32, modulator=False)
    save_params(tmp_path / "ck" / "params", params, nnx_value=True)
    stats = {"state": {"q01": [-2.0] * 8, "q99": [2.0] * 8}, "actions": {"q01": [-3.0] * 8, "q99": [3.0] * 8}}
    (tmp_path / "ck" / "assets" / "robomme").mkdir(parents=True)
    (tmp_path / "ck" / "assets" / "robomme" / "norm_stats.json").write_text(json.dumps({"norm_stats": stats}))
    text = ["Task: pick up the red cube; Current Subgoal: place it on the green target, State: 12 255 0 7;",
            "Action: press the button then stop the cube 0 1 2 3 4 5 6 7 8 9 move backward right left"] * 50
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(sentence_iterator=iter(text), model_writer=buf, vocab_size=60,
                                   character_coverage=1.0, model_type="unigram")
    (tmp_path / "tok.model").write_bytes(buf.getvalue())
    pol = make_policy("pi05", checkpoint=f"{tmp_path / 'ck'},config=small,dtype=float32,capacity=128,"
                                         f"tokenizer={tmp_path / 'tok.model'}").model
    assert isinstance(pol.tokenizer, PromptTokenizer) and pol.cfg.modulator.capacity == 128
    np.testing.assert_array_equal(pol.norm_stats.stats["actions"]["q99"], 3.0)
    got, want = flatten(pol.params), flatten(params)
    assert set(want) <= set(got) and any(k.startswith("memory_modulator/") for k in got)
    for k in list(want)[:5]:
        np.testing.assert_array_equal(np.asarray(got[k]), want[k])
