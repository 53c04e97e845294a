"""Training configurations: the registry ``TRAIN_CONFIGS`` (``tiny``, ``small``, ``pi05``) and ``TrainConfig``.

A training config names its model (``policies.pi05.config``: ``micro``, ``mid``, ``pi05``), the
optimiser (openpi's pi0 defaults: AdamW b1 0.9, b2 0.95, weight decay 1e-10, warmup + cosine
decay to a tenth of the peak, global-norm clipping at 1, EMA 0.99 of the weights), the batch, the
subgoal-dropout curriculum and how often to log, save and evaluate. Every field can be changed
from the command line; the config a run used is saved as ``RUN/train_config.json`` and a resumed
run continues with it (only ``steps`` and the logging / saving / evaluation cadence may change).
"""
from __future__ import annotations

import dataclasses
import difflib
import json
from typing import Any, Dict, Mapping, Optional, Tuple

from envs.tasks.base import SUITES

# The paper's curriculum (Sec. "Short-Term Memory"): temporal and procedural suites drop the
# subgoal with probability 0.9, spatial and object suites with 0.15.
DEFAULT_DROPOUT = {"Counting": 0.9, "Imitation": 0.9, "Permanence": 0.15, "Reference": 0.15}
IMAGES = ("auto", "host", "device", "device-apart")
DTYPES = ("bfloat16", "float32")
# what a resumed run may change; everything else must match the run's saved config
RESUMABLE = ("steps", "log_every", "save_every", "keep", "eval_every", "eval_tasks", "eval_episodes", "eval_batch",
             "progress", "prefetch")


