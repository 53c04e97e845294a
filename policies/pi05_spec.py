"""``--checkpoint`` strings of policy ``pi05`` -> a loaded ``Pi05Policy`` (host code).

Forms (options after the first comma, ``key=value``, comma separated):

    DIR[,tokenizer=PATH][,asset_id=ID | ,norm_stats=PATH][,config=pi05][,dtype=bfloat16]
        [,delta_joints=0][,modulator=1][,num_steps=10][,capacity=N][,fused=0]
    random:CONFIG[,dtype=float32][,tokenizer=PATH][,capacity=N][,num_steps=10][,fused=0]

``fused=1``: the fused denoising loop with unrolled expert layers (``model.denoise_fused``; the
B = 1 latency path, 31.8 ms vs 42.1 ms per chunk on an H100, BENCHMARKS.md); same actions up to
float rounding.

``DIR`` is an openpi checkpoint step directory (``DIR/params`` + ``DIR/assets/<id>/norm_stats.json``)
or the params directory itself (then ``norm_stats=`` is needed unless ``DIR/../assets`` holds
one asset id), or a training run of ``python -m ledger_jax.train`` (``DIR/checkpoints/<step>/``:
its latest step). The PaliGemma tokenizer cannot be downloaded here: it is taken from ``tokenizer=``,
else ``DIR/paligemma_tokenizer.model``, ``DIR/assets/paligemma_tokenizer.model``, the tokenizer a
training run saved (``DIR/assets/tokenizer.model``), or openpi's download cache
(``$OPENPI_DATA_HOME`` or ``~/.cache/openpi``)``/big_vision/paligemma_tokenizer.model``. The model
config is ``config=``, else the one a training run saved (``DIR/assets/model_config.json``), else
``pi05``.

``random:CONFIG`` (``small``, ``tiny``, ``pi05``) builds random weights with identity norm stats,
for tests and benchmarks; without ``tokenizer=`` prompts are encoded byte-wise
(:class:`ByteTokenizer`), which is fine for random weights and nothing else.

Every problem (missing directory, unreadable or mismatching checkpoint, missing tokenizer or
norm stats, unknown option) raises ``ValueError`` naming it, before any episode runs.
"""
from __future__ import annotations

import dataclasses
import difflib
import glob
import os
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

RANDOM_PREFIX = "random:"
# Frames an episode's memory must hold: (demo + rollout) / 16 per query; 128 covers every task.
RANDOM_CAPACITY = 128
_OPTIONS = {"tokenizer": str, "asset_id": str, "norm_stats": str, "config": str, "dtype": str,
            "delta_joints": bool, "modulator": bool, "num_steps": int, "capacity": int, "fused": bool}


class ByteTokenizer:
    """Prompt tokens for random-weight runs without a sentencepiece model: BOS (1) + UTF-8 bytes
    folded into the vocabulary, padded like ``PromptTokenizer`` (same prompt text and state bins)."""

    def __init__(self, vocab_size: int, max_len: int):
        from policies.pi05.tokenizer import ROBOMME_TEMPLATE
        self.vocab_size, self.max_len, self.template = int(vocab_size), int(max_len), ROBOMME_TEMPLATE

    def tokenize(self, instruction: str, subgoal: str, state: Optional[np.ndarray]):
        from policies.pi05.tokenizer import format_prompt
        text = format_prompt(instruction, subgoal, state, self.template).encode("utf-8")
        ids = [1] + [2 + b % (self.vocab_size - 2) for b in text]
        ids = ids[: self.max_len]
        n = len(ids)
        return (np.asarray(ids + [0] * (self.max_len - n), np.int32),
                np.asarray([True] * n + [False] * (self.max_len - n), bool))

    def tokenize_batch(self, instructions: Sequence[str], subgoals: Sequence[str], states):
        out = [self.tokenize(i, s, None if states is None else states[b])
               for b, (i, s) in enumerate(zip(instructions, subgoals))]
        return np.stack([t for t, _ in out]), np.stack([m for _, m in out])


