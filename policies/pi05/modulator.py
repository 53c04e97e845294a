"""The frame-sampling modulator (paper Eq. 3; RoboMME's FrameSamp+Modul), device code.

Memory: every front frame the policy sees (demonstration frames included) is encoded once by
SigLIP, average-pooled from the 16x16 token grid to ``pool x pool`` tokens, projected to the
action-expert width (``in_proj``) and written to a per-episode frame cache ``[capacity, pool^2, W]``.
A query samples ``N = 32`` cached frames at ``np.linspace(0, t, N).astype(int)`` (t = index of
the newest frame), adds spatial (token-in-frame) and temporal (sample slot) embeddings and an
RMSNorm, and projects the resulting ``N * pool^2`` memory tokens to per-layer keys/values once per
action chunk. Inside every action-expert layer, the pre-FFN norm output ``h`` cross-attends
(``num_heads`` heads) to them and ``f`` (``film``, zero-initialised) gives
``(gamma, beta) = (1, 0) + f(.)``: ``h <- gamma * h + beta`` (``policies.pi05.model.modulate``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from policies.pi05.config import Pi05Config
from policies.pi05.model import F32, ModLayer, dense


class FrameMemory(NamedTuple):
    """Per-episode frame cache, batched on the leading axis."""
    frames: jax.Array  # [B, capacity, pool^2, W] pooled, projected SigLIP tokens
    count: jax.Array   # [B] int32 frames written so far


def init_memory(cfg: Pi05Config, batch: int, dtype) -> FrameMemory:
    m = cfg.modulator
    return FrameMemory(jnp.zeros((batch, m.capacity, m.pool * m.pool, cfg.expert.width), dtype),
                       jnp.zeros((batch,), jnp.int32))


def pool_tokens(tokens, cfg: Pi05Config):
    """[B, g*g, D] SigLIP tokens (row-major grid) -> [B, pool*pool, D] by block averaging."""
    g, p = cfg.siglip.grid, cfg.modulator.pool
    B, _, D = tokens.shape
    x = tokens.astype(F32).reshape(B, p, g // p, p, g // p, D)
    return x.mean(axis=(2, 4)).reshape(B, p * p, D)


def frame_features(mp, siglip_tokens, cfg: Pi05Config, dtype):
    """What the frame cache stores for one frame: pooled tokens through ``in_proj``."""
    return dense(pool_tokens(siglip_tokens, cfg), mp["in_proj"], dtype)


def push(memory: FrameMemory, feats, valid) -> FrameMemory:
    """Append ``feats`` [B, pool^2, W] where ``valid`` [B]; a full cache keeps its last slot rewritten."""
    cap = memory.frames.shape[1]
    idx = jnp.minimum(memory.count, cap - 1)

    def one(frames, i, f, ok):
        old = jax.lax.dynamic_index_in_dim(frames, i, 0, keepdims=False)
        return jax.lax.dynamic_update_index_in_dim(frames, jnp.where(ok, f.astype(frames.dtype), old), i, 0)

    frames = jax.vmap(one)(memory.frames, idx, feats, valid)
    return FrameMemory(frames, memory.count + valid.astype(jnp.int32))


def sample_indices(count, num_frames: int):
    """``np.linspace(0, t, N).astype(int)`` with t = count - 1, in exact integer arithmetic."""
    t = jnp.maximum(count - 1, 0)[:, None]
    i = jnp.arange(num_frames, dtype=jnp.int32)[None, :]
    return (i * t) // (num_frames - 1)


def sampled_frames(memory: FrameMemory, cfg: Pi05Config):
    """[B, N, pool^2, W]: the cached frames at ``sample_indices``."""
    idx = sample_indices(memory.count, cfg.modulator.num_frames)  # [B, N]
    return jnp.take_along_axis(memory.frames, idx[:, :, None, None], axis=1)


def embed_memory(mp, frames, dtype):
    """[B, N, pool^2, W] sampled frame features -> [B, N * pool^2, W] memory tokens: spatial +
    temporal embeddings, RMS-normalised. Training calls it on frames it encoded itself."""
    x = frames.astype(F32)
    x = x + mp["spatial_pos"].astype(F32)[None, None] + mp["temporal_pos"].astype(F32)[None, :, None]
    B, N, P2, W = x.shape
    x = x.reshape(B, N * P2, W)
    var = jnp.mean(jnp.square(x), axis=-1, keepdims=True)
    x = x * jax.lax.rsqrt(var + 1e-6) * (1 + mp["mem_norm"]["scale"].astype(F32))
    return x.astype(dtype)


def memory_tokens(mp, memory: FrameMemory, cfg: Pi05Config, dtype):
    """[B, N * pool^2, W]: the sampled frames with spatial + temporal embeddings, RMS-normalised."""
    return embed_memory(mp, sampled_frames(memory, cfg), dtype)


def layer_inputs(mp, mem_tokens, dtype) -> ModLayer:
    """Per-layer memory keys/values (computed once per chunk) and the layers' query/out/film weights."""
    lp = mp["layers"]
    k = jnp.einsum("bsd,ldnk->lbsnk", mem_tokens, lp["key"]["kernel"].astype(dtype))
    v = jnp.einsum("bsd,ldnk->lbsnk", mem_tokens, lp["value"]["kernel"].astype(dtype))
    return ModLayer(k=k, v=v, query=lp["query"]["kernel"], out=lp["out"]["kernel"],
                    film_kernel=lp["film"]["kernel"], film_bias=lp["film"]["bias"])
