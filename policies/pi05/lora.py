"""LoRA on the Gemma layers, in openpi's parameter layout (``gemma_2b_lora`` + ``gemma_300m_lora``).

openpi's LoRA variants add, beside every attention einsum weight ``w``, ``lora_a`` / ``lora_b``
over the weight's last two axes (``q_einsum``, ``kv_einsum``, ``attn_vec_einsum``), and beside
the MLP weights ``gating_einsum_lora_a/_b`` and ``linear_lora_a/_b``; rank 16 on the PaliGemma
expert, 32 on the action expert, alpha = rank, both initialised normal(0, 0.01). Fine-tuning then
freezes every other ``PaliGemma/llm`` parameter (openpi ``Pi0Config.get_freeze_filter``); SigLIP,
the action heads and the modulator stay trainable. The forward pass (``policies.pi05.model``)
runs the LoRA path in activation space exactly as openpi's einsum equations do; ``merge`` folds
it into ``w`` (what a fine-tuned checkpoint's ``params`` item holds, so the policy loads a plain
tree).
"""
from __future__ import annotations

from typing import Dict, Tuple

import jax.numpy as jnp
import numpy as np

from policies.pi05.config import Pi05Config
from policies.pi05.model import LORA_SCALE, lora_eqns
from policies.pi05.params import Spec, flatten, unflatten

LLM_RANK = 16      # gemma_2b_lora
EXPERT_RANK = 32   # gemma_300m_lora
INIT_STD = 0.01
ATTN = {"q_einsum": "BTD,NDH->BTNH", "kv_einsum": "BSD,2KDH->2BSKH", "attn_vec_einsum": "BTNH,NHD->BTD"}
MLP = ("gating_einsum", "linear")


def _ab_shapes(w_shape, rank):
    a, b = list(w_shape), list(w_shape)
    a[-1], b[-2] = rank, rank
    return tuple(a), tuple(b)


def lora_specs(cfg: Pi05Config, llm_rank: int = LLM_RANK, expert_rank: int = EXPERT_RANK) -> Dict[str, Spec]:
    """``{path: (shape, "lora", rank)}`` of every LoRA leaf, next to the base weights of ``params``."""
    from policies.pi05.params import param_specs
    base = param_specs(cfg)
    out = {}
    for i, rank in enumerate((llm_rank, expert_rank)):
        sfx = "" if i == 0 else f"_{i}"
        for name in ATTN:
            w = base[f"PaliGemma/llm/layers/attn/{name}{sfx}/w"][0]
            a, b = _ab_shapes(w, rank)
            out[f"PaliGemma/llm/layers/attn/{name}{sfx}/lora_a"] = (a, "lora", rank)
            out[f"PaliGemma/llm/layers/attn/{name}{sfx}/lora_b"] = (b, "lora", rank)
        for name in MLP:
            w = base[f"PaliGemma/llm/layers/mlp{sfx}/{name}"][0]
            a, b = _ab_shapes(w, rank)
            out[f"PaliGemma/llm/layers/mlp{sfx}/{name}_lora_a"] = (a, "lora", rank)
            out[f"PaliGemma/llm/layers/mlp{sfx}/{name}_lora_b"] = (b, "lora", rank)
    return dict(sorted(out.items()))


def init_lora(cfg: Pi05Config, seed: int = 0, **ranks) -> Dict[str, np.ndarray]:
    """Flat ``{path: float32 array}`` drawn normal(0, 0.01) on the host (openpi's LoRA init)."""
    rng = np.random.default_rng(seed)
    specs = lora_specs(cfg, **ranks)
    return {p: (INIT_STD * rng.standard_normal(s)).astype(np.float32) for p, (s, _, _) in specs.items()}


def is_lora(path: str) -> bool:
    return "lora_" in path.rsplit("/", 1)[-1]


def is_frozen(path: str) -> bool:
    """openpi's freeze filter with both experts on LoRA: every ``llm`` parameter but the LoRA ones."""
    return "/llm/" in f"/{path}" and not is_lora(path)


def _delta(eqn: str, a, b):
    """The weight-space delta of openpi's LoRA path for ``eqn`` (stacked layers on a leading axis).

    The activation path computes ``einsum(eqn_b, einsum(eqn_a, x, a), b)``; as a weight this is
    ``einsum`` of a and b over the rank label, with b summed over the labels of ``w`` that the
    second equation contracts but the first does not produce (``attn_vec_einsum``: the heads)."""
    eqn_a, eqn_b = lora_eqns(eqn)
    rhs_w = eqn.split("->")[0].split(",")[1]
    rhs_a = eqn_a.split("->")[0].split(",")[1]
    out_a = eqn_a.split("->")[1]
    rhs_b = eqn_b.split("->")[0].split(",")[1]
    # label the rank "L"; b's labels that also appear in a's output are shared, the rest of b's
    # labels (other than w's last axis) are summed over: rename them so einsum sums them.
    b_labels = "".join(c if (c in out_a or c == rhs_w[-1] or c == "L") else c.lower() for c in rhs_b)
    return jnp.einsum(f"z{rhs_a},z{b_labels}->z{rhs_w}", a, b)


def merge(params: dict) -> dict:
    """The tree without LoRA leaves, each ``w`` replaced by ``w + delta`` (computed in float32, cast
    back to ``w``'s dtype): the same outputs as the LoRA forward pass, up to float rounding."""
    flat = flatten(params)
    out = {p: v for p, v in flat.items() if not is_lora(p)}
    for p in [p for p in flat if p.endswith("/lora_a") or p.endswith("_lora_a")]:
        if p.endswith("/lora_a"):
            node = p[: -len("/lora_a")]
            w_path, b_path, eqn = node + "/w", node + "/lora_b", ATTN[node.rsplit("/", 1)[-1].removesuffix("_1")]
        else:
            w_path = p[: -len("_lora_a")]
            b_path, eqn = w_path + "_lora_b", None
        a, b, w = (jnp.asarray(flat[k], jnp.float32) for k in (p, b_path, w_path))
        d = jnp.matmul(a, b) if eqn is None else _delta(eqn, a, b)
        out[w_path] = (w + LORA_SCALE * d).astype(jnp.asarray(flat[w_path]).dtype)
    return unflatten(out)


def split(params: dict) -> Tuple[dict, dict]:
    """(trainable, frozen) flat dicts by ``is_frozen``."""
    flat = flatten(params)
    return ({p: v for p, v in flat.items() if not is_frozen(p)}, {p: v for p, v in flat.items() if is_frozen(p)})


def rank_of(params: dict) -> Dict[str, int]:
    """The LoRA ranks a tree carries, per expert (empty without LoRA)."""
    out = {}
    for p, v in flatten(params).items():
        if p.endswith("q_einsum/lora_a"):
            out["llm"] = int(np.shape(v)[-1])
        elif p.endswith("q_einsum_1/lora_a"):
            out["expert"] = int(np.shape(v)[-1])
    return out
