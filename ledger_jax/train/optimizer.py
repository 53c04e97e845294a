"""optax: AdamW with linear warmup + cosine decay, global-norm clipping, and an EMA of the weights.

As openpi's pi0 training (``training/optimizer.py``: ``CosineDecaySchedule``, ``AdamW``;
``train.py``: the EMA update): the learning rate rises linearly from ``peak / (warmup + 1)`` to
``peak`` over ``warmup`` steps, then follows a cosine from ``peak`` to ``decay_lr``, reached at step
``decay_steps`` (warmup included, as openpi; 0 = the run's ``steps``) and kept after it
(``optax.warmup_cosine_decay_schedule``); gradients are clipped to a global norm
of ``clip`` before AdamW. The EMA is ``ema <- decay * ema + (1 - decay) * params`` after every
update, in float32.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from ledger_jax.train.config import TrainConfig


def schedule(cfg: TrainConfig) -> optax.Schedule:
    total = max(cfg.decay_steps or cfg.steps, cfg.warmup + 1)
    return optax.warmup_cosine_decay_schedule(init_value=cfg.lr / (cfg.warmup + 1), peak_value=cfg.lr,
                                              warmup_steps=cfg.warmup, decay_steps=total, end_value=cfg.decay_lr)


def make(cfg: TrainConfig) -> optax.GradientTransformation:
    return optax.chain(
        optax.clip_by_global_norm(cfg.clip),
        optax.adamw(schedule(cfg), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay),
    )


def ema_update(ema, params, decay: float):
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p.astype(jnp.float32), ema, params)
