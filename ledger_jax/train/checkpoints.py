"""Training checkpoints (host code): an orbax ``CheckpointManager`` over ``RUN/checkpoints/<step>/``.

Each step directory has openpi's layout, so ``--policy pi05 --checkpoint`` loads it as it loads an
openpi checkpoint:

    <step>/params/        {"params": tree}: the weights to act with (EMA, LoRA folded in)
    <step>/train_state/   step, float32 params, frozen params, AdamW state, EMA (resume exactly)
    <step>/assets/<asset_id>/norm_stats.json    openpi's norm-stats file
    <step>/assets/tokenizer.model               the prompt tokenizer trained with
    <step>/assets/model_config.json             the model config (Pi05Config.to_dict)
    <step>/assets/train_config.json             the training config

The assets are one item of the same save (``AssetsSave``), so a step directory is complete or
absent. A restore checks the saved state's tree and shapes against the config's first
(``CheckpointError`` naming the first differing path).
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Dict, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp

from policies.pi05.checkpoint import CheckpointError, check_tree
from policies.pi05.params import flatten

class AssetsHandler(ocp.CheckpointHandler):
    """Writes a dict {relative path: bytes} into the item directory (process 0), reads it back."""

    def save(self, directory, args: "AssetsSave"):
        if jax.process_index() != 0:
            return
        for rel, data in args.files.items():
            p = directory / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)

    def restore(self, directory, args: Optional["AssetsSave"] = None) -> Dict[str, bytes]:
        return {str(p.relative_to(directory)): p.read_bytes() for p in directory.rglob("*")
                if p.is_file() and p.name != "commit_success.txt"}


@ocp.args.register_with_handler(AssetsHandler, for_save=True, for_restore=True)
@dataclasses.dataclass
class AssetsSave(ocp.args.CheckpointArgs):
    files: Dict[str, bytes]


def assets(norm_stats: Dict[str, Any], asset_id: str, tokenizer_path: str, model_config: Dict[str, Any],
           train_config: Dict[str, Any]) -> Dict[str, bytes]:
    with open(tokenizer_path, "rb") as f:
        tok = f.read()
    return {f"{asset_id}/norm_stats.json": json.dumps({"norm_stats": norm_stats}, indent=2).encode(),
            "tokenizer.model": tok,
            "model_config.json": json.dumps(model_config, indent=2).encode(),
            "train_config.json": json.dumps(train_config, indent=2).encode()}


def manager(run_dir: str, keep: int) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    handlers = {"params": ocp.PyTreeCheckpointHandler(), "train_state": ocp.StandardCheckpointHandler(),
                "assets": AssetsHandler()}
    return ocp.CheckpointManager(os.path.abspath(os.path.join(run_dir, "checkpoints")), options=opts,
                                 item_handlers=handlers)


def save(mngr: ocp.CheckpointManager, step: int, state: Dict[str, Any], acting: dict, files: Dict[str, bytes]):
    mngr.save(step, args=ocp.args.Composite(params=ocp.args.PyTreeSave({"params": acting}),
                                            train_state=ocp.args.StandardSave(state), assets=AssetsSave(files)),
              force=True)
    mngr.wait_until_finished()


def _shapes(tree) -> Dict[str, tuple]:
    return {k: tuple(getattr(v, "shape", ())) for k, v in flatten(tree).items()}


def check_state_tree(mngr: ocp.CheckpointManager, step: int, abstract: Dict[str, Any]) -> None:
    """The saved train state's trainable and frozen parameters against ``abstract``'s."""
    where = os.path.join(str(mngr.directory), str(step), "train_state")
    try:
        md = mngr.item_metadata(step)["train_state"]
    except Exception as e:  # orbax raises several types for unreadable metadata
        raise CheckpointError(f"{where}: not a readable train state ({type(e).__name__}: {e})") from e
    md = getattr(md, "tree", md)
    for part in ("params", "frozen"):
        got = _shapes(md.get(part) or {})
        want = _shapes(abstract[part])
        check_tree(got, want, f"{where} ({part})")


def restore(mngr: ocp.CheckpointManager, step: int, abstract: Dict[str, Any]) -> Dict[str, Any]:
    """The train state of ``step`` onto ``abstract``'s shardings (tree checked first)."""
    check_state_tree(mngr, step, abstract)
    out = mngr.restore(step, args=ocp.args.Composite(train_state=ocp.args.StandardRestore(abstract)))
    return out["train_state"]


def restore_assets(mngr: ocp.CheckpointManager, step: int) -> Dict[str, bytes]:
    return mngr.restore(step, args=ocp.args.Composite(assets=AssetsSave({})))["assets"]


def abstract_of(tree, shardings=None):
    """``jax.ShapeDtypeStruct`` leaves (with shardings when given) for a restore target."""
    if shardings is None:
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), tree)
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=s), tree, shardings)
