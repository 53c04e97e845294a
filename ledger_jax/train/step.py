"""The training step (device code): pi0.5's flow-matching loss with the frame-sampling modulator.

One sample (everything batched on the leading axis): the front and wrist frames at time t, the
prompt tokens (instruction, subgoal or the empty subgoal, discretised state), the normalised
action chunk of 20 from t (padded to ``action_dim`` with zeros, as openpi pads) and the 32 memory
frames at ``np.linspace(0, t, 32).astype(int)`` of the episode so far (demonstration frames
included). The memory frames go through the same path as at evaluation (``Pi05Policy``: resize,
SigLIP, 4x4 pool to 16 tokens, ``in_proj``, spatial and temporal embeddings, per-layer keys and
values); by default SigLIP gets no gradient through them (``memory_grad``), only the modulator's
own layers do. The loss is openpi's ``compute_loss`` (golden-tested) averaged over the chunk steps
that lie inside the episode (``action_is_pad`` masks the repeated last action), with openpi's
noise and time draws: noise ~ N(0, 1), time ~ Beta(1.5, 1) * 0.999 + 0.001.

Images come either as uint8 arrays in the batch (``front``, ``wrist``, ``memory``) or are
rendered inside the step (``DeviceFrames.render(tables, episode, frames, cameras)``: the front
camera at frames[:, 0] = t and the memory indices frames[:, 1:], the wrist camera at t only). One ``jit`` per (config, image path) with the state donated.
The per-step key is ``fold_in(key(seed), step)``: a resumed run draws what the uninterrupted
run drew.
"""
from __future__ import annotations

from typing import Any, Callable, Dict, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ledger_jax.train import optimizer as OPT
from ledger_jax.train.config import TrainConfig
from policies.pi05 import model as M
from policies.pi05 import modulator as MOD
from policies.pi05.config import Pi05Config
from policies.pi05.params import MODULATOR_KEY, flatten, unflatten
from policies.pi05.policy import resize_images


class Batch(NamedTuple):
    """One global batch on device. Host-image batches set ``front``/``wrist``/``memory``; device-
    rendered ones set ``episode``/``frames`` instead (the others ``None``)."""
    tokens: jax.Array          # i32[B, T]
    token_mask: jax.Array      # bool[B, T]
    actions: jax.Array         # f32[B, H, action_dim], normalised, zero-padded dims
    action_pad: jax.Array      # bool[B, H]: the chunk ran past the episode's end
    front: Optional[jax.Array] = None    # u8[B, R, R, 3]
    wrist: Optional[jax.Array] = None    # u8[B, R, R, 3]
    memory: Optional[jax.Array] = None   # u8[B, N, R, R, 3]
    episode: Optional[jax.Array] = None  # i32[B]
    frames: Optional[jax.Array] = None   # i32[B, 1 + N]


def merged_params(params: dict, frozen: dict) -> dict:
    """The model tree from the trainable and frozen halves (both nested dicts)."""
    if not frozen:
        return params
    return unflatten({**flatten(params), **flatten(frozen)})


def images_of(batch: Batch, render: Optional[Callable], tables):
    """(front, wrist, memory) uint8 of a batch, rendered on device when it carries indices."""
    if batch.front is not None:
        return batch.front, batch.wrist, batch.memory
    front = render(tables, batch.episode, batch.frames, cameras=("front",))["front"]             # t + memory
    wrist = render(tables, batch.episode, batch.frames[:, :1], cameras=("wrist",))["wrist"][:, 0]  # t only
    return front[:, 0], wrist, front[:, 1:]


def memory_inputs(params, memory_u8, cfg: Pi05Config, dt, memory_grad: bool):
    """The modulator's per-layer inputs from the memory frames u8[B, N, R, R, 3] (as at evaluation)."""
    B, N = memory_u8.shape[:2]
    mp = params[MODULATOR_KEY]
    img = params["PaliGemma"]["img"] if memory_grad else jax.lax.stop_gradient(params["PaliGemma"]["img"])
    x = resize_images(memory_u8.reshape((B * N,) + memory_u8.shape[2:]), cfg.siglip.image_size)
    feats = MOD.frame_features(mp, M.siglip(img, x, cfg, dt), cfg, dt)
    feats = feats.reshape((B, N) + feats.shape[1:])
    return MOD.layer_inputs(mp, MOD.embed_memory(mp, feats, dt), dt)


