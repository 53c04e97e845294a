"""pi0.5 forward functions over openpi's parameter tree (single batch; pure functions, no state).

Numerics follow openpi 15a9616 (tests/data/golden/pi05_config.json ``numerics_notes``): tanh gelu,
RMSNorm in float32 with ``(1 + scale)``, adaRMS ``(scale, shift, gate)`` in the action expert,
half-split RoPE with q scaled after RoPE, float32 attention logits with the finite fill value
-2.3819763e38, sincos time embedding, Euler sampling from t=1 to t=0 over a prefix KV cache.
``dtype`` is the compute dtype (openpi ``Pi0Config.dtype``); weights are cast at use, so float32
or bfloat16 parameter trees both work.

The optional ``mod`` argument carries the frame-sampling modulator's per-layer memory keys and
values (see ``policies.pi05.modulator``); with it, every action-expert layer modulates its pre-FFN
norm output as ``gamma * h + beta`` (paper Eq. 2-3).
"""
from __future__ import annotations

from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp

from policies.pi05.config import Pi05Config

BIG_NEG = -2.3819763e38
F32 = jnp.float32


def _n(name: str, i: int) -> str:
    return name if i == 0 else f"{name}_{i}"


def dense(x, p, dtype):
    """flax ``nn.Dense(dtype=dtype)``: inputs and weights cast to ``dtype``."""
    y = jnp.dot(x.astype(dtype), p["kernel"].astype(dtype))
    return y + p["bias"].astype(dtype) if "bias" in p else y


def linear_f32(x, p):
    """openpi's ``nnx.Linear`` heads (no dtype): computed in float32 whatever the compute dtype."""
    return jnp.dot(x.astype(F32), p["kernel"].astype(F32)) + p["bias"].astype(F32)


def layer_norm(x, p, dtype, eps=1e-6):
    x32 = x.astype(F32)
    mean = jnp.mean(x32, -1, keepdims=True)
    var = jnp.maximum(jnp.mean(jnp.square(x32), -1, keepdims=True) - jnp.square(mean), 0.0)
    y = (x32 - mean) * jax.lax.rsqrt(var + eps) * p["scale"].astype(F32) + p["bias"].astype(F32)
    return y.astype(dtype)


def gelu(x):
    return jax.nn.gelu(x, approximate=True)


# ----------------------------------------------------------------------------- SigLIP


def siglip(p, image, cfg: Pi05Config, dtype, remat: bool = False):
    """So400m/14-style ViT, no pooling, head to the Gemma width. ``image`` [B,H,W,3] in [-1, 1].

    ``remat``: recompute each block in the backward pass instead of keeping its activations."""
    s = cfg.siglip
    x = jax.lax.conv_general_dilated(image.astype(F32), p["embedding"]["kernel"].astype(F32),
                                     (s.patch, s.patch), "VALID",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                     precision=jax.lax.Precision.HIGHEST if dtype == F32 else None)
    x = x + p["embedding"]["bias"].astype(F32)
    n, h, w, c = x.shape
    x = x.reshape(n, h * w, c) + p["pos_embedding"].astype(F32)
    x = x.astype(dtype)
    hd = s.width // s.num_heads

    def block(x, lp):
        y = layer_norm(x, lp["LayerNorm_0"], dtype)
        a = lp["MultiHeadDotProductAttention_0"]
        q, k, v = (jnp.einsum("bld,dhk->blhk", y, a[n_]["kernel"].astype(dtype)) + a[n_]["bias"].astype(dtype)
                   for n_ in ("query", "key", "value"))
        q = q / jnp.sqrt(hd).astype(dtype)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k)
        probs = jax.nn.softmax(logits, axis=-1).astype(dtype)   # flax MHA: softmax in the compute dtype
        o = jnp.einsum("bhqk,bkhd->bqhd", probs, v)
        o = jnp.einsum("bqhd,hdD->bqD", o, a["out"]["kernel"].astype(dtype)) + a["out"]["bias"].astype(dtype)
        x = x + o
        y = layer_norm(x, lp["LayerNorm_1"], dtype)
        y = dense(gelu(dense(y, lp["MlpBlock_0"]["Dense_0"], dtype)), lp["MlpBlock_0"]["Dense_1"], dtype)
        return x + y, None

    x, _ = jax.lax.scan(jax.checkpoint(block, prevent_cse=False) if remat else block, x,
                        p["Transformer"]["encoderblock"])
    x = layer_norm(x, p["Transformer"]["encoder_norm"], dtype)
    return dense(x, p["head"], dtype)


