"""The parameter tree of the port: openpi's tree path for path, plus the modulator's own subtree.

Paths and shapes follow ``Pi0Config(pi05=True).create`` at openpi 15a9616
(tests/data/golden/pi05_param_shapes.json): ``PaliGemma/img`` (SigLIP, scanned blocks stacked on a
leading depth axis), ``PaliGemma/llm`` (both Gemma experts; the action expert's names carry the
``_1`` suffix), ``action_in_proj``, ``time_mlp_in``, ``time_mlp_out``, ``action_out_proj``.
The frame-sampling modulator lives under ``memory_modulator`` so openpi checkpoints load unchanged.
"""
from __future__ import annotations

import math
from typing import Dict, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from policies.pi05.config import Pi05Config

MODULATOR_KEY = "memory_modulator"

# init kinds: "normal" (std 1/sqrt(fan_in)), "zeros", "embed" (std 1), "pos" (std 1/sqrt(width))
Spec = Tuple[Tuple[int, ...], str, int]


def _siglip_specs(cfg: Pi05Config) -> Dict[str, Spec]:
    s, d = cfg.siglip, cfg.siglip.depth
    w, m, h = s.width, s.mlp_dim, s.num_heads
    hd = w // h
    blk = "Transformer/encoderblock/"
    out = {
        "embedding/kernel": ((s.patch, s.patch, 3, w), "normal", s.patch * s.patch * 3),
        "embedding/bias": ((w,), "zeros", 1),
        "pos_embedding": ((1, s.tokens, w), "pos", w),
        "head/kernel": ((w, cfg.llm.width), "normal", w),
        "head/bias": ((cfg.llm.width,), "zeros", 1),
        "Transformer/encoder_norm/scale": ((w,), "ones", 1),
        "Transformer/encoder_norm/bias": ((w,), "zeros", 1),
    }
    for ln in ("LayerNorm_0", "LayerNorm_1"):
        out[blk + ln + "/scale"] = ((d, w), "ones", 1)
        out[blk + ln + "/bias"] = ((d, w), "zeros", 1)
    out[blk + "MlpBlock_0/Dense_0/kernel"] = ((d, w, m), "normal", w)
    out[blk + "MlpBlock_0/Dense_0/bias"] = ((d, m), "zeros", 1)
    out[blk + "MlpBlock_0/Dense_1/kernel"] = ((d, m, w), "normal", m)
    out[blk + "MlpBlock_0/Dense_1/bias"] = ((d, w), "zeros", 1)
    mha = blk + "MultiHeadDotProductAttention_0/"
    for n in ("query", "key", "value"):
        out[mha + n + "/kernel"] = ((d, w, h, hd), "normal", w)
        out[mha + n + "/bias"] = ((d, h, hd), "zeros", 1)
    out[mha + "out/kernel"] = ((d, h, hd, w), "normal", w)
    out[mha + "out/bias"] = ((d, w), "zeros", 1)
    return {"PaliGemma/img/" + k: v for k, v in out.items()}


def _llm_specs(cfg: Pi05Config) -> Dict[str, Spec]:
    L = cfg.llm.depth
    out = {"embedder/input_embedding": ((cfg.vocab_size, cfg.llm.width), "embed", 1),
           "final_norm/scale": ((cfg.llm.width,), "zeros", 1)}
    e = cfg.expert
    out["final_norm_1/Dense_0/kernel"] = ((e.width, 3 * e.width), "normal", e.width)
    out["final_norm_1/Dense_0/bias"] = ((3 * e.width,), "zeros", 1)
    for i, g in enumerate((cfg.llm, cfg.expert)):
        sfx = "" if i == 0 else f"_{i}"
        D, N, K, H, F = g.width, g.num_heads, g.num_kv_heads, g.head_dim, g.mlp_dim
        out[f"layers/attn/q_einsum{sfx}/w"] = ((L, N, D, H), "normal", D)
        out[f"layers/attn/kv_einsum{sfx}/w"] = ((L, 2, K, D, H), "normal", D)
        out[f"layers/attn/attn_vec_einsum{sfx}/w"] = ((L, N, H, D), "normal", N * H)
        out[f"layers/mlp{sfx}/gating_einsum"] = ((L, 2, D, F), "normal", D)
        out[f"layers/mlp{sfx}/linear"] = ((L, F, D), "normal", F)
        for norm in ("pre_attention_norm", "pre_ffw_norm"):
            if i == 0:
                out[f"layers/{norm}/scale"] = ((L, D), "zeros", 1)
            else:  # adaRMS: Dense(cond -> 3*width); random here (openpi zero-inits: gates 0, expert inert)
                out[f"layers/{norm}{sfx}/Dense_0/kernel"] = ((L, D, 3 * D), "normal", D)
                out[f"layers/{norm}{sfx}/Dense_0/bias"] = ((L, 3 * D), "zeros", 1)
    return {"PaliGemma/llm/" + k: v for k, v in out.items()}


