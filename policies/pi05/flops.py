"""Analytic matmul FLOPs of one action chunk (2 * m * n * k per matmul, attention QK^T and PV included).

Element-wise work (norms, softmax, RoPE, gelu) is left out: it is a few percent and is not what a
bf16 matmul ceiling measures. XLA's cost analysis counts a while-loop body once, so it cannot be
used for the 10-step denoising loop; this count is what the benchmark reports, and it equals
``jaxpr_matmul_flops`` of the jitted policy step exactly (tests/test_pi05_policy.py).
"""
from __future__ import annotations

from policies.pi05.config import GemmaConfig, Pi05Config


def siglip_flops(cfg: Pi05Config) -> int:
    s = cfg.siglip
    T, w, m = s.tokens, s.width, s.mlp_dim
    per_layer = 4 * 2 * T * w * w + 2 * 2 * T * w * m + 2 * 2 * T * T * w
    return 2 * T * s.patch * s.patch * 3 * w + s.depth * per_layer + 2 * T * w * cfg.llm.width


def prefix_flops(cfg: Pi05Config, prefix_len: int) -> int:
    g, P = cfg.llm, prefix_len
    NH, KH = g.num_heads * g.head_dim, g.num_kv_heads * g.head_dim
    per_layer = (2 * P * g.width * NH + 2 * P * g.width * 2 * KH + 2 * P * NH * g.width
                 + 3 * 2 * P * g.width * g.mlp_dim + 2 * 2 * P * P * NH)
    return g.depth * per_layer


def memory_flops(cfg: Pi05Config) -> int:
    """Per chunk: the new frame's in_proj and every layer's memory keys/values."""
    m, W = cfg.modulator, cfg.expert.width
    mt = m.num_frames * m.pool * m.pool
    return 2 * m.pool * m.pool * cfg.llm.width * W + cfg.expert.depth * 2 * 2 * mt * W * W


