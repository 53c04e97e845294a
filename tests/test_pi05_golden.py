"""The pi0.5 port against openpi's own outputs (tests/data/golden/pi05_tiny.npz, openpi 15a9616).

float32 with highest matmul precision: every intermediate within 1e-4 relative error (max abs
difference over max abs reference), on valid prefix positions where the golden README says so.
bfloat16 compute: within 2e-2 of openpi's bf16 outputs (openpi's own bf16 vs f32 gap is ~1e-2).
One jitted function per dtype computes every stage, shared through module-scoped fixtures.
"""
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
        t = loss_time[:, None, None]
        x_t = t * loss_noise + (1 - t) * actions
        out = M.joint_forward(params, obs, x_t, loss_time, cfg, dtype)
        out["siglip_tokens"] = M.embed_images(params, obs, cfg, dtype)
        out["text_embeddings"] = M.embed_text(params, obs.tokens, dtype)
        out["x_t"] = x_t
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


@pytest.mark.parametrize("name", ["x_t", "adarms_cond", "suffix_tokens", "suffix_out", "v_t", "loss",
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
