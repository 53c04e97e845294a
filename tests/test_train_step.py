"""The training objective and its parts against openpi's golden data and NumPy references.

The loss through the training path (zero-initialised modulator over memory frames encoded as at
evaluation) equals openpi's ``compute_loss`` on the golden tiny model; the memory the step builds
from 32 frames is the policy's own memory of those frames; the optimiser's schedule, the EMA, the
subgoal dropout, the sampler, the FLOP count and LoRA are checked against NumPy / traced values.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ledger_jax.train import config as TC
from ledger_jax.train import data as D
from ledger_jax.train import optimizer as OPT
from ledger_jax.train import step as ST
from policies.pi05 import config as C
from policies.pi05 import lora as LO
from policies.pi05 import model as M
from policies.pi05 import modulator as MOD
from policies.pi05.params import MODULATOR_KEY, flatten, init_params_numpy, unflatten
from policies.pi05.tokenizer import format_prompt
from test_pi05_golden import golden  # noqa: F401  (the golden data's module fixture)

F32_TOL = 1e-4


@pytest.fixture(scope="module")
def golden_loss(golden):
    """(loss with pads, per-sample loss) of the training path on the golden inputs, for a given film."""
    cfg = C.get_config("tiny")
    params = unflatten({k[len("params/"):]: jnp.asarray(v) for k, v in golden.items() if k.startswith("params/")})
    params[MODULATOR_KEY] = init_params_numpy(cfg, 3, modulator=True)[MODULATOR_KEY]
    cams = C.IMAGE_KEYS
    obs = M.Observation(tuple(jnp.asarray(golden[f"inputs/image/{c}"]) for c in cams),
                        tuple(jnp.asarray(golden[f"inputs/image_mask/{c}"]) for c in cams),
                        jnp.asarray(golden["inputs/tokenized_prompt"]),
                        jnp.asarray(golden["inputs/tokenized_prompt_mask"]))
    rng = np.random.default_rng(0)
    memory = jnp.asarray(rng.integers(0, 256, (2, cfg.modulator.num_frames, 32, 32, 3), dtype=np.uint8))
    pad = jnp.asarray(np.arange(cfg.action_horizon)[None] >= np.array([[10], [6]]))

    @jax.jit
    def run(params, pad):
        mod = ST.memory_inputs(params, memory, cfg, jnp.float32, memory_grad=False)
        return ST.flow_matching_loss(params, obs, mod, jnp.asarray(golden["inputs/actions"]), pad,
                                     jnp.asarray(golden["rng/loss_noise"]), jnp.asarray(golden["rng/loss_time"]),
                                     cfg, jnp.float32)

    def loss(film_scale=0.0, padded=False):
        p = jax.tree.map(lambda x: x, params)
        film = p[MODULATOR_KEY]["layers"]["film"]
        film["kernel"] = film_scale * jnp.asarray(rng.standard_normal(film["kernel"].shape), jnp.float32)
        with jax.default_matmul_precision("highest"):
            out = run(p, pad if padded else jnp.zeros_like(pad))
        return jax.tree.map(np.asarray, out)
    return loss


def test_training_loss_is_openpis_compute_loss(golden, golden_loss):
    """Zero-initialised film: the modulator is the identity and the loss is openpi's, exactly averaged
    over the chunk steps inside the episode (no pads: the plain mean; pads: a masked mean)."""
    want = golden["outputs/loss"].astype(np.float64)          # [B, H] per (sample, step)
    loss, per_sample = golden_loss()
    assert abs(float(loss) - want.mean()) <= F32_TOL * abs(want.mean())
    np.testing.assert_allclose(per_sample, want.mean(1), rtol=F32_TOL)
    loss_p, per_p = golden_loss(padded=True)
    valid = np.arange(want.shape[1])[None] < np.array([[10], [6]])
    assert abs(float(loss_p) - want[valid].mean()) <= F32_TOL * want[valid].mean()
    np.testing.assert_allclose(per_p, [want[0, :10].mean(), want[1, :6].mean()], rtol=F32_TOL)
    # the comparison can fail: a non-zero film makes the memory frames change the loss
    assert abs(float(golden_loss(film_scale=0.5)[0]) - want.mean()) > 100 * F32_TOL * want.mean()


def test_memory_frames_enter_as_the_policy_memory():
    """The step's memory tokens of 32 frames = the policy's memory tokens after it cached those frames
    at the sampled indices (same encoder, pool, in_proj, embeddings)."""
    from policies.pi05.policy import _jitted_add
    cfg = C.get_config("micro")
    params = init_params_numpy(cfg, 1, modulator=True)
    rng = np.random.default_rng(2)
    t = 40
    frames = rng.integers(0, 256, (1, t + 1, 64, 64, 3), dtype=np.uint8)
    idx = np.linspace(0, t, 32).astype(int)
    mem = MOD.init_memory(cfg, 1, jnp.float32)
    add = _jitted_add(cfg, "float32")
    for f in range(t + 1):
        mem = add(params, mem, jnp.asarray(frames[:, f]), jnp.ones(1, bool))
    mp = params[MODULATOR_KEY]
    want = MOD.layer_inputs(mp, MOD.memory_tokens(mp, mem, cfg, jnp.float32), jnp.float32)
    np.testing.assert_array_equal(np.asarray(MOD.sample_indices(mem.count, 32))[0], idx)
    got = jax.jit(lambda p, x: ST.memory_inputs(p, x, cfg, jnp.float32, memory_grad=False))(
        params, jnp.asarray(frames[:, idx]))
    for name in ("k", "v"):
        np.testing.assert_allclose(np.asarray(getattr(got, name)), np.asarray(getattr(want, name)), rtol=1e-5,
                                   atol=1e-5)
    # the check can fail: the frames of other indices give other keys
    other = jax.jit(lambda p, x: ST.memory_inputs(p, x, cfg, jnp.float32, memory_grad=False))(
        params, jnp.asarray(frames[:, idx[::-1]]))
    assert np.abs(np.asarray(other.k) - np.asarray(want.k)).max() > 1e-2


def test_noise_and_time_are_openpis_draws():
    noise, time = ST.noise_and_time(jax.random.key(0), (20_000, 2, 3))
    t = np.asarray(time)
    assert t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1): mean 0.6, P(x < 0.5) = 0.5^1.5; scaled by 0.999, shifted by 0.001
    assert abs(t.mean() - (0.6 * 0.999 + 0.001)) < 0.01
    assert abs((t < 0.5 * 0.999 + 0.001).mean() - 0.5 ** 1.5) < 0.01
    assert abs(float(np.asarray(noise).std()) - 1.0) < 0.02


def test_schedule_is_warmup_then_cosine():
    tcfg = TC.get("tiny").replace(lr=1e-3, warmup=10, decay_steps=110, decay_lr=1e-4)
    lr = OPT.schedule(tcfg)
    init = 1e-3 / 11
    for s in (0, 5, 10, 50, 110, 200):
        if s <= 10:
            want = init + (1e-3 - init) * s / 10
        else:
            frac = min(s - 10, 100) / 100
            want = 1e-4 + (1e-3 - 1e-4) * 0.5 * (1 + np.cos(np.pi * frac))
        assert abs(float(lr(s)) - want) < 1e-9, s


def test_adamw_clip_and_ema_against_numpy():
    tcfg = TC.get("tiny").replace(lr=1e-2, warmup=0, decay_steps=10, decay_lr=1e-2, clip=1.0, ema_decay=0.9,
                                  weight_decay=0.1)
    p = {"w": jnp.asarray([1.0, -2.0, 3.0])}
    g = {"w": jnp.asarray([3.0, 4.0, 0.0])}        # norm 5 -> clipped to 1: [0.6, 0.8, 0]
    tx = OPT.make(tcfg)
    upd, _ = tx.update(g, tx.init(p), p)
    gc = np.array([0.6, 0.8, 0.0])
    m, v = 0.1 * gc, 0.05 * gc ** 2
    mhat, vhat = m / 0.1, v / 0.05
    want = -1e-2 * (mhat / (np.sqrt(vhat) + 1e-8) + 0.1 * np.array([1.0, -2.0, 3.0]))
    np.testing.assert_allclose(np.asarray(upd["w"]), want, rtol=1e-5)
    ema = OPT.ema_update({"w": jnp.zeros(3)}, p, 0.9)
    np.testing.assert_allclose(np.asarray(ema["w"]), 0.1 * np.array([1.0, -2.0, 3.0]), rtol=1e-6)


def test_subgoal_dropout_rates_and_the_empty_subgoal():
    tcfg = TC.get("tiny").replace(dropout=TC.parse_dropout("PickXtimes=0.5", TC.get("tiny").dropout))
    tasks = ["PickXtimes", "BinFill", "VideoUnmask", "MoveCube"] * 500
    suites = ["Counting", "Counting", "Permanence", "Imitation"] * 500
    drops = np.stack([D.dropout_mask(tasks, suites, tcfg, s) for s in range(20)])
    rates = [drops[:, i::4].mean() for i in range(4)]
    np.testing.assert_allclose(rates, [0.5, 0.9, 0.15, 0.9], atol=0.02)
    assert not np.array_equal(drops[0], drops[1])                                   # a new draw each step
    np.testing.assert_array_equal(D.dropout_mask(tasks, suites, tcfg, 3), drops[3])  # and the same on resume
    with pytest.raises(TC.TrainConfigError, match="closest: 'PickXtimes'"):
        TC.parse_dropout("PickXtime=0.3")
    # a dropped subgoal is exactly the planner's empty subgoal
    from ledger_jax.train import tokenizer as TOK
    from policies.pi05 import PromptTokenizer
    tok = PromptTokenizer(TOK.SHIPPED_MODEL, 128)
    state = np.linspace(-0.9, 0.9, 8)
    a = tok.tokenize("pick up the red cube", "", state)
    assert "\nCurrent Subgoal: , State: " in format_prompt("pick up the red cube", "", state)
    want = tok.encode_text(format_prompt("pick up the red cube", "", state))
    np.testing.assert_array_equal(a[0], want[0])
    b = tok.tokenize("pick up the red cube", "press the button at <40, 200> to stop", state)
    assert a[1].sum() < b[1].sum()


def test_sampler_is_an_epoch_permutation_and_a_function_of_the_step():
    samples = np.stack([np.arange(10), np.arange(10) + 100], 1)
    s = D.StepSampler(samples, 4, seed=3)
    rows = np.concatenate([s(k) for k in range(5)])          # 20 rows: epochs 0 and 1
    assert sorted(rows[:10, 0].tolist()) == list(range(10))
    assert sorted(rows[10:20, 0].tolist()) == list(range(10))
    assert not np.array_equal(rows[:10], rows[10:20])
    np.testing.assert_array_equal(D.StepSampler(samples, 4, seed=3)(3), s(3))
    assert not np.array_equal(D.StepSampler(samples, 4, seed=4)(0), s(0))


@pytest.mark.parametrize("name", ["micro", "pi05"])
def test_train_flops_equal_the_traced_matmuls(name):
    """The MFU numerator: the analytic forward count = every dot/conv of the traced training loss."""
    from policies.pi05.flops import jaxpr_matmul_flops, train_forward_flops, train_step_flops
    from policies.pi05.params import init_params
    tcfg = TC.get("tiny").replace(model=name, dtype="float32")
    cfg = tcfg.model_config()
    S = jax.ShapeDtypeStruct
    params = jax.eval_shape(lambda k: init_params(cfg, k, modulator=True), jax.random.key(0))
    B, T, R, N = 2, cfg.max_token_len, 256, cfg.modulator.num_frames
    batch = ST.Batch(S((B, T), jnp.int32), S((B, T), bool), S((B, 20, cfg.action_dim), jnp.float32), S((B, 20), bool),
                     S((B, R, R, 3), jnp.uint8), S((B, R, R, 3), jnp.uint8), S((B, N, R, R, 3), jnp.uint8))
    got = jaxpr_matmul_flops(lambda p, b: ST.loss_fn(p, {}, b, None, jax.random.key(0), cfg=cfg, tcfg=tcfg),
                             params, batch)
    fwd = train_forward_flops(cfg, text_len=T)
    assert got == B * sum(fwd.values())
    step = train_step_flops(cfg, text_len=T)
    assert step["total"] == 3 * step["forward"] - 2 * (fwd["resize"] + fwd["siglip_memory"])


def test_lora_paths_freeze_filter_and_merge():
    cfg = C.get_config("micro")
    specs = LO.lora_specs(cfg)
    assert specs["PaliGemma/llm/layers/attn/q_einsum/lora_a"][0] == (2, 4, 32, 16)
    assert specs["PaliGemma/llm/layers/attn/attn_vec_einsum_1/lora_b"][0] == (2, 4, 32, 32)
    assert specs["PaliGemma/llm/layers/mlp_1/gating_einsum_lora_b"][0] == (2, 2, 32, 64)
    assert LO.is_frozen("PaliGemma/llm/layers/mlp/linear")
    assert not LO.is_frozen("PaliGemma/llm/layers/mlp/linear_lora_a")
    assert not LO.is_frozen("PaliGemma/img/head/kernel") and not LO.is_frozen("memory_modulator/in_proj/kernel")
    params = init_params_numpy(cfg, 0)
    lo = {k: 10 * v for k, v in LO.init_lora(cfg, 1).items()}
    flat = {**flatten(params), **{k: jnp.asarray(v) for k, v in lo.items()}}
    merged = flatten(LO.merge(unflatten(flat)))
    # openpi's attn_vec equations contract b over the heads: delta[l,n,h,d] = sum_r a[l,n,h,r] * sum_m b[l,m,r,d]
    node = "PaliGemma/llm/layers/attn/attn_vec_einsum"
    a, b = lo[node + "/lora_a"], lo[node + "/lora_b"]
    want = flat["PaliGemma/llm/layers/attn/attn_vec_einsum/w"] + np.einsum("lnhr,lrd->lnhd", a, b.sum(1))
    np.testing.assert_allclose(np.asarray(merged["PaliGemma/llm/layers/attn/attn_vec_einsum/w"]), want, rtol=1e-5,
                               atol=1e-6)
    a, b = lo["PaliGemma/llm/layers/attn/q_einsum_1/lora_a"], lo["PaliGemma/llm/layers/attn/q_einsum_1/lora_b"]
    want = flat["PaliGemma/llm/layers/attn/q_einsum_1/w"] + np.einsum("lndr,lnrh->lndh", a, b)
    np.testing.assert_allclose(np.asarray(merged["PaliGemma/llm/layers/attn/q_einsum_1/w"]), want, rtol=1e-5,
                               atol=1e-6)
    # and the forward pass through the LoRA path equals the merged weights'
    rng = np.random.default_rng(0)
    obs = M.Observation((jnp.asarray(rng.uniform(-1, 1, (2, 56, 56, 3)), jnp.float32),) * 2, (jnp.ones(2, bool),) * 2,
                        jnp.asarray(rng.integers(0, 1000, (2, 128)), jnp.int32), jnp.ones((2, 128), bool))
    x = [jnp.asarray(rng.normal(size=(2, 20, 32)), jnp.float32) for _ in range(2)]
    fn = jax.jit(lambda p: M.compute_loss(p, obs, x[0], x[1], jnp.array([0.3, 0.7]), cfg, jnp.float32))
    with jax.default_matmul_precision("highest"):
        l_lora, l_merged, l_base = fn(unflatten(flat)), fn(unflatten(merged)), fn(params)
    np.testing.assert_allclose(np.asarray(l_lora), np.asarray(l_merged), rtol=1e-4, atol=1e-5)
    assert np.abs(np.asarray(l_lora) - np.asarray(l_base)).max() > 1e-2


def test_config_registry_errors():
    with pytest.raises(TC.TrainConfigError, match="closest: 'tiny'"):
        TC.get("tinny")
    with pytest.raises(TC.TrainConfigError, match="field 'images'.*closest: 'device'"):
        TC.get("tiny").replace(images="devices")
    with pytest.raises(TC.TrainConfigError, match="closest: 'batch'"):
        TC.from_mapping({"name": "tiny", "batchsize": 3})
    cfg = C.get_config("mid")
    assert C.Pi05Config.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="config.llm: unknown field 'widht'"):
        C.Pi05Config.from_dict({**cfg.to_dict(), "llm": {**cfg.to_dict()["llm"], "widht": 3}})


def test_openpi_lora_checkpoint_loads_with_the_adapters_folded_in(tmp_path):
    from policies.pi05 import load_params, save_params
    cfg = C.get_config("micro")
    params = init_params_numpy(cfg, 0)
    lo = {k: jnp.asarray(10 * v) for k, v in LO.init_lora(cfg, 1).items()}
    tree = unflatten({**flatten(params), **lo})
    save_params(tmp_path / "p", tree, nnx_value=True)
    got, want = flatten(load_params(tmp_path / "p", cfg)), flatten(LO.merge(tree))
    assert sorted(got) == sorted(want) and not any(LO.is_lora(k) for k in got)
    for k in want:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-6, err_msg=k)
    k = "PaliGemma/llm/layers/mlp/linear"
    assert np.abs(np.asarray(got[k]) - np.asarray(flatten(params)[k])).max() > 1e-3
