"""Loading openpi checkpoints and norm stats (host code).

An openpi params directory is an orbax PyTree checkpoint (OCDBT) holding ``{"params": tree}``;
checkpoints written by openpi training end every path with ``/value`` (nnx state), which is
stripped, as ``openpi.models.model.restore_params`` does. A LoRA fine-tune's adapters
(``lora_a`` / ``lora_b``, ``*_lora_a`` / ``*_lora_b``) are folded into their weights on load
(``policies.pi05.lora.merge``). The tree and every shape are checked
against the port's expected tree from metadata alone, before any array is read; the first
mismatching path (sorted) is named in the error.
"""
from __future__ import annotations

import json
import os
import pathlib
from typing import Dict

import jax
import jax.numpy as jnp
import numpy as np

from policies.pi05.config import Pi05Config
from policies.pi05.params import MODULATOR_KEY, flatten, init_params_numpy, param_specs, unflatten


class CheckpointError(ValueError):
    """The checkpoint's tree or shapes do not match the model config."""


def _tree_metadata(path: str):
    import orbax.checkpoint as ocp  # host-only dependency, imported on use

    try:
        with ocp.PyTreeCheckpointer() as ckptr:
            md = ckptr.metadata(path)
    except Exception as e:  # orbax raises several types for unreadable metadata
        raise CheckpointError(f"{path}: not a readable orbax checkpoint ({type(e).__name__}: {e})") from e
    md = getattr(md, "item_metadata", md)
    md = getattr(md, "tree", md)
    if not isinstance(md, dict) or "params" not in md:
        raise CheckpointError(f"{path}: not an openpi params checkpoint (no top-level 'params' item)")
    return md


def _strip_value(flat: Dict[str, object]) -> Dict[str, object]:
    if flat and all(k.endswith("/value") for k in flat):
        return {k[: -len("/value")]: v for k, v in flat.items()}
    return flat


def check_tree(got: Dict[str, tuple], want: Dict[str, tuple], where: str) -> None:
    """Raise ``CheckpointError`` naming the first (sorted) path that is missing, extra or misshapen."""
    for path in sorted(set(got) | set(want)):
        if path not in got:
            raise CheckpointError(f"{where}: missing parameter {path!r} (expected shape {tuple(want[path])})")
        if path not in want:
            raise CheckpointError(f"{where}: unexpected parameter {path!r} (shape {tuple(got[path])}) "
                                  "not in the model tree")
        if tuple(got[path]) != tuple(want[path]):
            raise CheckpointError(f"{where}: parameter {path!r} has shape {tuple(got[path])}, "
                                  f"expected {tuple(want[path])}")


def load_params(path: str | os.PathLike, cfg: Pi05Config, *, dtype=None, modulator: bool = False,
                seed: int = 0) -> dict:
    """Load an openpi params directory as a nested dict of jax arrays (optionally cast to ``dtype``).

    With ``modulator=True`` the ``memory_modulator`` subtree is loaded when the checkpoint has it,
    otherwise initialised from ``seed`` (``f`` zero, so outputs equal the base model's).
    """
    import orbax.checkpoint as ocp

    path = str(pathlib.Path(path).resolve())
    if not os.path.isdir(path):
        raise CheckpointError(f"checkpoint directory not found: {path}")
    md = _tree_metadata(path)
    flat_md = _strip_value(flatten(md["params"]))
    has_mod = any(k.startswith(MODULATOR_KEY + "/") for k in flat_md)
    want = {k: s for k, (s, _, _) in param_specs(cfg, modulator=modulator and has_mod).items()}
    lora = _lora_paths(flat_md, path)
    got = {k: tuple(getattr(v, "shape", ())) for k, v in flat_md.items() if k not in lora}
    if has_mod and not modulator:
        got = {k: v for k, v in got.items() if not k.startswith(MODULATOR_KEY + "/")}
    check_tree(got, want, path)

    item = {"params": md["params"]}
    restore_args = jax.tree.map(lambda _: ocp.ArrayRestoreArgs(restore_type=np.ndarray), item)
    try:
        with ocp.PyTreeCheckpointer() as ckptr:
            restored = ckptr.restore(path, ocp.args.PyTreeRestore(item=item, restore_args=restore_args))["params"]
    except Exception as e:
        raise CheckpointError(f"{path}: array data could not be read ({type(e).__name__}: {e})") from e
    flat = {k: v for k, v in _strip_value(flatten(restored)).items() if k in want or k in lora}
    if lora:  # an openpi LoRA fine-tune: fold the adapters into the weights they adapt
        from policies.pi05.lora import merge
        flat = flatten(merge(unflatten({k: np.asarray(v, np.float32) if k in lora else v for k, v in flat.items()})))
        flat = {k: np.asarray(v) for k, v in flat.items()}
    # cast on the host (numpy / ml_dtypes), then one transfer per leaf: no per-shape XLA converts
    out = {k: jnp.asarray(np.asarray(v) if dtype is None else np.asarray(v).astype(dtype)) for k, v in flat.items()}
    tree = unflatten(out)
    if modulator and not has_mod:
        dt = dtype if dtype is not None else next(iter(out.values())).dtype
        fresh = init_params_numpy(cfg, seed, dtype=dt, modulator=True)
        tree[MODULATOR_KEY] = fresh[MODULATOR_KEY]
    return tree