# ----------------------------------------------------------------------------- Gemma


def rms_norm(x, p, cond=None):
    """openpi ``gemma.RMSNorm``: plain ``(1 + scale)`` or adaRMS from ``cond`` (returns the gate)."""
    if cond is None:
        var = jnp.mean(jnp.square(x.astype(F32)), axis=-1, keepdims=True)
        normed = x * jnp.reciprocal(jnp.sqrt(var + 1e-6))
        return (normed * (1 + p["scale"].astype(F32))).astype(x.dtype), None
    return norm_ada(x, dense(cond, p["Dense_0"], x.dtype)[:, None, :])


def norm_ada(x, mod):
    """adaRMS with its modulation ``mod`` [..., 3W] = (scale, shift, gate) already computed
    (broadcast against x [B, T, W]); returns (normed x, gate)."""
    var = jnp.mean(jnp.square(x.astype(F32)), axis=-1, keepdims=True)
    normed = x * jnp.reciprocal(jnp.sqrt(var + 1e-6))
    scale, shift, gate = jnp.split(mod, 3, axis=-1)
    return (normed * (1 + scale) + shift).astype(x.dtype), gate


def apply_rope(x, positions, max_wavelength=10_000):
    freq_exponents = (2.0 / x.shape[-1]) * jnp.arange(x.shape[-1] // 2, dtype=F32)
    timescale = max_wavelength ** freq_exponents
    radians = positions[..., None] / timescale[None, None, :]
    radians = radians[..., None, :]
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


# LoRA as openpi's ``gemma_2b_lora`` / ``gemma_300m_lora`` (models/lora.py): an einsum node with
# ``lora_a`` / ``lora_b`` beside ``w`` (an MLP with ``<name>_lora_a`` / ``<name>_lora_b``) adds
# ``(x . a) . b * alpha / rank``; both shipped variants have alpha = rank. Without them: plain matmuls.
LORA_SCALE = 1.0
LORA_LABEL = "L"


def lora_eqns(eqn: str):
    """openpi's ``Einsum._make_lora_eqns``: LoRA over the weight's last two axes (a_label, b_label)."""
    ins, out = eqn.split("->")
    lhs, rhs = ins.split(",")
    a_label, b_label = rhs[-2], rhs[-1]
    a_out = out.replace(b_label, LORA_LABEL)
    return f"{lhs},{rhs.replace(b_label, LORA_LABEL)}->{a_out}", f"{a_out},{rhs.replace(a_label, LORA_LABEL)}->{out}"


def lora_einsum(eqn: str, x, node, dtype):
    y = jnp.einsum(eqn, x, node["w"].astype(dtype))
    if "lora_a" not in node:
        return y
    eqn_a, eqn_b = lora_eqns(eqn)
    lo = jnp.einsum(eqn_b, jnp.einsum(eqn_a, x, node["lora_a"].astype(dtype)), node["lora_b"].astype(dtype))
    return y + lo * LORA_SCALE


def lora_dot(x, mp, name: str, dtype, index=None):
    """``x . mp[name]`` (``[index]`` of a stacked gating weight) plus openpi's FeedForward LoRA path."""
    def pick(w):
        return (w if index is None else w[index]).astype(dtype)
    y = jnp.dot(x, pick(mp[name]))
    if name + "_lora_a" not in mp:
        return y
    return y + jnp.dot(jnp.dot(x, pick(mp[name + "_lora_a"])), pick(mp[name + "_lora_b"])) * LORA_SCALE


class ModLayer(NamedTuple):
    """One expert layer's modulator inputs: projected memory keys/values [B, M, h, hd] and weights."""
    k: jax.Array
    v: jax.Array
    query: jax.Array
    out: jax.Array
    film_kernel: jax.Array
    film_bias: jax.Array


def modulate(h, m: ModLayer, dtype):
    """(gamma, beta) = (1, 0) + f(Attn_mod(h, M)); returns gamma * h + beta (paper Eq. 3)."""
    hd = m.query.shape[-1]
    q = jnp.einsum("btd,dnk->btnk", h, m.query.astype(dtype)) * (hd ** -0.5)
    logits = jnp.einsum("btnk,bsnk->bnts", q, m.k, preferred_element_type=F32)
    probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
    ctx = jnp.einsum("bnts,bsnk->btnk", probs, m.v)
    ctx = jnp.einsum("btnk,nkd->btd", ctx, m.out.astype(dtype))
    film = jnp.dot(ctx, m.film_kernel.astype(dtype)) + m.film_bias.astype(dtype)
    d_gamma, beta = jnp.split(film, 2, axis=-1)
    return ((1 + d_gamma) * h + beta).astype(dtype)


def _block(lp, xs, kv, positions, mask, conds, mod: Optional[ModLayer], cfg: Pi05Config, dtype,
           attn_impl: str = "xla"):
    a = lp["attn"]
    pre, gates = [], []
    for i, x in enumerate(xs):
        if x is None:
            pre.append(None)
            gates.append(None)
            continue
        y, g = rms_norm(x, lp[_n("pre_attention_norm", i)], conds[i])
        pre.append(y)
        gates.append(g)
    qs, ks, vs = [], [], []
    for i, x in enumerate(pre):
        if x is None:
            continue
        qs.append(lora_einsum("BTD,NDH->BTNH", x, a[_n("q_einsum", i)], dtype))
        k, v = lora_einsum("BSD,2KDH->2BSKH", x, a[_n("kv_einsum", i)], dtype)
        ks.append(k)
        vs.append(v)
    q, k, v = (jnp.concatenate(t, axis=1) for t in (qs, ks, vs))
    q = apply_rope(q, positions)
    q = q * cfg.llm.head_dim ** -0.5
    k = apply_rope(k, positions)
    if kv is not None:
        k = jnp.concatenate([kv[0], k], axis=1)
        v = jnp.concatenate([kv[1], v], axis=1)
    enc = attention(q, k, v, mask, attn_impl)
    new_xs, start = [], 0
    for i, x in enumerate(xs):
        if x is None:
            new_xs.append(None)
            continue
        end = start + x.shape[1]
        o = lora_einsum("BTNH,NHD->BTD", enc[:, start:end], a[_n("attn_vec_einsum", i)], dtype)
        start = end
        new_xs.append(x + o if gates[i] is None else x + o * gates[i])
    out = []
    for i, x in enumerate(new_xs):
        if x is None:
            out.append(None)
            continue
        y, g = rms_norm(x, lp[_n("pre_ffw_norm", i)], conds[i])
        if i == 1 and mod is not None:
            y = modulate(y, mod, dtype)
        mp = lp[_n("mlp", i)]
        y = gelu(lora_dot(y, mp, "gating_einsum", dtype, 0)) * lora_dot(y, mp, "gating_einsum", dtype, 1)
        y = lora_dot(y, mp, "linear", dtype)
        out.append(x + y if g is None else x + y * g)
    return out, (k, v)


def gemma(p_llm, xs: Sequence, positions, mask, conds=(None, None), *, cfg: Pi05Config, dtype,
          kv_cache=None, mod: Optional[ModLayer] = None, unroll: int | bool = 1, attn_impl: str = "xla",
          remat: bool = False):
    """Both experts over their token lists (``None`` = expert not run); returns (outs, kv_cache).

    ``mask`` is bool [B, T, S] (S includes the cached prefix); ``kv_cache`` is (k, v) stacked over
    layers [L, B, P, K, H]; ``mod`` holds per-layer modulator inputs stacked on a leading L axis.
    ``unroll`` is ``lax.scan``'s: unrolled layers index their weights statically (no per-layer
    dynamic slices of the stacked weights), at the price of a longer compile. ``remat``: each layer
    is recomputed in the backward pass (training), only its input is kept.
    """
    xs = [None if x is None else x.astype(dtype) for x in xs]
    conds = list(conds)

    def body(xs, scanned):
        lp, kv, m = scanned
        xs, kv_out = _block(lp, xs, kv, positions, mask, conds, m, cfg, dtype, attn_impl)
        return xs, kv_out

    if remat:
        body = jax.checkpoint(body, prevent_cse=False)
    xs, kv = jax.lax.scan(body, xs, (p_llm["layers"], kv_cache, mod), unroll=unroll)
    outs = []
    for i, x in enumerate(xs):
        outs.append(None if x is None else rms_norm(x, p_llm[_n("final_norm", i)], conds[i])[0])
    return outs, kv


# ----------------------------------------------------------------------------- pi0.5


class Observation(NamedTuple):
    """Model input: images float32 [-1, 1] per camera [B,H,W,3], masks bool [B], prompt tokens."""
    images: tuple
    image_masks: tuple
    tokens: jax.Array
    token_mask: jax.Array


def make_attn_mask(input_mask, ar_mask):
    ar = jnp.broadcast_to(ar_mask, input_mask.shape)
    cs = jnp.cumsum(ar, axis=1)
    attn = cs[:, None, :] <= cs[:, :, None]
    valid = input_mask[:, None, :] * input_mask[:, :, None]
    return jnp.logical_and(attn, valid)


def posemb_sincos(pos, dim, min_period=4e-3, max_period=4.0):
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    x = jnp.einsum("i,j->ij", pos, 1.0 / period * 2 * jnp.pi, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([jnp.sin(x), jnp.cos(x)], axis=-1)


def embed_images(params, obs: Observation, cfg: Pi05Config, dtype, remat: bool = False):
    return [siglip(params["PaliGemma"]["img"], im, cfg, dtype, remat) for im in obs.images]


def embed_text(params, tokens, dtype):
    table = params["PaliGemma"]["llm"]["embedder"]["input_embedding"]
    x = table[(tokens,)]
    x = x * jnp.sqrt(table.shape[-1]).astype(x.dtype)
    return x.astype(dtype)


def embed_prefix(params, obs: Observation, cfg: Pi05Config, dtype, image_tokens=None, remat: bool = False):
    """Returns (tokens [B,P,D], input mask [B,P], ar mask [P]); ``image_tokens`` reuses SigLIP outputs."""
    if image_tokens is None:
        image_tokens = embed_images(params, obs, cfg, dtype, remat)
    toks, masks = [], []
    for t, m in zip(image_tokens, obs.image_masks):
        toks.append(t)
        masks.append(jnp.broadcast_to(m[:, None], t.shape[:2]))
    toks.append(embed_text(params, obs.tokens, dtype))
    masks.append(obs.token_mask)
    tokens = jnp.concatenate(toks, axis=1)
    return tokens, jnp.concatenate(masks, axis=1), jnp.zeros(tokens.shape[1], bool)


def time_cond(params, times, cfg: Pi05Config):
    """The adaRMS condition of a vector of times [S] -> [S, W] (sincos embedding, time MLP)."""
    emb = posemb_sincos(times, cfg.expert.width)
    emb = jax.nn.swish(linear_f32(emb, params["time_mlp_in"]))
    return jax.nn.swish(linear_f32(emb, params["time_mlp_out"]))


def embed_suffix(params, x_t, time, cfg: Pi05Config):
    """pi0.5 suffix: action tokens only; time goes to adaRMS. Returns (tokens, mask, ar, cond)."""
    tokens = linear_f32(x_t, params["action_in_proj"])
    cond = time_cond(params, time, cfg)
    H = x_t.shape[1]
    ar = jnp.array([True] + [False] * (H - 1))
    return tokens, jnp.ones(tokens.shape[:2], bool), ar, cond


def joint_forward(params, obs: Observation, x_t, time, cfg: Pi05Config, dtype, mod=None, remat: bool = False):
    """One pass over prefix + suffix as in openpi ``compute_loss``. Returns a dict of intermediates."""
    pt, pm, par = embed_prefix(params, obs, cfg, dtype, remat=remat)
    st, sm, sar, cond = embed_suffix(params, x_t, time, cfg)
    input_mask = jnp.concatenate([pm, sm], axis=1)
    ar = jnp.concatenate([par, sar], axis=0)
    attn = make_attn_mask(input_mask, ar)
    positions = jnp.cumsum(input_mask, axis=1) - 1
    (po, so), _ = gemma(params["PaliGemma"]["llm"], [pt, st], positions, attn, [None, cond],
                        cfg=cfg, dtype=dtype, mod=mod, remat=remat)
    v_t = linear_f32(so[:, -x_t.shape[1]:], params["action_out_proj"])
    return dict(prefix_tokens=pt, prefix_mask=pm, prefix_ar_mask=par, suffix_tokens=st, suffix_mask=sm,
                suffix_ar_mask=sar, adarms_cond=cond, attn_mask=attn, positions=positions,
                prefix_out=po, suffix_out=so, v_t=v_t)


def flow_targets(actions, noise, time):
    """openpi's flow-matching pair: the noised actions ``x_t = t noise + (1 - t) actions`` and the
    velocity target ``u_t = noise - actions`` (float32 [B, H, A]; ``time`` [B])."""
    t = time[:, None, None]
    return t * noise + (1 - t) * actions, noise - actions


def compute_loss(params, obs, actions, noise, time, cfg: Pi05Config, dtype, mod=None, remat: bool = False):
    """Per-(sample, step) flow-matching loss for given noise and time (openpi draws them from a key)."""
    x_t, u_t = flow_targets(actions, noise, time)
    v_t = joint_forward(params, obs, x_t, time, cfg, dtype, mod, remat)["v_t"]
    return jnp.mean(jnp.square(v_t - u_t), axis=-1)


def fill_kv_cache(params, obs, cfg: Pi05Config, dtype, image_tokens=None, attn_impl: str = "xla"):
    """Prefix-only pass. Returns (prefix_out, kv_cache, prefix_mask)."""
    pt, pm, par = embed_prefix(params, obs, cfg, dtype, image_tokens)
    attn = make_attn_mask(pm, par)
    positions = jnp.cumsum(pm, axis=1) - 1
    (po, _), kv = gemma(params["PaliGemma"]["llm"], [pt, None], positions, attn, cfg=cfg, dtype=dtype,
                        attn_impl=attn_impl)
    return po, kv, pm


def suffix_positions(prefix_mask, suffix_mask):
    """RoPE positions of the suffix after a cached prefix: valid prefix count + cumsum - 1."""
    return jnp.sum(prefix_mask, axis=-1)[:, None] + jnp.cumsum(suffix_mask, axis=-1) - 1


def cached_velocity(params, kv_cache, prefix_mask, x_t, time, cfg: Pi05Config, dtype, mod=None, unroll=1):
    """One denoising evaluation: the suffix attends to [cached prefix | suffix]."""
    st, sm, sar, cond = embed_suffix(params, x_t, time, cfg)
    suffix_attn = make_attn_mask(sm, sar)
    prefix_attn = jnp.broadcast_to(prefix_mask[:, None, :], (st.shape[0], st.shape[1], prefix_mask.shape[1]))
    full = jnp.concatenate([prefix_attn, suffix_attn], axis=-1)
    positions = suffix_positions(prefix_mask, sm)
    (_, so), _ = gemma(params["PaliGemma"]["llm"], [None, st], positions, full, [None, cond],
                       cfg=cfg, dtype=dtype, kv_cache=kv_cache, mod=mod, unroll=unroll)
    return linear_f32(so[:, -x_t.shape[1]:], params["action_out_proj"])


def denoise(params, kv_cache, prefix_mask, noise, cfg: Pi05Config, dtype, num_steps=10, mod=None, unroll=1):
    """Euler from t=1 (noise) to t=0 with dt = -1/num_steps, time accumulated as in openpi."""
    dt = -1.0 / num_steps
    B = noise.shape[0]

    def step(_, carry):
        x_t, time = carry
        v_t = cached_velocity(params, kv_cache, prefix_mask, x_t, jnp.broadcast_to(time, (B,)), cfg, dtype, mod,
                              unroll)
        return x_t + dt * v_t, time + dt

    x0, _ = jax.lax.fori_loop(0, num_steps, step, (noise, jnp.asarray(1.0, F32)))
    return x0


def sample_actions(params, obs, noise, cfg: Pi05Config, dtype, num_steps=10, mod=None):
    _, kv, pm = fill_kv_cache(params, obs, cfg, dtype)
    return denoise(params, kv, pm, noise, cfg, dtype, num_steps, mod)


# ----------------------------------------------------------------------------- fused denoising
# The same Euler loop as ``denoise`` with fewer, larger kernels per action-expert layer (the B = 1
# latency knob; ``denoise`` stays the reference the golden tests read):
#   * the adaRMS (scale, shift, gate) of every step and layer come from the time alone, so they are
#     computed before the loop in one matmul per norm (``denoise`` runs 3 small matmuls per layer
#     and step);
#   * q and kv projections are one matmul on weights concatenated once per call;
#   * the two gating matmuls are one batched matmul.
# Equal to ``denoise`` up to float rounding of the reassociated matmuls (tests/test_pi05_policy.py).


def attention(q, k, v, mask, impl: str = "xla"):
    """Grouped-query attention, q already scaled: q [B,T,N,H], k/v [B,S,K,H], mask bool [B,T,S].

    ``impl="xla"``: the einsum/softmax of ``_block`` (float32 logits, openpi's fill value);
    ``impl="cudnn"``: ``jax.nn.dot_product_attention``'s fused cuDNN kernel (GPU, bf16/fp16)."""
    if impl == "cudnn":
        return jax.nn.dot_product_attention(q, k, v, mask=mask[:, None], scale=1.0, implementation="cudnn")
    if impl != "xla":
        raise ValueError(f"attention impl: expected 'xla' or 'cudnn', got {impl!r}")
    B, T, N, H = q.shape
    K = k.shape[2]
    q = q.reshape(B, T, K, N // K, H)
    logits = jnp.einsum("BTKGH,BSKH->BKGTS", q, k, preferred_element_type=F32)
    logits = jnp.where(mask[:, None, None, :, :], logits, BIG_NEG)
    probs = jax.nn.softmax(logits, axis=-1).astype(q.dtype)
    return jnp.einsum("BKGTS,BSKH->BTKGH", probs, v).reshape(B, T, N, H)


def _ada(cond, p, dtype):
    """``rms_norm``'s ``dense(cond, Dense_0)`` for all steps [S, W] and stacked layers -> [S, L, 3W]
    (or [S, 3W] for an unstacked norm)."""
    k, b = p["Dense_0"]["kernel"].astype(dtype), p["Dense_0"]["bias"].astype(dtype)
    if k.ndim == 2:
        return jnp.dot(cond.astype(dtype), k) + b
    return jnp.einsum("sw,lwk->slk", cond.astype(dtype), k) + b[None]


def attention_split(q, kp, vp, ks, vs, mask, dtype):
    """``attention`` over the keys [cached prefix | suffix] without concatenating them: logits of
    both parts, one softmax over their concatenation (small: T x (P + T)), two value products."""
    B, T, N, H = q.shape
    K = kp.shape[2]
    q = q.reshape(B, T, K, N // K, H)
    P = kp.shape[1]
    lp = jnp.einsum("BTKGH,BSKH->BKGTS", q, kp, preferred_element_type=F32)
    ls = jnp.einsum("BTKGH,BSKH->BKGTS", q, ks, preferred_element_type=F32)
    logits = jnp.where(mask[:, None, None, :, :], jnp.concatenate([lp, ls], axis=-1), BIG_NEG)
    probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
    enc = (jnp.einsum("BKGTS,BSKH->BTKGH", probs[..., :P], vp)
           + jnp.einsum("BKGTS,BSKH->BTKGH", probs[..., P:], vs))
    return enc.reshape(B, T, N, H)


def denoise_fused(params, kv_cache, prefix_mask, noise, cfg: Pi05Config, dtype, num_steps=10, mod=None,
                  unroll=1, unroll_steps: bool = False, attn_impl: str = "xla", presplit: bool = False,
                  split_attn: bool = False):
    """``denoise`` with the per-layer work fused as described above; same arguments and result.

    ``presplit``: slice every layer's weights, KV cache and modulator inputs once per call, before
    the Euler loop, and run the layers as a Python loop (unrolled) on the slices, so no step
    re-slices the stacked arrays. ``split_attn``: ``attention_split`` (no per-layer, per-step copy
    of the prefix KV cache into a concatenation)."""
    p_llm = params["PaliGemma"]["llm"]
    lp_all = p_llm["layers"]
    E = cfg.expert
    dt = -1.0 / num_steps
    B, H_act = noise.shape[0], noise.shape[1]
    # the time schedule exactly as the loop accumulates it (float32 time + dt)
    times, t = [], jnp.asarray(1.0, F32)
    for _ in range(num_steps):
        times.append(t)
        t = t + dt
    times = jnp.stack(times)
    cond = time_cond(params, times, cfg)                                   # [S, W]
    ada_attn = _ada(cond, lp_all["pre_attention_norm_1"], dtype)            # [S, L, 3W]
    ada_ffw = _ada(cond, lp_all["pre_ffw_norm_1"], dtype)
    ada_final = _ada(cond, p_llm["final_norm_1"], dtype)                    # [S, 3W]
    a = lp_all["attn"]
    wq = a["q_einsum_1"]["w"].astype(dtype)                                 # [L, N, D, H]
    wkv = a["kv_einsum_1"]["w"].astype(dtype)                               # [L, 2, K, D, H]
    L, N, D, H = wq.shape
    K = wkv.shape[2]
    wqkv = jnp.concatenate([wq.transpose(0, 2, 1, 3).reshape(L, D, N * H),
                            wkv.transpose(0, 3, 1, 2, 4).reshape(L, D, 2 * K * H)], axis=-1)
    layers = dict(wqkv=wqkv, wo=a["attn_vec_einsum_1"]["w"].astype(dtype),
                  gate=lp_all["mlp_1"]["gating_einsum"].astype(dtype), lin=lp_all["mlp_1"]["linear"].astype(dtype))
    # masks and positions of the suffix after the cached prefix (as ``cached_velocity``)
    sm = jnp.ones((B, H_act), bool)
    sar = jnp.array([True] + [False] * (H_act - 1))
    full = jnp.concatenate([jnp.broadcast_to(prefix_mask[:, None, :], (B, H_act, prefix_mask.shape[1])),
                            make_attn_mask(sm, sar)], axis=-1)
    positions = suffix_positions(prefix_mask, sm)

    def layer(x, scanned):
        w, kv, m, aa, af = scanned
        y, g = norm_ada(x, aa)
        qkv = jnp.dot(y, w["wqkv"])
        q = qkv[..., :N * H].reshape(B, H_act, N, H)
        k = qkv[..., N * H:(N + K) * H].reshape(B, H_act, K, H)
        v = qkv[..., (N + K) * H:].reshape(B, H_act, K, H)
        q = apply_rope(q, positions) * E.head_dim ** -0.5
        k = apply_rope(k, positions)
        if split_attn:
            enc = attention_split(q, kv[0], kv[1], k, v, full, dtype)
        else:
            k = jnp.concatenate([kv[0], k], axis=1)
            v = jnp.concatenate([kv[1], v], axis=1)
            enc = attention(q, k, v, full, attn_impl)
        x = x + jnp.einsum("BTNH,NHD->BTD", enc, w["wo"]) * g
        y, g = norm_ada(x, af)
        if m is not None:
            y = modulate(y, m, dtype)
        gu = jnp.einsum("btd,kdf->kbtf", y, w["gate"])
        y = jnp.dot(gelu(gu[0]) * gu[1], w["lin"])
        return x + y * g, None

    if presplit:
        per_layer = [jax.tree.map(lambda a, l=l: a[l], (layers, kv_cache, mod)) for l in range(L)]

    def velocity(x_t, s):
        x = linear_f32(x_t, params["action_in_proj"]).astype(dtype)
        if presplit:
            aa, af = ada_attn[s], ada_ffw[s]
            for l, (w, kv, m) in enumerate(per_layer):
                x, _ = layer(x, (w, kv, m, aa[l], af[l]))
        else:
            x, _ = jax.lax.scan(layer, x, (layers, kv_cache, mod, ada_attn[s], ada_ffw[s]), unroll=unroll)
        x = norm_ada(x, ada_final[s])[0]
        return linear_f32(x, params["action_out_proj"])

    if unroll_steps:
        x_t = noise
        for s in range(num_steps):
            x_t = x_t + dt * velocity(x_t, s)
        return x_t
    return jax.lax.fori_loop(0, num_steps, lambda s, x_t: x_t + dt * velocity(x_t, s), noise)
