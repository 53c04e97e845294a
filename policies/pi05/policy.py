"""``Pi05Policy``: pi0.5 + frame-sampling modulator acting on a batch of episodes.

Device work is one jitted function per unit (``act`` step, ``add_frames``), compiled once per
batch-size bucket: a batch is padded up to the smallest bucket that holds it. Host work
(prompt tokenisation, state normalisation, padding) is labelled ``# host``.

Cameras: the front camera feeds ``base_0_rgb`` and the wrist camera ``left_wrist_0_rgb``. openpi
feeds a single-arm robot's ``right_wrist_0_rgb`` as a masked-out image; masked image tokens are
invisible to every valid token and to the action tokens (and do not advance RoPE positions), so
the port drops that camera instead of encoding it: same actions, a third less SigLIP and prefix.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from policies.pi05 import model as M
from policies.pi05 import modulator as MOD
from policies.pi05.checkpoint import NormStats, load_params
from policies.pi05.config import Pi05Config, get_config
from policies.pi05.params import MODULATOR_KEY, init_params, init_params_numpy
from policies.pi05.tokenizer import PromptTokenizer

ROBOT_DIM = 8          # 7 joint positions + gripper
CHUNK = 20             # action chunk predicted per query
EXECUTE = 16           # actions of a chunk the harness executes
BUCKETS = (1, 8, 32, 128)


def resize_images(images_u8, size: int):
    """openpi ``resize_with_pad`` for uint8 square frames: linear resize, round, clip; then to [-1, 1]."""
    B, H, W, C = images_u8.shape
    ratio = max(W / size, H / size)
    rh, rw = int(H / ratio), int(W / ratio)
    x = images_u8
    if (rh, rw) != (H, W):
        x = jax.image.resize(images_u8, (B, rh, rw, C), method="linear")
        x = jnp.round(x).clip(0, 255).astype(jnp.uint8)
    ph, pw = size - rh, size - rw
    x = jnp.pad(x, ((0, 0), (ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2), (0, 0)))
    return x.astype(jnp.float32) / 255.0 * 2.0 - 1.0


@dataclasses.dataclass
class Pi05Policy:
    """Batched pi0.5 policy. See ``act`` for the interface the harness calls."""
    cfg: Pi05Config
    params: dict
    norm_stats: NormStats
    tokenizer: Optional[PromptTokenizer] = None
    dtype: str = "bfloat16"
    num_steps: int = 10
    use_modulator: bool = True
    buckets: Tuple[int, ...] = BUCKETS
    delta_joints: bool = False  # checkpoint trained on joint deltas: add the state back (openpi AbsoluteActions)
    unroll_expert: bool = False  # unroll the action expert's layers in the denoising loop (GPU latency knob)
    fused_denoise: bool = False  # model.denoise_fused: fewer, larger kernels per expert layer (GPU latency knob)
    unroll_steps: bool = False   # unroll the Euler steps (with fused_denoise)
    attn_impl: str = "xla"       # "cudnn": jax.nn.dot_product_attention's fused kernel (GPU)
    presplit: bool = False       # with fused_denoise: per-layer slices once per call (model.denoise_fused)
    split_attn: bool = False     # with fused_denoise: attention without the prefix-KV concatenation
    source: dict = dataclasses.field(default_factory=dict, compare=False)  # where the weights came from
    # (``policies.pi05_spec.provenance``: the episode record's ``checkpoint``)

    def __post_init__(self):
        if self.cfg.action_horizon != CHUNK:
            self.cfg = self.cfg.replace(action_horizon=CHUNK)
        if self.use_modulator and MODULATOR_KEY not in self.params:
            raise ValueError(f"use_modulator=True but params have no {MODULATOR_KEY!r} subtree")
        self._dt = jnp.dtype(self.dtype)
        a = self.norm_stats.stats["actions"]
        self._act_q01 = jnp.asarray(a["q01"][:ROBOT_DIM], jnp.float32)
        self._act_q99 = jnp.asarray(a["q99"][:ROBOT_DIM], jnp.float32)
        if self.attn_impl not in ("xla", "cudnn"):
            raise ValueError(f"attn_impl: expected 'xla' or 'cudnn', got {self.attn_impl!r}")
        for knob in ("unroll_steps", "presplit", "split_attn"):
            if getattr(self, knob) and not self.fused_denoise:
                raise ValueError(f"{knob}: needs fused_denoise=True")
        self._step = functools.partial(_jitted_step(self.cfg, self.dtype, self.num_steps, self.use_modulator,
                                                    self.unroll_expert, self.fused_denoise, self.unroll_steps,
                                                    self.attn_impl, self.presplit, self.split_attn),
                                       q01=self._act_q01, q99=self._act_q99)
        self._add = _jitted_add(self.cfg, self.dtype)

    # ------------------------------------------------------------------ construction (host)
    @classmethod
    def from_checkpoint(cls, params_dir: str, *, config: str = "pi05", tokenizer_path: str,
                        norm_stats_path: str, dtype: str = "bfloat16", **kw) -> "Pi05Policy":  # host
        cfg = get_config(config)
        params = load_params(params_dir, cfg, dtype=jnp.dtype(dtype), modulator=kw.get("use_modulator", True))
        return cls(cfg, params, NormStats.load(norm_stats_path),
                   PromptTokenizer(tokenizer_path, cfg.max_token_len), dtype=dtype, **kw)

    @classmethod
    def random(cls, config: str | Pi05Config = "small", key: Optional[jax.Array] = None, *,
               dtype: str = "float32", tokenizer: Optional[PromptTokenizer] = None, **kw) -> "Pi05Policy":
        """Random weights: drawn on device in ``dtype`` (one jitted init, rbg key), or with NumPy on
        a CPU-only backend (no compile; the tests' path)."""
        cfg = get_config(config) if isinstance(config, str) else config
        if jax.default_backend() == "cpu" and key is None:
            params = init_params_numpy(cfg, 0, dtype=jnp.dtype(dtype), modulator=True)
        else:
            key = jax.random.key(0, impl="rbg") if key is None else key
            params = jax.jit(functools.partial(init_params, cfg, dtype=jnp.dtype(dtype), modulator=True))(key)
        return cls(cfg, params, NormStats.identity(ROBOT_DIM), tokenizer, dtype=dtype, **kw)

    # ------------------------------------------------------------------ memory
    def init_memory(self, batch: int) -> MOD.FrameMemory:
        """Empty frame caches for ``batch`` episodes."""
        return MOD.init_memory(self.cfg, batch, self._dt)

    def add_frames(self, memory: MOD.FrameMemory, frames: np.ndarray, valid: Optional[np.ndarray] = None
                   ) -> MOD.FrameMemory:
        """Append front frames uint8 [B, F, 256, 256, 3] (e.g. a demonstration) where ``valid`` [B, F].

        Each frame is encoded once; its pooled tokens go to the frame cache.
        """
        frames = np.asarray(frames)
        B, F = frames.shape[:2]
        valid = np.ones((B, F), bool) if valid is None else np.asarray(valid, bool)
        self._check_capacity(memory, valid.sum(1))
        for f in range(F):
            memory = self._padded(self._add, memory, B, frames[:, f], valid[:, f])
        return memory

    def _check_capacity(self, memory, extra) -> None:  # host
        cap = self.cfg.modulator.capacity
        need = np.asarray(memory.count) + np.asarray(extra)
        if (need > cap).any():
            b = int(np.argmax(need > cap))
            raise ValueError(f"frame memory: episode {b} would hold {int(need[b])} frames > capacity {cap} "
                             "(raise ModulatorConfig.capacity)")

    # ------------------------------------------------------------------ acting
    def act(self, memory: MOD.FrameMemory, front: np.ndarray, wrist: np.ndarray, state: np.ndarray,
            instructions: Sequence[str], subgoals: Sequence[str], key: jax.Array
            ) -> Tuple[np.ndarray, MOD.FrameMemory]:
        """One action chunk per episode.

        front, wrist: uint8 [B, 256, 256, 3]; state: float [B, 8] (7 joint positions + gripper);
        instructions, subgoals: B strings ('' = no subgoal); key: a PRNG key, or [B] keys (one per
        episode, e.g. ``fold_in(key, episode_id)``) so results do not depend on the batch.
        Returns (actions float32 [B, 20, 8] absolute joint targets + gripper, of which the first 16
        are executed; the memory with the front frame appended).
        """
        if self.tokenizer is None:
            raise ValueError("act() needs a tokenizer (PromptTokenizer); use act_tokens() with token ids")
        state = np.asarray(state, np.float32)  # host
        if state.shape[-1] != ROBOT_DIM:
            raise ValueError(f"state: expected [B, {ROBOT_DIM}] (7 joints + gripper), got {state.shape}")
        norm_state = self.norm_stats.normalize("state", state)
        tokens, mask = self.tokenizer.tokenize_batch(instructions, subgoals, norm_state)
        actions, memory = self.act_tokens(memory, front, wrist, tokens, mask, key)
        if self.delta_joints:  # host: openpi AbsoluteActions over the 7 joints, gripper stays absolute
            actions = actions.copy()
            actions[..., :7] += state[:, None, :7]
        return actions, memory

    def act_tokens(self, memory, front, wrist, tokens, token_mask, key):
        """``act`` with prompts already tokenised: tokens int32 [B, max_token_len], mask bool."""
        front, wrist = np.asarray(front), np.asarray(wrist)  # host
        B = front.shape[0]
        for name, x in (("front", front), ("wrist", wrist)):
            if x.dtype != np.uint8 or x.ndim != 4 or x.shape[-1] != 3 or x.shape[0] != B:
                raise ValueError(f"{name}: expected uint8 [B={B}, H, W, 3], got {x.dtype} {x.shape}")
        if tokens.shape != (B, self.cfg.max_token_len):
            raise ValueError(f"tokens: expected [{B}, {self.cfg.max_token_len}], got {tokens.shape}")
        self._check_capacity(memory, np.ones(B, np.int32))
        keys = key if (jnp.ndim(key) == 1 and key.shape[0] == B) else jax.random.split(key, B)
        actions, memory = self._padded(self._step, memory, B, front, wrist, tokens, token_mask, keys)
        return np.asarray(actions), memory

    def bucket(self, batch: int) -> int:
        for b in self.buckets:
            if batch <= b:
                return b
        return -(-batch // self.buckets[-1]) * self.buckets[-1]

    def _padded(self, fn, memory, B, *arrays):  # host: pad the batch to its bucket, call, unpad
        P = self.bucket(B)

        def pad(x):
            x = jnp.asarray(x) if not isinstance(x, jax.Array) else x
            return x if P == B else jnp.concatenate([x, jnp.repeat(x[-1:], P - B, axis=0)], axis=0)

        out = fn(self.params, jax.tree.map(pad, memory), *(pad(a) for a in arrays))
        return jax.tree.map(lambda x: x[:B], out)



# ---------------------------------------------------------------------- device functions
# One compiled function per (config, dtype, steps, modulator) shared by every policy instance;
# jit then keeps one executable per batch-size bucket.


def _encode(params, images_u8, cfg: Pi05Config, dt):
    x = resize_images(images_u8, cfg.siglip.image_size)
    return M.siglip(params["PaliGemma"]["img"], x, cfg, dt)


@functools.lru_cache(maxsize=None)
def _jitted_add(cfg: Pi05Config, dtype: str):
    dt = jnp.dtype(dtype)

    def add(params, memory, frames, valid):
        feats = MOD.frame_features(params[MODULATOR_KEY], _encode(params, frames, cfg, dt), cfg, dt)
        return MOD.push(memory, feats, valid)
    return jax.jit(add)


@functools.lru_cache(maxsize=None)
def _jitted_step(cfg: Pi05Config, dtype: str, num_steps: int, use_modulator: bool,
                 unroll_expert: bool = False, fused: bool = False, unroll_steps: bool = False,
                 attn_impl: str = "xla", presplit: bool = False, split_attn: bool = False):
    dt = jnp.dtype(dtype)
    unroll = True if unroll_expert else 1

    def step(params, memory, front, wrist, tokens, token_mask, keys, *, q01, q99):
        B = front.shape[0]
        # both cameras in one SigLIP pass (per-image independent; twice the batch, half the launches)
        image_tokens = jnp.split(_encode(params, jnp.concatenate([front, wrist], axis=0), cfg, dt), 2, axis=0)
        obs = M.Observation((None, None), (jnp.ones(B, bool), jnp.ones(B, bool)), tokens, token_mask)
        mod = None
        if use_modulator:
            mp = params[MODULATOR_KEY]
            memory = MOD.push(memory, MOD.frame_features(mp, image_tokens[0], cfg, dt), jnp.ones(B, bool))
            mod = MOD.layer_inputs(mp, MOD.memory_tokens(mp, memory, cfg, dt), dt)
        _, kv, pm = M.fill_kv_cache(params, obs, cfg, dt, image_tokens, attn_impl=attn_impl)
        noise = jax.vmap(lambda k: jax.random.normal(k, (cfg.action_horizon, cfg.action_dim)))(keys)
        if fused:
            x0 = M.denoise_fused(params, kv, pm, noise, cfg, dt, num_steps, mod, unroll=unroll,
                                 unroll_steps=unroll_steps, attn_impl=attn_impl, presplit=presplit,
                                 split_attn=split_attn)
        else:
            x0 = M.denoise(params, kv, pm, noise, cfg, dt, num_steps, mod, unroll=unroll)
        a = x0[..., :ROBOT_DIM].astype(jnp.float32)
        return (a + 1.0) / 2.0 * (q99 - q01 + 1e-6) + q01, memory
    return jax.jit(step)
