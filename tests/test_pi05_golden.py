"""The pi0.5 port against openpi's own outputs (tests/data/golden/pi05_tiny.npz, openpi 15a9616).

float32 with highest matmul precision: every intermediate within 1e-4 relative error (max abs
difference over max abs reference), on valid prefix positions where the golden README says so.
bfloat16 compute: within 2e-2 of openpi's bf16 outputs (loose), and, tighter, an RMS error below
BF16_GAP_FRAC of openpi's own float32-vs-bfloat16 gap on every output where the two differ (so the
float32 path where bfloat16 is asked fails it). One jitted function per dtype computes every stage,
shared through module-scoped fixtures."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from policies.pi05 import config as C
from policies.pi05 import model as M
from policies.pi05 import params as P
from datafiles import data_file

F32_TOL = 1e-4
BF16_TOL = 2e-2
# The port's bf16 outputs must sit closer to openpi's bf16 outputs than openpi's own f32 outputs do.
# Measured here (RMS, relative; CPU): the port's bf16 path is at 0.55-0.86 of the gap (prefix_tokens
# 0.55, v_t 0.74, sample_actions_1 0.66, sample_actions_10 0.68, loss 0.86); float32 is at 1.00. The
# floor is not 0: openpi's golden bf16 data ran eagerly (every op rounded) and the port is jitted
# (openpi's own bf16 loss moves by 8.2e-3 between eager and jit, pi05_tiny.json self_checks).
BF16_GAP_FRAC = 0.9
BF16_GAPPED = ["prefix_tokens", "v_t", "loss", "sample_actions_1", "sample_actions_10"]


@pytest.fixture(scope="module")
def golden():
    z = np.load(data_file("golden", "pi05_tiny.npz"))
    return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def cfg():
    return C.get_config("tiny")


@pytest.fixture(scope="module")
def params(golden, cfg):
    flat = {k[len("params/"):]: v for k, v in golden.items() if k.startswith("params/")}
    return P.unflatten({k: jnp.asarray(v) for k, v in flat.items()})


def _obs(g):
    cams = C.IMAGE_KEYS
    return M.Observation(tuple(jnp.asarray(g[f"inputs/image/{c}"]) for c in cams),
                         tuple(jnp.asarray(g[f"inputs/image_mask/{c}"]) for c in cams),
                         jnp.asarray(g["inputs/tokenized_prompt"]), jnp.asarray(g["inputs/tokenized_prompt_mask"]))


def _all_stages(cfg, dtype):
    def run(params, obs, actions, loss_noise, loss_time, sample_noise):
        x_t, u_t = M.flow_targets(actions, loss_noise, loss_time)
        out = M.joint_forward(params, obs, x_t, loss_time, cfg, dtype)
        out["siglip_tokens"] = M.embed_images(params, obs, cfg, dtype)
        out["text_embeddings"] = M.embed_text(params, obs.tokens, dtype)
        out["x_t"], out["u_t"] = x_t, u_t
        out["loss"] = M.compute_loss(params, obs, actions, loss_noise, loss_time, cfg, dtype)
        po, kv, pm = M.fill_kv_cache(params, obs, cfg, dtype)
        out["prefix_only_out"], out["kv_cache_k"], out["kv_cache_v"] = po, kv[0], kv[1]
        out["v_t_cached"] = M.cached_velocity(params, kv, pm, x_t, loss_time, cfg, dtype)
        out["sample_actions_1"] = M.denoise(params, kv, pm, sample_noise, cfg, dtype, 1)
        out["sample_actions_10"] = M.denoise(params, kv, pm, sample_noise, cfg, dtype, 10)
        out["sample_actions_10_fused"] = M.denoise_fused(params, kv, pm, sample_noise, cfg, dtype, 10)
        out["sample_actions_1_fused"] = M.denoise_fused(params, kv, pm, sample_noise, cfg, dtype, 1,
                                                        unroll_steps=True)
        return out
    return jax.jit(run)


def _run(golden, params, cfg, dtype):
    g = golden
    with jax.default_matmul_precision("highest"):
        out = _all_stages(cfg, dtype)(params, _obs(g), g["inputs/actions"], g["rng/loss_noise"],
                                      g["rng/loss_time"], g["rng/sample_noise"])
    return jax.tree.map(np.asarray, out)


@pytest.fixture(scope="module")
def port_f32(golden, params, cfg):
    return _run(golden, params, cfg, jnp.float32)


@pytest.fixture(scope="module")
def port_bf16(golden, params, cfg):
    return _run(golden, params, cfg, jnp.bfloat16)


def rms_rel(got, want):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, (got.shape, want.shape)
    return float(np.sqrt(np.mean((got - want) ** 2) / max(np.mean(want ** 2), 1e-60)))


def rel_err(got, want, valid=None):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, (got.shape, want.shape)
    if valid is not None:
        valid = np.broadcast_to(valid, got.shape)
        got, want = got[valid], want[valid]
    return float(np.abs(got - want).max() / max(np.abs(want).max(), 1e-30))


def test_param_paths_and_shapes_match_golden(golden, cfg):
    spec = P.shapes_json(cfg)
    flat = {k[len("params/"):]: v for k, v in golden.items() if k.startswith("params/")}
    assert sorted(flat) == sorted(spec)
    for k, v in flat.items():
        assert list(v.shape) == spec[k][0], k


def test_full_size_shapes_equal_openpi():
    with open(data_file("golden", "pi05_param_shapes.json")) as f:
        want = json.load(f)
    got = P.shapes_json(C.get_config("pi05"))
    assert got == want["flat"]
    assert sum(int(np.prod(s)) for s, _ in got.values()) == want["num_params_total"]


@pytest.mark.parametrize("cam", range(3))
def test_siglip_tokens(port_f32, golden, cam):
    name = C.IMAGE_KEYS[cam]
    assert rel_err(port_f32["siglip_tokens"][cam], golden[f"outputs/siglip_tokens/{name}"]) <= F32_TOL


def test_text_embeddings_and_prefix_tokens(port_f32, golden):
    assert rel_err(port_f32["text_embeddings"], golden["outputs/text_embeddings"]) <= F32_TOL
    assert rel_err(port_f32["prefix_tokens"], golden["outputs/prefix_tokens"]) <= F32_TOL


@pytest.mark.parametrize("name", ["prefix_mask", "prefix_ar_mask", "suffix_mask", "suffix_ar_mask",
                                  "attn_mask", "positions"])
def test_masks_and_positions_exact(port_f32, golden, name):
    np.testing.assert_array_equal(port_f32[name], golden[f"outputs/{name}"])


@pytest.mark.parametrize("name", ["x_t", "u_t", "adarms_cond", "suffix_tokens", "suffix_out", "v_t", "loss",
                                  "v_t_cached", "sample_actions_1", "sample_actions_10"])
def test_suffix_side_outputs(port_f32, golden, name):
    assert rel_err(port_f32[name], golden[f"outputs/{name}"]) <= F32_TOL


@pytest.mark.parametrize("name", ["prefix_out", "prefix_only_out", "kv_cache_k", "kv_cache_v"])
def test_prefix_outputs_on_valid_positions(port_f32, golden, name):
    valid = golden["outputs/prefix_mask"]  # [B, P]
    valid = valid[None, :, :, None, None] if name.startswith("kv") else valid[:, :, None]
    assert rel_err(port_f32[name], golden[f"outputs/{name}"], valid) <= F32_TOL


def test_suffix_positions_cached(golden):
    got = M.suffix_positions(jnp.asarray(golden["outputs/prefix_mask"]), jnp.asarray(golden["outputs/suffix_mask"]))
    np.testing.assert_array_equal(np.asarray(got), golden["outputs/suffix_positions_cached"])


@pytest.mark.parametrize("name", ["prefix_tokens", "suffix_tokens", "adarms_cond", "v_t", "loss",
                                  "sample_actions_1", "sample_actions_10"])
def test_bf16_outputs_loose(port_bf16, golden, name):
    assert rel_err(port_bf16[name], golden[f"outputs_bf16compute/{name}"]) <= BF16_TOL


@pytest.mark.parametrize("name", BF16_GAPPED + ["sample_actions_10_fused", "sample_actions_1_fused"])
def test_bf16_closer_to_openpi_bf16_than_openpi_f32(port_bf16, golden, name):
    ref = name.replace("_fused", "")
    want = golden[f"outputs_bf16compute/{ref}"]
    gap = rms_rel(golden[f"outputs/{ref}"], want)
    assert gap > 1e-3                                   # the two openpi runs differ: the check can tell them apart
    assert rms_rel(port_bf16[name], want) <= BF16_GAP_FRAC * gap


@pytest.mark.parametrize("name", BF16_GAPPED)
def test_f32_path_fails_the_bf16_check(port_f32, golden, name):
    """A port that ignores the compute dtype (float32 where bfloat16 is asked) is caught."""
    want = golden[f"outputs_bf16compute/{name}"]
    assert rms_rel(port_f32[name], want) > BF16_GAP_FRAC * rms_rel(golden[f"outputs/{name}"], want)
    assert rel_err(port_f32[name], want) <= BF16_TOL    # ... which the loose bound alone lets through


@pytest.mark.parametrize("name", ["suffix_tokens", "adarms_cond"])
def test_bf16_float32_heads_as_openpi(port_bf16, golden, name):
    """openpi computes the action-in projection and the time conditioning in float32 in its bf16 model
    too (its two runs agree exactly): so must the port."""
    np.testing.assert_array_equal(golden[f"outputs/{name}"], golden[f"outputs_bf16compute/{name}"])
    assert rel_err(port_bf16[name], golden[f"outputs_bf16compute/{name}"]) <= F32_TOL


def test_param_dtypes_match_golden_tree(golden, cfg, params, tmp_path):
    """Every parameter's dtype: openpi's tree (float32 for the tiny and the full model), the port's spec,
    the tree the port computes with, and the tree it loads back from an openpi-layout checkpoint."""
    from policies.pi05 import load_params, save_params
    with open(data_file("golden", "pi05_tiny.json")) as f:
        listed = {a["name"][len("params/"):]: a["dtype"] for a in json.load(f)["arrays"] if a["name"].startswith("params/")}
    want = {k[len("params/"):]: str(v.dtype) for k, v in golden.items() if k.startswith("params/")}
    assert listed == want
    assert {k: d for k, (_, d) in P.shapes_json(cfg).items()} == want
    assert {k: str(v.dtype) for k, v in P.flatten(params).items()} == want
    save_params(tmp_path / "params", params)
    assert {k: str(v.dtype) for k, v in P.flatten(load_params(tmp_path / "params", cfg)).items()} == want
    with open(data_file("golden", "pi05_param_shapes.json")) as f:
        full = json.load(f)["flat"]
    assert {d for _, d in full.values()} == {"float32"}
    assert {k: d for k, (_, d) in P.shapes_json(C.get_config("pi05")).items()} == {k: d for k, (_, d) in full.items()}


@pytest.mark.parametrize("port, steps, tol, prefix", [("port_f32", 10, F32_TOL, "outputs"),
                                                      ("port_f32", 1, F32_TOL, "outputs"),
                                                      ("port_bf16", 10, BF16_TOL, "outputs_bf16compute")])
def test_fused_denoise_matches_openpi(request, golden, port, steps, tol, prefix):
    """``denoise_fused`` (precomputed adaRMS, merged projections) reproduces openpi's sampling."""
    got = request.getfixturevalue(port)[f"sample_actions_{steps}_fused"]
    assert rel_err(got, golden[f"{prefix}/sample_actions_{steps}"]) <= tol


def test_check_can_fail(port_f32, golden):
    """The comparison is sensitive: one Euler step fewer is far outside the tolerance."""
    assert rel_err(port_f32["sample_actions_1"], golden["outputs/sample_actions_10"]) > 100 * F32_TOL


def test_shapes_cli_prints_openpi_tree(capsys):
    from policies.pi05.__main__ import main
    assert main(["shapes", "--config", "pi05"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    with open(data_file("golden", "pi05_param_shapes.json")) as f:
        assert json.loads(out) == json.load(f)["flat"]
    assert main(["shapes", "--config", "pi0"]) == 2
    assert "valid: pi05" in capsys.readouterr().err