class TrainConfigError(ValueError):
    """A bad training config field (the message names it and the closest valid value)."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    name: str
    model: str                      # policies.pi05.config name
    batch: int
    steps: int
    lr: float                       # peak learning rate
    warmup: int
    decay_steps: int                # step where the cosine reaches decay_lr, warmup included (0: steps)
    decay_lr: float                 # learning rate at the end of the decay
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 1e-10
    clip: float = 1.0               # global-norm gradient clipping
    ema_decay: float = 0.99         # 0: no EMA (the checkpoint's params are the raw weights)
    dtype: str = "bfloat16"         # compute dtype; master weights and optimiser state are float32
    remat: bool = False             # recompute every layer in the backward pass
    lora: bool = False              # LoRA on the Gemma layers (openpi's gemma_2b_lora / gemma_300m_lora)
    memory_grad: bool = False       # backpropagate into SigLIP through the 32 memory frames too
    dropout: Tuple[Tuple[str, float], ...] = tuple(DEFAULT_DROPOUT.items())  # (suite or task, p)
    seed: int = 0
    images: str = "auto"            # host: ds.images; device: ds.device_source().render inside the step;
                                    # device-apart: rendered on the device by one program per task, before the step
    fsdp: bool = False              # shard parameters and optimiser state over the mesh (else replicated)
    log_every: int = 10
    save_every: int = 1000
    keep: int = 3
    eval_every: int = 0             # 0: no evaluation hook
    eval_tasks: str = "VideoUnmask,PickXtimes"
    eval_episodes: int = 2
    eval_batch: int = 2
    init: str = ""                  # openpi checkpoint (pi05_base) to start from; "" = random weights
    tokenizer: str = ""             # sentencepiece model; "" = the engine's shipped tokenizer
    asset_id: str = "robomme"       # norm stats go to assets/<asset_id>/norm_stats.json
    progress: bool = True
    prefetch: int = 2               # batches prepared ahead on the host

    def dropout_for(self, task: str, suite: str) -> float:
        """The subgoal dropout of one sample: its task's entry, else its suite's, else 0."""
        d = dict(self.dropout)
        return float(d.get(task, d.get(suite, 0.0)))

    def model_config(self):
        """The model's ``Pi05Config`` with the 20-step action chunk the engine trains and acts on
        (``policies.pi05.CHUNK``; openpi's pi0.5 default is 50)."""
        from policies.pi05.config import get_config
        from policies.pi05.policy import CHUNK
        return get_config(self.model).replace(action_horizon=CHUNK)

    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["dropout"] = dict(self.dropout)
        return d

    def replace(self, **kw) -> "TrainConfig":
        cfg = dataclasses.replace(self, **kw)
        validate(cfg)
        return cfg


TRAIN_CONFIGS: Dict[str, TrainConfig] = {
    # CPU and CI: the micro model, every step logged
    "tiny": TrainConfig(name="tiny", model="micro", batch=8, steps=100, lr=1e-3, warmup=10, decay_steps=0,
                        decay_lr=1e-4, log_every=1, save_every=50, eval_episodes=1, eval_batch=1),
    # one GPU in minutes: the ~29M-parameter mid model
    "small": TrainConfig(name="small", model="mid", batch=256, steps=20_000, lr=3e-4, warmup=500, decay_steps=0,
                         decay_lr=3e-5, save_every=1000),
    # the paper's fine-tune: pi0.5 from pi05_base, 80k steps at batch 64 (openpi's pi0 optimiser)
    "pi05": TrainConfig(name="pi05", model="pi05", batch=64, steps=80_000, lr=2.5e-5, warmup=1000,
                        decay_steps=30_000, decay_lr=2.5e-6, remat=True, fsdp=True, save_every=5000),
}


def suggest(name: str, valid) -> str:
    close = difflib.get_close_matches(str(name), list(valid), n=1, cutoff=0.0)
    return f" (closest: {close[0]!r})" if close else ""


def get(name: str) -> TrainConfig:
    if name not in TRAIN_CONFIGS:
        raise TrainConfigError(f"unknown training config {name!r}; valid: {', '.join(TRAIN_CONFIGS)}"
                               f"{suggest(name, TRAIN_CONFIGS)}")
    return TRAIN_CONFIGS[name]


def parse_dropout(spec: str, base: Tuple[Tuple[str, float], ...] = ()) -> Tuple[Tuple[str, float], ...]:
    """``"Counting=0.9,PickXtimes=0.5"`` on top of ``base``; keys are suite or task names."""
    from envs.tasks import MODULES
    out = dict(base)
    for item in (s.strip() for s in spec.split(",") if s.strip()):
        if "=" not in item:
            raise TrainConfigError(f"field 'dropout': expected NAME=P, got {item!r}")
        k, v = (x.strip() for x in item.split("=", 1))
        valid = list(SUITES) + list(MODULES)
        if k not in valid:
            raise TrainConfigError(f"field 'dropout': {k!r} is neither a suite nor a task{suggest(k, valid)}")
        try:
            out[k] = float(v)
        except ValueError:
            raise TrainConfigError(f"field 'dropout': {k}={v!r} is not a number") from None
    return tuple(out.items())


def validate(cfg: TrainConfig) -> None:
    from policies.pi05.config import CONFIGS
    if cfg.model not in CONFIGS:
        raise TrainConfigError(f"field 'model': unknown model config {cfg.model!r}{suggest(cfg.model, CONFIGS)}")
    if cfg.dtype not in DTYPES:
        raise TrainConfigError(f"field 'dtype': {cfg.dtype!r} is not one of {DTYPES}{suggest(cfg.dtype, DTYPES)}")
    if cfg.images not in IMAGES:
        raise TrainConfigError(f"field 'images': {cfg.images!r} is not one of {IMAGES}{suggest(cfg.images, IMAGES)}")
    for f in ("batch", "steps", "log_every", "save_every", "keep", "eval_episodes", "eval_batch", "prefetch"):
        if getattr(cfg, f) < 1:
            raise TrainConfigError(f"field {f!r}: must be >= 1, got {getattr(cfg, f)}")
    for f in ("warmup", "decay_steps", "eval_every"):
        if getattr(cfg, f) < 0:
            raise TrainConfigError(f"field {f!r}: must be >= 0, got {getattr(cfg, f)}")
    if not 0.0 <= cfg.ema_decay < 1.0:
        raise TrainConfigError(f"field 'ema_decay': must be in [0, 1), got {cfg.ema_decay}")
    for k, p in cfg.dropout:
        if not 0.0 <= p <= 1.0:
            raise TrainConfigError(f"field 'dropout': {k}={p} is not a probability")
    if cfg.lr <= 0:
        raise TrainConfigError(f"field 'lr': must be > 0, got {cfg.lr}")


def from_mapping(d: Mapping[str, Any], base: Optional[TrainConfig] = None) -> TrainConfig:
    """A config from a dict (``train_config.json``); unknown fields are named with the closest one."""
    names = [f.name for f in dataclasses.fields(TrainConfig)]
    for k in d:
        if k not in names:
            raise TrainConfigError(f"unknown training config field {k!r}{suggest(k, names)}")
    kw = dict(d)
    if "dropout" in kw and isinstance(kw["dropout"], Mapping):
        kw["dropout"] = tuple((str(k), float(v)) for k, v in kw["dropout"].items())
    if base is None:
        if "name" not in kw:
            raise TrainConfigError("training config: missing field 'name'")
        base = get(kw["name"]) if kw["name"] in TRAIN_CONFIGS else None
    cfg = dataclasses.replace(base, **kw) if base is not None else TrainConfig(**kw)
    validate(cfg)
    return cfg


def load(path: str) -> TrainConfig:  # host
    with open(path) as f:
        return from_mapping(json.load(f))


def resume_conflicts(saved: TrainConfig, new: TrainConfig) -> Dict[str, Tuple[Any, Any]]:
    """Fields (other than ``RESUMABLE``) where ``new`` differs from the run's saved config."""
    a, b = saved.to_dict(), new.to_dict()
    return {k: (a[k], b[k]) for k in a if k not in RESUMABLE and a[k] != b[k]}