def _head_specs(cfg: Pi05Config) -> Dict[str, Spec]:
    W, A = cfg.expert.width, cfg.action_dim
    return {
        "action_in_proj/kernel": ((A, W), "normal", A), "action_in_proj/bias": ((W,), "zeros", 1),
        "time_mlp_in/kernel": ((W, W), "normal", W), "time_mlp_in/bias": ((W,), "zeros", 1),
        "time_mlp_out/kernel": ((W, W), "normal", W), "time_mlp_out/bias": ((W,), "zeros", 1),
        "action_out_proj/kernel": ((W, A), "normal", W), "action_out_proj/bias": ((A,), "zeros", 1),
    }


def modulator_specs(cfg: Pi05Config) -> Dict[str, Spec]:
    """Frame-sampling modulator (paper Eq. 3). ``film`` is f^k: zero-initialised, so (gamma, beta) = (1, 0)."""
    m, W, L = cfg.modulator, cfg.expert.width, cfg.expert.depth
    h = m.num_heads
    hd = W // h
    out = {
        "in_proj/kernel": ((cfg.llm.width, W), "normal", cfg.llm.width),
        "in_proj/bias": ((W,), "zeros", 1),
        "spatial_pos": ((m.pool * m.pool, W), "pos", W),
        "temporal_pos": ((m.num_frames, W), "pos", W),
        "mem_norm/scale": ((W,), "zeros", 1),
        "layers/query/kernel": ((L, W, h, hd), "normal", W),
        "layers/key/kernel": ((L, W, h, hd), "normal", W),
        "layers/value/kernel": ((L, W, h, hd), "normal", W),
        "layers/out/kernel": ((L, h, hd, W), "normal", W),
        "layers/film/kernel": ((L, W, 2 * W), "zeros", 1),
        "layers/film/bias": ((L, 2 * W), "zeros", 1),
    }
    return {MODULATOR_KEY + "/" + k: v for k, v in out.items()}


def param_specs(cfg: Pi05Config, *, modulator: bool = False) -> Dict[str, Spec]:
    """Flat ``{'/'-path: (shape, init kind, fan_in)}``; openpi's tree unless ``modulator``."""
    out = {**_siglip_specs(cfg), **_llm_specs(cfg), **_head_specs(cfg)}
    if modulator:
        out.update(modulator_specs(cfg))
    return dict(sorted(out.items()))


def init_params(cfg: Pi05Config, key: jax.Array, *, dtype=jnp.float32, modulator: bool = False) -> dict:
    """Random parameters as a nested dict (jit it to allocate directly on device in ``dtype``).

    Not openpi's exact initialisers (a port never needs to reproduce them): matrices are
    normal(0, 1/sqrt(fan_in)), norms start as in openpi, the adaRMS Dense layers are random (openpi's
    zeros would gate every action-expert layer shut) and the modulator's ``film`` is zero.
    A ``jax.random.key(seed, impl="rbg")`` key compiles far faster than threefry for ~100 leaves.
    """
    specs = param_specs(cfg, modulator=modulator)
    keys = jax.random.split(key, len(specs))
    flat = {}
    for k, (path, (shape, kind, fan_in)) in zip(keys, specs.items()):
        if kind == "zeros":
            flat[path] = jnp.zeros(shape, dtype)
        elif kind == "ones":
            flat[path] = jnp.ones(shape, dtype)
        else:
            std = {"normal": 1.0 / math.sqrt(fan_in), "embed": 1.0, "pos": 1.0 / math.sqrt(fan_in)}[kind]
            flat[path] = (std * jax.random.normal(k, shape, jnp.float32)).astype(dtype)
    return unflatten(flat)


def init_params_numpy(cfg: Pi05Config, seed: int = 0, *, dtype=np.float32, modulator: bool = False) -> dict:
    """``init_params``' distributions drawn on the host with NumPy: no XLA compile (CPU tests)."""
    rng = np.random.default_rng(seed)
    flat = {}
    for path, (shape, kind, fan_in) in param_specs(cfg, modulator=modulator).items():
        if kind in ("zeros", "ones"):
            flat[path] = np.full(shape, 1.0 if kind == "ones" else 0.0, np.float32)
        else:
            std = 1.0 if kind == "embed" else 1.0 / math.sqrt(fan_in)
            flat[path] = (std * rng.standard_normal(shape, dtype=np.float32))
        flat[path] = jnp.asarray(flat[path].astype(dtype))
    return unflatten(flat)


def unflatten(flat: Dict[str, object]) -> dict:
    return traverse_util.unflatten_dict({tuple(k.split("/")): v for k, v in flat.items()})


def flatten(tree: dict) -> Dict[str, object]:
    return {"/".join(k): v for k, v in traverse_util.flatten_dict(tree).items()}


def shapes_json(cfg: Pi05Config, *, modulator: bool = False) -> Dict[str, list]:
    """``{path: [shape, dtype]}`` from ``jax.eval_shape`` (no weights are allocated)."""
    abstract = jax.eval_shape(lambda k: init_params(cfg, k, modulator=modulator), jax.random.key(0))
    return {p: [list(a.shape), str(a.dtype)] for p, a in sorted(flatten(abstract).items())}


def count_params(tree: dict) -> int:
    return int(sum(np.prod(np.shape(x)) for x in jax.tree.leaves(tree)))