def denoise_step_flops(cfg: Pi05Config, prefix_len: int, modulator: bool) -> int:
    e, S, A = cfg.expert, cfg.action_horizon, cfg.action_dim
    W = e.width
    NH, KH = e.num_heads * e.head_dim, e.num_kv_heads * e.head_dim
    per_layer = (2 * S * W * NH + 2 * S * W * 2 * KH + 2 * S * NH * W + 3 * 2 * S * W * e.mlp_dim
                 + 2 * 2 * S * (prefix_len + S) * NH + 2 * 2 * W * 3 * W)
    if modulator:
        mt = cfg.modulator.num_frames * cfg.modulator.pool ** 2
        per_layer += 2 * S * W * W + 2 * 2 * S * mt * W + 2 * S * W * W + 2 * S * W * 2 * W
    heads = 2 * S * A * W * 2 + 2 * (W // 2) + 2 * 2 * W * W + 2 * W * 3 * W  # in/out, sincos, time MLP, final adaRMS
    return e.depth * per_layer + heads


def resize_flops(cfg: Pi05Config, size_in: int = 256) -> int:
    """jax.image.resize (linear) is two separable contractions: H, then W (per image)."""
    o = cfg.siglip.image_size
    return 0 if o == size_in else 2 * 3 * size_in * o * (size_in + o)


def chunk_flops(cfg: Pi05Config, *, prefix_len: int, num_cameras: int = 2, num_steps: int = 10,
                modulator: bool = True) -> dict:
    parts = {
        "resize": num_cameras * resize_flops(cfg),
        "siglip": num_cameras * siglip_flops(cfg),
        "prefix": prefix_flops(cfg, prefix_len),
        "memory": memory_flops(cfg) if modulator else 0,
        "denoise": num_steps * denoise_step_flops(cfg, prefix_len, modulator),
    }
    parts["total"] = sum(parts.values())
    return parts


def jaxpr_matmul_flops(fn, *args, **kwargs) -> int:
    """2 * m * n * k of every dot_general and conv in ``fn``'s jaxpr, loop bodies times their trip count.

    A cross-check of the analytic count (tracing only, nothing runs). ``scan`` bodies (``lax.scan``
    and static-bound ``fori_loop``) are multiplied by their length; a ``while`` body is counted once.
    """
    import jax
    import numpy as np

    def count(jaxpr) -> int:
        total = 0
        for eq in jaxpr.eqns:
            name = eq.primitive.name
            if name == "dot_general":
                (lc, _), _ = eq.params["dimension_numbers"]
                lhs = eq.invars[0].aval.shape
                total += 2 * int(np.prod(eq.outvars[0].aval.shape)) * int(np.prod([lhs[d] for d in lc]))
            elif name == "conv_general_dilated":
                rhs = eq.invars[1].aval.shape  # OIHW-agnostic: out elements * (kernel elements / out features)
                out = eq.outvars[0].aval.shape
                total += 2 * int(np.prod(out)) * int(np.prod(rhs)) // max(out[-1], 1)
            mult = eq.params.get("length", 1) if name == "scan" else 1
            for v in eq.params.values():
                for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                    inner = getattr(sub, "jaxpr", None)
                    if inner is not None:
                        total += mult * count(inner if hasattr(inner, "eqns") else inner.jaxpr)
        return total

    return count(jax.make_jaxpr(lambda *a: fn(*a, **kwargs))(*args).jaxpr)


def train_forward_flops(cfg: Pi05Config, *, text_len: int, num_cameras: int = 2, size_in: int = 256) -> dict:
    """Matmul FLOPs of one training sample's forward pass (``ledger_jax.train.step``'s loss), by part.

    The joint pass (openpi ``compute_loss``) runs the prefix (``num_cameras`` images + ``text_len``
    tokens) through the PaliGemma expert and the ``action_horizon`` action tokens through the
    action expert in one attention over all P + S tokens; every sample also encodes its
    ``num_frames`` memory frames (resize, SigLIP, pool, ``in_proj``) and projects the memory
    keys/values of every expert layer."""
    m, g, e = cfg.modulator, cfg.llm, cfg.expert
    P = num_cameras * cfg.siglip.tokens + text_len
    S, A, W = cfg.action_horizon, cfg.action_dim, e.width
    M = m.num_frames * m.pool * m.pool

    def weights(x: GemmaConfig, T: int) -> int:
        NH, KH = x.num_heads * x.head_dim, x.num_kv_heads * x.head_dim
        return 2 * T * x.width * NH + 2 * T * x.width * 2 * KH + 2 * T * NH * x.width + 3 * 2 * T * x.width * x.mlp_dim

    return {
        "resize": (num_cameras + m.num_frames) * resize_flops(cfg, size_in),
        "siglip_cameras": num_cameras * siglip_flops(cfg),
        "siglip_memory": m.num_frames * siglip_flops(cfg),
        "memory": m.num_frames * 2 * m.pool * m.pool * g.width * W + e.depth * 2 * 2 * M * W * W,
        "llm": g.depth * weights(g, P),
        "expert": e.depth * (weights(e, S) + 2 * 2 * W * 3 * W),
        "attention": g.depth * 2 * 2 * (P + S) ** 2 * g.num_heads * g.head_dim,
        "modulator": e.depth * (2 * S * W * W + 2 * 2 * S * M * W + 2 * S * W * W + 2 * S * W * 2 * W),
        "heads": 2 * S * A * W * 2 + 2 * (W // 2) + 2 * 2 * W * W + 2 * W * 3 * W,
    }


def train_step_flops(cfg: Pi05Config, *, text_len: int, memory_grad: bool = False, lora: bool = False,
                     num_cameras: int = 2, size_in: int = 256) -> dict:
    """Model FLOPs of one training sample: forward + backward, by part, and their ``total``.

    Backward = 2x forward for every part the gradient flows through (activation and weight
    gradients), so those count 3x. Frames and the resize carry no gradient (1x); the memory
    frames' SigLIP pass counts 1x unless ``memory_grad``; with ``lora`` the frozen Gemma weights
    get no weight gradient (2x; the adapters' own small matmuls are not counted). Recomputation
    (``remat``) is not model work and is not counted."""
    fwd = train_forward_flops(cfg, text_len=text_len, num_cameras=num_cameras, size_in=size_in)
    factor = {k: 3 for k in fwd}
    factor["resize"] = 1
    factor["siglip_memory"] = 3 if memory_grad else 1
    if lora:
        factor["llm"] = factor["expert"] = 2
    out = {k: factor[k] * v for k, v in fwd.items()}
    out["total"] = sum(out.values())
    out["forward"] = sum(fwd.values())
    return out
