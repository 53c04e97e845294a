"""Configurations of the pi0.5 port (openpi ``Pi0Config(pi05=True)`` and smaller sizes).

Sizes follow openpi at commit 15a9616 (``gemma.get_config`` variants and the SigLIP So400m/14
preset); ``tiny`` is the golden data's model (tests/data/golden/pi05_tiny.json) and ``small`` is a
CPU-test model that is faster still (fewer image tokens come from a 56x56 input).

``micro`` and ``mid`` are the models of the training configs ``tiny`` and ``small``
(``ledger_jax.train``): the engine's own 1024-piece tokenizer (``TOKENIZER_VOCAB``), 128 prompt
tokens (the longest prompt of the shipped tokenizer is 99), 16 tokens per memory frame (a 4x4
pool) as the full model has. ``micro`` is ``small``'s sizes (CPU, CI); ``mid`` is ~29M parameters
(SigLIP 256 wide x 4 deep on 112x112 input, Gemma 512 x 6, action expert 256 x 6) for one GPU.
A trained checkpoint records its full config (``to_dict``), so it loads whatever its name.
"""
from __future__ import annotations

import dataclasses
import difflib


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int


@dataclasses.dataclass(frozen=True)
class SiglipConfig:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    patch: int = 14
    image_size: int = 224

    @property
    def grid(self) -> int:
        return self.image_size // self.patch

    @property
    def tokens(self) -> int:
        return self.grid * self.grid


@dataclasses.dataclass(frozen=True)
class ModulatorConfig:
    """The frame-sampling modulator (paper Eq. 3): N sampled frames, each pooled to pool x pool tokens."""
    num_frames: int = 32
    pool: int = 4
    num_heads: int = 4
    capacity: int = 512  # frames an episode's frame cache can hold (demonstration + rollout)


GEMMA_VARIANTS = {
    "dummy": GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
    "gemma_300m": GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_2b": GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
}

IMAGE_KEYS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


@dataclasses.dataclass(frozen=True)
class Pi05Config:
    name: str
    llm: GemmaConfig
    expert: GemmaConfig
    siglip: SiglipConfig
    vocab_size: int = 257_152
    action_dim: int = 32
    action_horizon: int = 50
    max_token_len: int = 200
    dtype: str = "bfloat16"  # compute dtype (openpi Pi0Config.dtype); parameters keep their own dtype
    modulator: ModulatorConfig = ModulatorConfig()

    def __post_init__(self):
        if self.llm.depth != self.expert.depth:
            raise ValueError(f"{self.name}: llm.depth {self.llm.depth} != expert.depth {self.expert.depth}")
        for f in ("head_dim", "num_heads", "num_kv_heads"):
            if getattr(self.llm, f) != getattr(self.expert, f):
                raise ValueError(f"{self.name}: llm.{f} must equal expert.{f} (shared attention)")
        if self.expert.width % self.modulator.num_heads:
            raise ValueError(f"{self.name}: expert.width must divide by modulator.num_heads")
        if self.siglip.grid % self.modulator.pool:
            raise ValueError(f"{self.name}: SigLIP grid {self.siglip.grid} must divide by modulator.pool")

    def replace(self, **kw) -> "Pi05Config":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Pi05Config":
        """Inverse of ``to_dict``; an unknown or missing field is a ``ValueError`` naming it."""
        parts = {"llm": GemmaConfig, "expert": GemmaConfig, "siglip": SiglipConfig, "modulator": ModulatorConfig}
        _check_fields(cls, d, "config")
        kw = {}
        for k, v in d.items():
            if k in parts:
                _check_fields(parts[k], v, f"config.{k}")
                v = parts[k](**v)
            kw[k] = v
        return cls(**kw)


def _check_fields(typ, d: dict, where: str) -> None:
    names = [f.name for f in dataclasses.fields(typ)]
    required = [f.name for f in dataclasses.fields(typ)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    for k in d:
        if k not in names:
            close = difflib.get_close_matches(k, names, n=1, cutoff=0.0)
            raise ValueError(f"{where}: unknown field {k!r} (closest: {close[0]!r})")
    for k in required:
        if k not in d:
            raise ValueError(f"{where}: missing field {k!r}")


TOKENIZER_VOCAB = 1024  # pieces of the engine's own tokenizer (ledger_jax.train.tokenizer)


def _engine_model(name: str, llm: GemmaConfig, expert: GemmaConfig, siglip: SiglipConfig) -> "Pi05Config":
    """A model of the training configs: the engine's tokenizer, 128 prompt tokens, 20-step chunks,
    32 memory frames of 16 tokens, room for 512 frames an episode."""
    return Pi05Config(name=name, llm=llm, expert=expert, siglip=siglip, vocab_size=TOKENIZER_VOCAB,
                      action_horizon=20, max_token_len=128,
                      modulator=ModulatorConfig(num_frames=32, pool=4, num_heads=4, capacity=512))


CONFIGS = {
    "pi05": Pi05Config(
        name="pi05",
        llm=GEMMA_VARIANTS["gemma_2b"],
        expert=GEMMA_VARIANTS["gemma_300m"],
        siglip=SiglipConfig(width=1152, depth=27, mlp_dim=4304, num_heads=16),
    ),
    "tiny": Pi05Config(
        name="tiny",
        llm=GEMMA_VARIANTS["dummy"],
        expert=GEMMA_VARIANTS["dummy"],
        siglip=SiglipConfig(width=32, depth=2, mlp_dim=128, num_heads=2),
        vocab_size=1000,
        action_horizon=10,
        max_token_len=24,
        dtype="float32",
    ),
    "small": Pi05Config(
        name="small",
        llm=GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=8),
        expert=GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=8),
        siglip=SiglipConfig(width=16, depth=1, mlp_dim=32, num_heads=2, image_size=56),
        vocab_size=1000,
        action_horizon=20,
        max_token_len=48,
        dtype="float32",
        modulator=ModulatorConfig(num_frames=32, pool=2, num_heads=4, capacity=64),
    ),
    "micro": _engine_model(
        "micro",
        GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=8),
        GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=8),
        SiglipConfig(width=16, depth=1, mlp_dim=32, num_heads=2, image_size=56)),
    "mid": _engine_model(
        "mid",
        GemmaConfig(width=512, depth=6, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=64),
        GemmaConfig(width=256, depth=6, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=64),
        SiglipConfig(width=256, depth=4, mlp_dim=1024, num_heads=4, image_size=112)),
}


def get_config(name: str) -> Pi05Config:
    """The named config; an unknown name lists the valid ones, closest first."""
    if name in CONFIGS:
        return CONFIGS[name]
    close = difflib.get_close_matches(name, CONFIGS, n=len(CONFIGS), cutoff=0.0)
    raise KeyError(f"unknown pi05 config {name!r}; valid: {', '.join(close)}")