def parse(checkpoint: str) -> Tuple[str, Dict[str, Any]]:
    """``"DIR,k=v,..."`` -> (DIR, {k: typed v}); unknown keys name the valid ones, closest first."""
    if not checkpoint or not str(checkpoint).strip():
        raise ValueError("policy 'pi05' needs --checkpoint (an openpi params directory, or random:small "
                         "for random weights)")
    head, *rest = [p.strip() for p in str(checkpoint).split(",")]
    opts: Dict[str, Any] = {}
    for item in rest:
        if "=" not in item:
            raise ValueError(f"checkpoint option {item!r}: expected key=value")
        k, v = (x.strip() for x in item.split("=", 1))
        if k not in _OPTIONS:
            close = difflib.get_close_matches(k, _OPTIONS, n=len(_OPTIONS), cutoff=0.0)
            raise ValueError(f"checkpoint option {k!r} unknown; valid: {', '.join(close)}")
        typ = _OPTIONS[k]
        try:
            if typ is bool:
                if v.lower() not in ("0", "1", "true", "false", "yes", "no"):
                    raise ValueError(v)
                opts[k] = v.lower() in ("1", "true", "yes")
            else:
                opts[k] = typ(v)
        except ValueError:
            raise ValueError(f"checkpoint option {k!r}: cannot use {v!r} (expected {typ.__name__})") from None
    return head, opts


def _tokenizer_path(dirs: Sequence[str], given: Optional[str]) -> str:
    if given:
        if not os.path.isfile(given):
            raise ValueError(f"checkpoint option 'tokenizer': no file {given}")
        return given
    home = os.environ.get("OPENPI_DATA_HOME", os.path.expanduser("~/.cache/openpi"))
    cands = [os.path.join(d, n) for d in dirs for n in ("paligemma_tokenizer.model",
                                                      os.path.join("assets", "paligemma_tokenizer.model"),
                                                      os.path.join("assets", "tokenizer.model"))]
    cands.append(os.path.join(home, "big_vision", "paligemma_tokenizer.model"))
    for c in cands:
        if os.path.isfile(c):
            return c
    raise ValueError("pi05 checkpoint: PaliGemma tokenizer not found (pass ,tokenizer=PATH to "
                     f"paligemma_tokenizer.model; looked in {', '.join(cands)})")


def _norm_stats_path(root: str, opts: Dict[str, Any]) -> str:
    if "norm_stats" in opts:
        p = opts["norm_stats"]
        p = os.path.join(p, "norm_stats.json") if os.path.isdir(p) else p
        if not os.path.isfile(p):
            raise ValueError(f"checkpoint option 'norm_stats': no file {p}")
        return p
    assets = os.path.join(root, "assets")
    found = sorted(glob.glob(os.path.join(assets, "*", "norm_stats.json")))
    ids = [os.path.basename(os.path.dirname(f)) for f in found]
    if "asset_id" in opts:
        if opts["asset_id"] not in ids:
            close = difflib.get_close_matches(opts["asset_id"], ids, n=len(ids), cutoff=0.0)
            raise ValueError(f"checkpoint option 'asset_id': {opts['asset_id']!r} has no norm_stats.json under "
                             f"{assets} (asset ids there: {', '.join(close) or 'none'})")
        return found[ids.index(opts["asset_id"])]
    if len(found) == 1:
        return found[0]
    if not found:
        raise ValueError(f"pi05 checkpoint: no {assets}/<asset_id>/norm_stats.json (pass ,norm_stats=PATH)")
    raise ValueError(f"pi05 checkpoint: several asset ids under {assets} ({', '.join(ids)}); pass ,asset_id=ID")


