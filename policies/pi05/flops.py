"""Analytic matmul FLOPs of one action chunk (2 * m * n * k per matmul, attention QK^T and PV included).

Element-wise work (norms, softmax, RoPE, gelu) is left out: it is a few percent and is not what a
bf16 matmul ceiling measures. XLA's cost analysis counts a while-loop body once, so it cannot be
used for the 10-step denoising loop; this count is what the benchmark reports, and it equals
``jaxpr_matmul_flops`` of the jitted policy step exactly (tests/test_pi05_policy.py).
"""
from __future__ import annotations

from policies.pi05.config import Pi05Config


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