def noise_and_time(key, shape):
    """openpi's draws: noise N(0, 1) of the actions' shape, time Beta(1.5, 1) * 0.999 + 0.001."""
    kn, kt = jax.random.split(key)
    noise = jax.random.normal(kn, shape, jnp.float32)
    time = jax.random.beta(kt, 1.5, 1.0, (shape[0],), jnp.float32) * 0.999 + 0.001
    return noise, time


def masked_mean(per_step, pad):
    """Mean of [B, H] losses over the steps inside the episode."""
    valid = jnp.logical_not(pad).astype(jnp.float32)
    return jnp.sum(per_step * valid) / jnp.maximum(jnp.sum(valid), 1.0)


def flow_matching_loss(p, obs: M.Observation, mod, actions, pad, noise, time, cfg: Pi05Config, dt,
                       remat: bool = False):
    """openpi's ``compute_loss`` [B, H] (with the modulator's ``mod``), averaged over the chunk steps
    inside the episode: (the batch's scalar loss, the per-sample loss [B])."""
    per_step = M.compute_loss(p, obs, actions, noise, time, cfg, dt, mod, remat=remat)
    valid = jnp.logical_not(pad).astype(jnp.float32)
    per_sample = jnp.sum(per_step * valid, -1) / jnp.maximum(jnp.sum(valid, -1), 1.0)
    return masked_mean(per_step, pad), per_sample


def loss_fn(params, frozen, batch: Batch, tables, key, *, cfg: Pi05Config, tcfg: TrainConfig,
            render: Optional[Callable] = None):
    """The batch's flow-matching loss (a scalar) and the per-sample loss [B]."""
    dt = jnp.dtype(tcfg.dtype)
    p = merged_params(params, frozen)
    front, wrist, memory = images_of(batch, render, tables)
    B = front.shape[0]
    size = cfg.siglip.image_size
    obs = M.Observation((resize_images(front, size), resize_images(wrist, size)),
                        (jnp.ones(B, bool), jnp.ones(B, bool)), batch.tokens, batch.token_mask)
    mod = memory_inputs(p, memory, cfg, dt, tcfg.memory_grad)
    noise, time = noise_and_time(key, batch.actions.shape)
    return flow_matching_loss(p, obs, mod, batch.actions, batch.action_pad, noise, time, cfg, dt, tcfg.remat)


def global_norm(tree):
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree.leaves(tree)))


def init_state(tcfg: TrainConfig, params: Dict[str, Any], frozen: Dict[str, Any]) -> Dict[str, Any]:
    """The train state (nested dicts): float32 trainable params, frozen params as given (bfloat16
    under LoRA), AdamW state, the EMA of the trainable params, the step."""
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    tx = OPT.make(tcfg)
    return {"step": jnp.zeros((), jnp.int32), "params": params, "frozen": frozen,
            "opt_state": tx.init(params), "ema": params if tcfg.ema_decay > 0 else {}}


def make_step(tcfg: TrainConfig, cfg: Pi05Config, render: Optional[Callable] = None):
    """``step(state, batch, tables) -> (state, metrics)`` (pure; the caller jits and shards it)."""
    tx = OPT.make(tcfg)
    lr = OPT.schedule(tcfg)
    base_key = jax.random.key(tcfg.seed)

    def step(state, batch: Batch, tables):
        key = jax.random.fold_in(base_key, state["step"])
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (loss, per_sample), grads = grad_fn(state["params"], state["frozen"], batch, tables, key, cfg=cfg,
                                            tcfg=tcfg, render=render)
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        ema = OPT.ema_update(state["ema"], params, tcfg.ema_decay) if tcfg.ema_decay > 0 else state["ema"]
        new = {"step": state["step"] + 1, "params": params, "frozen": state["frozen"], "opt_state": opt_state,
               "ema": ema}
        metrics = {"loss": loss, "grad_norm": global_norm(grads), "lr": lr(state["step"]),
                   "per_sample_loss": per_sample}
        return new, metrics

    return step


def acting_params(state: Dict[str, Any]) -> dict:
    """The weights a checkpoint's ``params`` item holds: the EMA (else the raw params) with the frozen
    half, LoRA folded into the base weights (``policies.pi05.lora.merge``)."""
    from policies.pi05 import lora as LO
    tree = merged_params(state["ema"] if state["ema"] else state["params"], state["frozen"])
    return LO.merge(tree) if any(LO.is_lora(p) for p in flatten(tree)) else tree


def to_host(tree):  # host
    return jax.tree.map(np.asarray, tree)