def _lora_paths(flat_md: Dict[str, object], where: str) -> set:
    """The LoRA leaves of a checkpoint (openpi's ``gemma_*_lora`` variants), each beside its base weight."""
    from policies.pi05.lora import is_lora
    out = {k for k in flat_md if is_lora(k)}
    for k in out:
        base = k.rsplit("/", 1)[0] + "/w" if k.endswith(("/lora_a", "/lora_b")) else k.rsplit("_lora_", 1)[0]
        if base not in flat_md:
            raise CheckpointError(f"{where}: LoRA parameter {k!r} has no base weight {base!r}")
    return out


def save_params(path: str | os.PathLike, params: dict, *, nnx_value: bool = False) -> None:
    """Write ``params`` in openpi's layout (``{"params": tree}``, OCDBT); ``nnx_value`` appends ``/value``."""
    import orbax.checkpoint as ocp

    tree = jax.tree.map(np.asarray, params)
    if nnx_value:
        tree = unflatten({k + "/value": v for k, v in flatten(tree).items()})
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(str(pathlib.Path(path).resolve()), {"params": tree})


# ----------------------------------------------------------------------------- norm stats


class NormStats:
    """openpi quantile normalisation (pi0.5 uses quantiles): y = (x - q01) / (q99 - q01 + 1e-6) * 2 - 1."""

    def __init__(self, stats: Dict[str, Dict[str, np.ndarray]]):
        for key in ("state", "actions"):
            if key not in stats:
                raise ValueError(f"norm stats: missing {key!r} (have {sorted(stats)})")
            for f in ("q01", "q99"):
                if f not in stats[key]:
                    raise ValueError(f"norm stats: {key!r} has no {f!r} (pi0.5 uses quantile normalisation)")
        self.stats = {k: {f: np.asarray(v, np.float32) for f, v in d.items()} for k, d in stats.items()}

    @classmethod
    def load(cls, path: str | os.PathLike) -> "NormStats":
        """``assets/<id>/norm_stats.json`` (or the directory holding it), openpi's format."""
        p = pathlib.Path(path)
        if p.is_dir():
            p = p / "norm_stats.json"
        if not p.exists():
            raise FileNotFoundError(f"norm stats not found: {p}")
        data = json.loads(p.read_text())
        if "norm_stats" not in data:
            raise ValueError(f"{p}: expected a top-level 'norm_stats' object")
        return cls(data["norm_stats"])

    @classmethod
    def identity(cls, dim: int) -> "NormStats":
        """Maps [-1, 1] to itself (up to the 1e-6 guard): for random-weight runs without assets."""
        one = {"q01": -np.ones(dim, np.float32), "q99": np.ones(dim, np.float32)}
        return cls({"state": dict(one), "actions": dict(one)})

    def normalize(self, key: str, x):
        q01, q99 = self.stats[key]["q01"], self.stats[key]["q99"]
        d = x.shape[-1]
        return (x - q01[..., :d]) / (q99[..., :d] - q01[..., :d] + 1e-6) * 2.0 - 1.0

    def unnormalize(self, key: str, x):
        """Dimensions beyond the stats' length pass through, as in openpi."""
        q01, q99 = self.stats[key]["q01"], self.stats[key]["q99"]
        d = q01.shape[-1]
        if d < x.shape[-1]:
            head = (x[..., :d] + 1.0) / 2.0 * (q99 - q01 + 1e-6) + q01
            return jnp.concatenate([head, x[..., d:]], axis=-1) if isinstance(x, jax.Array) else \
                np.concatenate([head, x[..., d:]], axis=-1)
        return (x + 1.0) / 2.0 * (q99[:x.shape[-1]] - q01[:x.shape[-1]] + 1e-6) + q01[:x.shape[-1]]
