"""``python -m ledger_jax.train --config tiny|small|pi05 --data DIR --steps N --out RUN [--resume]``.

Exit status: 0 trained to ``--steps``; 130 stopped by SIGINT / SIGTERM (a checkpoint was saved:
``--resume`` continues); 3 stopped on a non-finite loss (the last good checkpoint is kept); 2 a
bad config, dataset, output folder or checkpoint (the message names the field, feature or path).
"""
from __future__ import annotations

import argparse
import sys
from typing import Any, Dict, Optional, Sequence

from ledger_jax.train import config as TC

# flag -> (TrainConfig field, type, help)
FLAGS = {
    "--batch": ("batch", int, "global batch (all devices and hosts)"),
    "--lr": ("lr", float, "peak learning rate"),
    "--warmup": ("warmup", int, "linear warmup steps"),
    "--decay-steps": ("decay_steps", int, "step where the cosine decay ends (warmup included; 0 = --steps)"),
    "--decay-lr": ("decay_lr", float, "learning rate at the end of the decay"),
    "--clip": ("clip", float, "global gradient-norm clip"),
    "--ema-decay": ("ema_decay", float, "EMA decay of the weights (0: none)"),
    "--weight-decay": ("weight_decay", float, "AdamW weight decay"),
    "--dtype": ("dtype", str, "compute dtype: bfloat16 | float32 (master weights stay float32)"),
    "--seed": ("seed", int, "data order, dropout and noise seed"),
    "--images": ("images", str, "auto | host (ds.images) | device (rendered inside the step) | device-apart (one render program per task, compiled at once, before the step)"),
    "--log-every": ("log_every", int, "steps between metrics lines"),
    "--save-every": ("save_every", int, "steps between checkpoints"),
    "--keep": ("keep", int, "checkpoints kept"),
    "--eval-every": ("eval_every", int, "steps between evaluation sweeps (0: none)"),
    "--eval-tasks": ("eval_tasks", str, "tasks of the evaluation sweep"),
    "--eval-episodes": ("eval_episodes", int, "episodes per task of the evaluation sweep"),
    "--eval-batch": ("eval_batch", int, "episodes stepped at once in the evaluation sweep"),
    "--init": ("init", str, "openpi checkpoint (params directory or step) to start from, e.g. pi05_base"),
    "--tokenizer": ("tokenizer", str, "sentencepiece model (pi05 with --init: PaliGemma's)"),
    "--asset-id": ("asset_id", str, "norm stats go to assets/<id>/norm_stats.json"),
    "--prefetch": ("prefetch", int, "batches prepared ahead"),
}
SWITCHES = {"--remat": "remat", "--lora": "lora", "--memory-grad": "memory_grad", "--fsdp": "fsdp"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ledger_jax.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", help=f"training config: {', '.join(TC.TRAIN_CONFIGS)} (a resumed run keeps its own)")
    p.add_argument("--data", help="dataset directory (states format or LeRobot)")
    p.add_argument("--steps", type=int, help="train until this many optimizer steps")
    p.add_argument("--out", required=True, help="run directory (metrics.jsonl, loss.png, checkpoints/<step>/)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    for flag, (field, typ, hlp) in FLAGS.items():
        p.add_argument(flag, dest=field, type=typ, help=hlp)
    for flag, field in SWITCHES.items():
        p.add_argument(flag, dest=field, action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--dropout", help="subgoal dropout per suite or task, e.g. 'Counting=0.9,PickXtimes=0.5' "
                                     "(on top of the defaults: Counting/Imitation 0.9, Permanence/Reference 0.15)")
    p.add_argument("--no-progress", dest="progress", action="store_false", default=None, help="no progress bar")
    g = p.add_argument_group("multi-host (one process per host, as the sweep: docs/MULTIHOST.md)")
    g.add_argument("--coordinator", help="HOST:PORT of process 0 ($JAX_COORDINATOR_ADDRESS)")
    g.add_argument("--num-hosts", dest="num_hosts", type=int, help="processes ($JAX_NUM_PROCESSES)")
    g.add_argument("--host-index", dest="host_index", type=int, help="this process ($JAX_PROCESS_ID)")
    return p


def overrides_of(args: argparse.Namespace, base: TC.TrainConfig) -> Dict[str, Any]:
    out = {f: getattr(args, f) for f, _, _ in FLAGS.values() if getattr(args, f) is not None}
    out.update({f: getattr(args, f) for f in SWITCHES.values() if getattr(args, f) is not None})
    if args.steps is not None:
        out["steps"] = args.steps
    if args.progress is not None:
        out["progress"] = args.progress
    if args.dropout:
        out["dropout"] = TC.parse_dropout(args.dropout, base.dropout)
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:  # host
    import os

    from envs.physics import enable_compilation_cache
    from ledger_jax import distributed as DI
    from ledger_jax.config import ConfigError
    from ledger_jax.train import data as D
    from ledger_jax.train import loop as L
    from policies.pi05.checkpoint import CheckpointError

    args = build_parser().parse_args(argv)
    try:
        cluster = DI.from_flags(args.coordinator, args.num_hosts, args.host_index)
        DI.initialize(cluster)
        enable_compilation_cache()
        saved = os.path.join(args.out, L.CONFIG_FILE)
        if args.resume and not args.config:
            if not os.path.exists(saved):
                raise L.TrainError(f"--resume: {args.out} holds no training run (no {L.CONFIG_FILE})")
            base = TC.load(saved)
        elif not args.config:
            raise TC.TrainConfigError(f"--config: required for a new run ({', '.join(TC.TRAIN_CONFIGS)})")
        else:
            base = TC.get(args.config)
        if not args.data:
            raise TC.TrainConfigError("--data: the dataset directory is required")
        ov = overrides_of(args, base)
        res = L.train(base.replace(**ov), args.out, data=args.data, resume=args.resume, overrides=ov)
    except (TC.TrainConfigError, ConfigError, CheckpointError, D.DatasetMismatch, L.TrainError,
            FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:   # a second Ctrl-C: stopped without a new checkpoint
        print(f"interrupted; the latest checkpoint in {args.out}/checkpoints is kept", file=sys.stderr)
        return 130
    if res.status == "nan":
        print(f"error: {res.message}", file=sys.stderr)
        return 3
    if res.status == "interrupted":
        print(f"{res.message}: {res.checkpoint}; continue with --resume", file=sys.stderr)
        return 130
    print(f"trained to step {res.step}; checkpoint {res.checkpoint}; metrics {args.out}/metrics.jsonl"
          + (f" ({res.message})" if res.message else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
