"""Pi05Policy end to end on CPU (small config, random weights) and the frame-sampling modulator."""
import io

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from policies.pi05 import CHUNK, ROBOT_DIM, Pi05Policy, PromptTokenizer
from policies.pi05 import modulator as MOD
from policies.pi05.params import MODULATOR_KEY
from policies.pi05.policy import _jitted_step

BUCKETS = (4,)  # every test batch (1..4 episodes) shares one compiled step


def _frames(rng, *shape):
    return rng.integers(0, 256, (*shape, 256, 256, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def base():
    return Pi05Policy.random("small", buckets=BUCKETS)


@pytest.fixture(scope="module")
def modulated(base):
    """Same weights with a non-zero f (as after fine-tuning), so memory changes the actions."""
    rng = np.random.default_rng(5)
    params = jax.tree.map(lambda x: x, base.params)
    film = params[MODULATOR_KEY]["layers"]["film"]
    film["kernel"] = jnp.asarray(0.5 * rng.standard_normal(film["kernel"].shape), jnp.float32)
    film["bias"] = jnp.asarray(0.1 * rng.standard_normal(film["bias"].shape), jnp.float32)
    return Pi05Policy(base.cfg, params, base.norm_stats, dtype="float32", buckets=BUCKETS)


@pytest.fixture(scope="module")
def inputs():
    rng = np.random.default_rng(0)
    B, L = 3, 48
    tokens = rng.integers(1, 1000, (B, L)).astype(np.int32)
    mask = np.arange(L)[None] < np.array([[12], [30], [48]])
    return dict(front=_frames(rng, B), wrist=_frames(rng, B), tokens=np.where(mask, tokens, 0), mask=mask,
                demo=_frames(rng, B, 6))


def _act(policy, memory, inp, key=jax.random.key(1), b=slice(None)):
    return policy.act_tokens(memory, inp["front"][b], inp["wrist"][b], inp["tokens"][b], inp["mask"][b], key)


def test_sample_indices_match_numpy_linspace():
    counts = np.arange(1, 3000)
    got = np.asarray(MOD.sample_indices(jnp.asarray(counts), 32))
    want = np.stack([np.linspace(0, c - 1, 32).astype(int) for c in counts])
    np.testing.assert_array_equal(got, want)


def test_pool_tokens_block_average(base):
    cfg = base.cfg
    g, p = cfg.siglip.grid, cfg.modulator.pool
    x = np.random.default_rng(1).normal(size=(2, g * g, 5)).astype(np.float32)
    want = x.reshape(2, g, g, 5).reshape(2, p, g // p, p, g // p, 5).mean((2, 4)).reshape(2, p * p, 5)
    np.testing.assert_allclose(np.asarray(MOD.pool_tokens(jnp.asarray(x), cfg)), want, rtol=1e-6)


def test_actions_shape_finite_and_memory_grows(modulated, inputs):
    mem = modulated.add_frames(modulated.init_memory(3), inputs["demo"], np.array([[1] * 6, [1] * 2 + [0] * 4, [0] * 6]))
    np.testing.assert_array_equal(np.asarray(mem.count), [6, 2, 0])
    actions, mem = _act(modulated, mem, inputs)
    assert actions.shape == (3, CHUNK, ROBOT_DIM) and actions.dtype == np.float32
    assert np.isfinite(actions).all() and actions.std() > 0
    np.testing.assert_array_equal(np.asarray(mem.count), [7, 3, 1])


def test_zero_initialised_modulator_equals_base_model(base, inputs):
    plain = Pi05Policy(base.cfg, base.params, base.norm_stats, dtype="float32", use_modulator=False, buckets=BUCKETS)
    mem = base.add_frames(base.init_memory(3), inputs["demo"])
    with_mod, _ = _act(base, mem, inputs)
    without, _ = _act(plain, plain.init_memory(3), inputs)
    np.testing.assert_array_equal(with_mod, without)


def test_episodes_independent_of_batch(modulated, inputs):
    keys = jax.random.split(jax.random.key(7), 3)
    mem = modulated.add_frames(modulated.init_memory(3), inputs["demo"])
    batch, _ = _act(modulated, mem, inputs, keys)
    one_mem = jax.tree.map(lambda x: x[1:2], mem)
    alone, _ = _act(modulated, one_mem, inputs, keys[1:2], slice(1, 2))
    np.testing.assert_allclose(alone[0], batch[1], rtol=1e-5, atol=1e-6)


def test_modulator_reads_exactly_the_sampled_frames(modulated, inputs):
    """t = 40: np.linspace(0, 40, 32).astype(int) skips 9 of the 41 frames."""
    rng = np.random.default_rng(3)
    demo = _frames(rng, 1, 40)
    sampled = set(np.linspace(0, 40, 32).astype(int).tolist())
    skipped = sorted(set(range(40)) - sampled)
    assert len(skipped) == 9

    def run(frames):
        mem = modulated.add_frames(modulated.init_memory(1), frames)
        return _act(modulated, mem, inputs, b=slice(0, 1))[0]

    ref = run(demo)
    changed = demo.copy()
    changed[0, skipped[3]] = 255 - changed[0, skipped[3]]
    np.testing.assert_array_equal(run(changed), ref)
    changed = demo.copy()
    changed[0, 20] = 255 - changed[0, 20]
    assert 20 in sampled
    assert np.abs(run(changed) - ref).max() > 1e-4


def test_query_encodes_only_the_two_live_frames(modulated, inputs):
    """SigLIP's patch-embedding conv sees 2 images per episode (front + wrist), never 32 memory frames."""
    step = _jitted_step(modulated.cfg, modulated.dtype, modulated.num_steps, True)
    mem = modulated.init_memory(1)
    jaxpr = jax.make_jaxpr(lambda *a: step(*a, q01=jnp.zeros(8), q99=jnp.ones(8)))(
        modulated.params, mem, inputs["front"][:1], inputs["wrist"][:1], inputs["tokens"][:1], inputs["mask"][:1],
        jax.random.split(jax.random.key(0), 1))

    def conv_batches(jx):
        out = []
        for eq in jx.eqns:
            if eq.primitive.name == "conv_general_dilated":
                out.append(eq.invars[0].aval.shape[0])
            for v in eq.params.values():
                inner = getattr(v, "jaxpr", None)
                if inner is not None:
                    out += conv_batches(inner if hasattr(inner, "eqns") else inner.jaxpr)
        return out
    assert conv_batches(jaxpr.jaxpr) == [2]


def test_act_with_strings_and_capacity_error(modulated, inputs):
    import sentencepiece as spm
    buf = io.BytesIO()
    text = ["Task: stop the cube when it passes the target; Current Subgoal: press the button 0 1 2 3 4 5 6 7 8 9"] * 40
    spm.SentencePieceTrainer.train(sentence_iterator=iter(text), model_writer=buf, vocab_size=40,
                                   character_coverage=1.0)
    path = "/tmp/_pi05_test_sp.model"
    with open(path, "wb") as f:
        f.write(buf.getvalue())
    pol = Pi05Policy(modulated.cfg, modulated.params, modulated.norm_stats, PromptTokenizer(path, 48),
                     dtype="float32", buckets=BUCKETS)
    state = np.zeros((2, ROBOT_DIM), np.float32)
    actions, mem = pol.act(pol.init_memory(2), inputs["front"][:2], inputs["wrist"][:2], state,
                           ["stop the cube", "press the button"], ["press the button", ""], jax.random.key(0))
    assert actions.shape == (2, CHUNK, ROBOT_DIM) and np.isfinite(actions).all()
    with pytest.raises(ValueError, match="state: expected"):
        pol.act(mem, inputs["front"][:2], inputs["wrist"][:2], state[:, :7], ["a", "b"], ["", ""], jax.random.key(0))
    full = MOD.FrameMemory(mem.frames, jnp.full((2,), pol.cfg.modulator.capacity, jnp.int32))
    with pytest.raises(ValueError, match="capacity"):
        pol.act(full, inputs["front"][:2], inputs["wrist"][:2], state, ["a", "b"], ["", ""], jax.random.key(0))


def test_from_checkpoint_end_to_end(tmp_path, modulated, inputs):
    """openpi layout on disk (base tree, no modulator) + norm stats + tokenizer -> actions in robot units."""
    import json
    import sentencepiece as spm
    from policies.pi05 import save_params
    base_tree = {k: v for k, v in modulated.params.items() if k != MODULATOR_KEY}
    save_params(tmp_path / "params", base_tree, nnx_value=True)
    q01 = np.linspace(-2, 0, ROBOT_DIM)
    stats = {"state": {"mean": [0] * 8, "std": [1] * 8, "q01": q01.tolist(), "q99": (q01 + 3).tolist()},
             "actions": {"mean": [0] * 8, "std": [1] * 8, "q01": q01.tolist(), "q99": (q01 + 0.5).tolist()}}
    (tmp_path / "assets" / "robomme").mkdir(parents=True)
    (tmp_path / "assets" / "robomme" / "norm_stats.json").write_text(json.dumps({"norm_stats": stats}))
    buf = io.BytesIO()
    text = ["Task: stop the cube when it passes the target; Current Subgoal: press the button 0 1 2 3 4 5 6 7 8 9"] * 40
    spm.SentencePieceTrainer.train(sentence_iterator=iter(text), model_writer=buf, vocab_size=40,
                                   character_coverage=1.0)
    (tmp_path / "tok.model").write_bytes(buf.getvalue())
    pol = Pi05Policy.from_checkpoint(str(tmp_path / "params"), config="small", tokenizer_path=str(tmp_path / "tok.model"),
                                     norm_stats_path=str(tmp_path / "assets" / "robomme"), dtype="float32",
                                     buckets=BUCKETS)
    assert not np.any(np.asarray(pol.params[MODULATOR_KEY]["layers"]["film"]["kernel"]))
    state = np.random.default_rng(0).uniform(-1, 1, (2, ROBOT_DIM)).astype(np.float32)
    actions, _ = pol.act(pol.init_memory(2), inputs["front"][:2], inputs["wrist"][:2], state,
                         ["pick the cube"] * 2, ["", "pick the cube"], jax.random.key(0))
    assert actions.shape == (2, CHUNK, ROBOT_DIM) and np.isfinite(actions).all()
    # the model's output in [-1, 1]-ish units comes back through the quantile map of the actions stats
    raw = (actions - q01) / (0.5 + 1e-6) * 2 - 1
    assert np.abs(raw).max() < 50 and not np.allclose(actions, raw)


@pytest.mark.parametrize("config", ["small", "pi05"])
def test_analytic_flops_equal_the_traced_matmuls(config):
    """The benchmark's FLOPs count = every dot/conv in the traced policy step (pi05: shapes only)."""
    from policies.pi05 import get_config
    from policies.pi05.flops import chunk_flops, jaxpr_matmul_flops
    from policies.pi05.params import init_params
    cfg = get_config(config).replace(action_horizon=CHUNK)
    S = jax.ShapeDtypeStruct
    params = jax.eval_shape(lambda k: init_params(cfg, k, modulator=True), jax.random.key(0))
    m, B, L = cfg.modulator, 3, cfg.max_token_len
    mem = MOD.FrameMemory(S((B, m.capacity, m.pool ** 2, cfg.expert.width), jnp.float32), S((B,), jnp.int32))
    step = _jitted_step(cfg, "float32", 10, True)
    got = jaxpr_matmul_flops(step, params, mem, S((B, 256, 256, 3), jnp.uint8), S((B, 256, 256, 3), jnp.uint8),
                             S((B, L), jnp.int32), S((B, L), bool), jax.random.split(jax.random.key(0), B),
                             q01=jnp.zeros(ROBOT_DIM), q99=jnp.ones(ROBOT_DIM))
    want = chunk_flops(cfg, prefix_len=2 * cfg.siglip.tokens + L)["total"]
    assert got == B * want


def test_unrolled_expert_matches_scanned(modulated, inputs):
    unrolled = Pi05Policy(modulated.cfg, modulated.params, modulated.norm_stats, dtype="float32",
                          buckets=BUCKETS, unroll_expert=True)
    mem = modulated.add_frames(modulated.init_memory(3), inputs["demo"])
    a, _ = _act(modulated, mem, inputs)
    b, _ = _act(unrolled, mem, inputs)
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)


def test_fused_denoise_matches_reference_with_modulator(modulated, inputs):
    """The fused denoising loop (also with unrolled steps) gives the reference loop's actions with the
    modulator on (random, non-zero modulator weights in ``modulated``)."""
    mem = modulated.add_frames(modulated.init_memory(3), inputs["demo"])
    a, _ = _act(modulated, mem, inputs)
    for kw in (dict(), dict(unroll_steps=True, presplit=True, split_attn=True)):
        fused = Pi05Policy(modulated.cfg, modulated.params, modulated.norm_stats, dtype="float32",
                           buckets=BUCKETS, fused_denoise=True, **kw)
        b, _ = _act(fused, mem, inputs)
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)