def latest_step_dir(run: str) -> Optional[str]:
    """A training run directory -> its latest complete ``checkpoints/<step>`` (None if not a run)."""
    ck = os.path.join(run, "checkpoints")
    if not os.path.isdir(ck):
        return None
    steps = [int(d) for d in os.listdir(ck) if d.isdigit() and os.path.isdir(os.path.join(ck, d, "params"))]
    if not steps:
        raise ValueError(f"pi05 checkpoint: training run {run} has no complete checkpoint under {ck}")
    return os.path.join(ck, str(max(steps)))


def model_config(step_dir: str, name: Optional[str]):
    """``config=NAME``, else the config a training run saved beside its weights, else ``pi05``."""
    import json

    from policies.pi05.config import Pi05Config, get_config
    saved = os.path.join(step_dir, "assets", "model_config.json")
    if name is None and os.path.isfile(saved):
        with open(saved) as f:
            return Pi05Config.from_dict(json.load(f))
    return get_config(name or "pi05")


def load(checkpoint: str):
    """# host: the ``Pi05Policy`` a ``--checkpoint`` string names (see the module docstring)."""
    import jax.numpy as jnp
    from policies.pi05 import CheckpointError, NormStats, Pi05Policy, PromptTokenizer, get_config, load_params

    head, opts = parse(checkpoint)
    if head.startswith(RANDOM_PREFIX):
        name = head[len(RANDOM_PREFIX):]
        bad = sorted(set(opts) - {"dtype", "tokenizer", "capacity", "num_steps", "fused"})
        if bad:
            raise ValueError(f"checkpoint option {bad[0]!r} does not apply to random weights")
        try:
            cfg = get_config(name)
        except KeyError as e:
            raise ValueError(f"checkpoint {head!r}: {e.args[0]}") from None
        cap = opts.get("capacity", max(RANDOM_CAPACITY, cfg.modulator.capacity))
        cfg = cfg.replace(modulator=dataclasses.replace(cfg.modulator, capacity=cap))
        dtype = opts.get("dtype", cfg.dtype)
        tok = None
        if "tokenizer" in opts:
            tok = PromptTokenizer(_tokenizer_path([], opts["tokenizer"]), cfg.max_token_len)
        fused = opts.get("fused", False)
        pol = Pi05Policy.random(cfg, dtype=dtype, tokenizer=tok, num_steps=opts.get("num_steps", 10),
                                fused_denoise=fused, unroll_expert=fused)
        if pol.tokenizer is None:
            pol.tokenizer = ByteTokenizer(cfg.vocab_size, cfg.max_token_len)
        return pol

    root = os.path.abspath(os.path.expanduser(head))
    if not os.path.isdir(root):
        raise ValueError(f"pi05 checkpoint directory not found: {root}")
    root = latest_step_dir(root) or root
    params_dir = os.path.join(root, "params") if os.path.isdir(os.path.join(root, "params")) else root
    step_dir = root if params_dir != root else os.path.dirname(root)
    norm = _norm_stats_path(step_dir, opts)
    tok = _tokenizer_path([root, step_dir], opts.get("tokenizer"))
    kw = {k: opts[k] for k in ("delta_joints", "num_steps") if k in opts}
    kw["use_modulator"] = opts.get("modulator", True)
    kw["fused_denoise"] = kw["unroll_expert"] = opts.get("fused", False)
    dtype = opts.get("dtype", "bfloat16")
    try:  # Pi05Policy.from_checkpoint, with the frame memory's capacity (not a parameter) settable
        cfg = model_config(step_dir, opts.get("config"))
        if "capacity" in opts:
            cfg = cfg.replace(modulator=dataclasses.replace(cfg.modulator, capacity=opts["capacity"]))
        params = load_params(params_dir, cfg, dtype=jnp.dtype(dtype), modulator=kw["use_modulator"])
        return Pi05Policy(cfg, params, NormStats.load(norm), PromptTokenizer(tok, cfg.max_token_len),
                          dtype=dtype, **kw)
    except CheckpointError:
        raise
    except (KeyError, TypeError, FileNotFoundError, OSError) as e:
        raise ValueError(f"pi05 checkpoint {root}: {e}") from None
