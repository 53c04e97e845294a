"""Moving a training checkpoint as small files (host code): ``export`` / ``import_checkpoint``.

``python -m ledger_jax.train.export export RUN_OR_STEP DIR [--max-bytes N] [--budget N]
[--optimizer auto|yes|no]`` writes ``DIR/checkpoint.json`` (the step, the configs, the assets, and
every array's path, dtype, shape and place in the stream) and ``DIR/checkpoint.part-000 ...``,
each at most ``--max-bytes`` (16 MiB): the trainable and frozen parameters in bfloat16, and, when
the whole export stays within ``--budget`` bytes (or ``--optimizer yes``), the AdamW state and the
EMA in float32. ``import RUN_DIR DIR`` checks every part's sha256, rejoins them and writes an
orbax checkpoint at ``RUN_DIR/checkpoints/<step>/`` (with ``RUN_DIR/train_config.json`` and the
assets) that ``python -m ledger_jax.train --resume`` continues: parameters become float32 master
weights again (from their bfloat16 values); without an exported optimizer state AdamW starts
fresh (zero moments, its bias correction restarted) and the EMA restarts from the parameters,
while the step, the learning-rate schedule and the data order continue.
"""
from __future__ import annotations

import argparse
import base64
import hashlib
import json
import os
import sys
from typing import Any, Dict

import jax
import ml_dtypes
import numpy as np

MANIFEST = "checkpoint.json"
PART = "checkpoint.part-{:03d}"
MAX_BYTES = 16 * 2 ** 20
BUDGET = 6 * MAX_BYTES


def path_str(path) -> str:
    """A key path as ``a/b/0/mu``: dict keys, attribute names and sequence indices alike, so a
    restored raw tree and a typed one (optax namedtuples) name their leaves the same way."""
    out = []
    for k in path:
        out.append(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))))
    return "/".join(out)


def flat_with_paths(tree) -> Dict[str, Any]:
    return {path_str(p): v for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _read_state(step_dir: str):  # host: the train state as numpy, in its typed structure
    import orbax.checkpoint as ocp

    from ledger_jax.train import config as TC
    from ledger_jax.train import loop as L
    from policies.pi05.config import Pi05Config
    assets = os.path.join(step_dir, "assets")
    tcfg = TC.from_mapping(json.load(open(os.path.join(assets, "train_config.json"))))
    cfg = Pi05Config.from_dict(json.load(open(os.path.join(assets, "model_config.json"))))
    target = L.state_template(tcfg, cfg)
    args = jax.tree.map(lambda _: ocp.ArrayRestoreArgs(restore_type=np.ndarray), target)
    with ocp.PyTreeCheckpointer() as ck:
        state = ck.restore(os.path.join(step_dir, "train_state"), ocp.args.PyTreeRestore(item=target,
                                                                                         restore_args=args))
    return tcfg, cfg, state


def export(src: str, out_dir: str, *, max_bytes: int = MAX_BYTES, budget: int = BUDGET,
           optimizer: str = "auto") -> Dict[str, Any]:  # host
    """Write ``src`` (a run directory: its latest step; or a step directory) as parts; returns the manifest."""
    from policies.pi05_spec import latest_step_dir
    step_dir = latest_step_dir(src) or src
    tcfg, cfg, state = _read_state(step_dir)
    groups = {"params": ml_dtypes.bfloat16, "frozen": ml_dtypes.bfloat16}
    base = sum(int(np.prod(np.shape(v))) * 2 for g in groups for v in jax.tree.leaves(state[g]))
    extra = sum(int(np.asarray(v).nbytes) for g in ("opt_state", "ema") for v in jax.tree.leaves(state[g]))
    with_opt = optimizer == "yes" or (optimizer == "auto" and base + extra <= budget)
    if with_opt:
        groups.update(opt_state=None, ema=None)
    leaves, blobs, offset = [], [], 0
    for g, cast in groups.items():
        for p, v in flat_with_paths(state[g]).items():
            a = np.asarray(v)
            a = a.astype(cast) if cast is not None and a.dtype.kind == "f" else a
            b = a.tobytes()
            leaves.append({"group": g, "path": p, "dtype": a.dtype.name, "shape": list(a.shape), "offset": offset,
                           "nbytes": len(b)})
            blobs.append(b)
            offset += len(b)
    stream = b"".join(blobs)
    os.makedirs(out_dir, exist_ok=True)
    parts = []
    for i in range(max(1, -(-len(stream) // max_bytes))):
        chunk = stream[i * max_bytes:(i + 1) * max_bytes]
        name = PART.format(i)
        with open(os.path.join(out_dir, name), "wb") as f:
            f.write(chunk)
        parts.append({"file": name, "bytes": len(chunk), "sha256": hashlib.sha256(chunk).hexdigest()})
    assets_dir = os.path.join(step_dir, "assets")
    assets = {}
    for root, _, names in os.walk(assets_dir):
        for n in names:
            if n != "commit_success.txt":
                full = os.path.join(root, n)
                assets[os.path.relpath(full, assets_dir)] = base64.b64encode(open(full, "rb").read()).decode()
    manifest = {"step": int(state["step"]), "train_config": tcfg.to_dict(), "model_config": cfg.to_dict(),
                "optimizer": with_opt, "total_bytes": len(stream), "parts": parts, "leaves": leaves,
                "assets": assets}
    with open(os.path.join(out_dir, MANIFEST), "w") as f:
        json.dump(manifest, f)
    return manifest


def read_parts(src: str) -> tuple:  # host
    """(manifest, the rejoined byte stream), every part's size and sha256 checked."""
    path = os.path.join(src, MANIFEST)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{src}: no {MANIFEST} (not an exported checkpoint)")
    manifest = json.load(open(path))
    chunks = []
    for part in manifest["parts"]:
        p = os.path.join(src, part["file"])
        if not os.path.exists(p):
            raise FileNotFoundError(f"{src}: part {part['file']} is missing")
        data = open(p, "rb").read()
        if len(data) != part["bytes"] or hashlib.sha256(data).hexdigest() != part["sha256"]:
            raise ValueError(f"{p}: size or sha256 differs from {MANIFEST} (a damaged copy)")
        chunks.append(data)
    return manifest, b"".join(chunks)


def arrays_of(manifest, stream) -> Dict[str, Dict[str, np.ndarray]]:
    out: Dict[str, Dict[str, np.ndarray]] = {}
    for leaf in manifest["leaves"]:
        raw = stream[leaf["offset"]:leaf["offset"] + leaf["nbytes"]]
        out.setdefault(leaf["group"], {})[leaf["path"]] = np.frombuffer(raw, np.dtype(leaf["dtype"])).reshape(
            leaf["shape"])
    return out


def import_checkpoint(run_dir: str, src: str) -> int:  # host
    """Write the exported checkpoint in ``src`` as ``run_dir/checkpoints/<step>``; returns the step."""
    import jax.numpy as jnp

    from ledger_jax.train import checkpoints as CK
    from ledger_jax.train import config as TC
    from ledger_jax.train import loop as L
    from ledger_jax.train import step as ST
    from policies.pi05.config import Pi05Config
    manifest, stream = read_parts(src)
    arrays = arrays_of(manifest, stream)
    tcfg = TC.from_mapping(manifest["train_config"])
    cfg = Pi05Config.from_dict(manifest["model_config"])
    target = L.state_template(tcfg, cfg)

    def fill(group, dtype):
        got = arrays.get(group, {})
        want = flat_with_paths(target[group])
        missing = sorted(set(want) - set(got))
        if missing:
            raise ValueError(f"{src}: exported {group} lacks {missing[0]!r}")
        leaves = [jnp.asarray(np.asarray(got[p]).astype(dtype or want[p].dtype)) for p in want]
        return jax.tree.unflatten(jax.tree.structure(target[group]), leaves)

    params = fill("params", np.float32)
    frozen = fill("frozen", None)
    state = ST.init_state(tcfg, params, frozen)
    if manifest["optimizer"]:
        state["opt_state"], state["ema"] = fill("opt_state", None), fill("ema", None)
    state["step"] = jnp.asarray(manifest["step"], jnp.int32)
    files = {k: base64.b64decode(v) for k, v in manifest["assets"].items()}
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, L.CONFIG_FILE), "w") as f:
        json.dump(manifest["train_config"], f, indent=2)
    for rel, data in files.items():
        if rel.endswith("norm_stats.json") or rel == "tokenizer.model":
            p = os.path.join(run_dir, "assets", rel)
            os.makedirs(os.path.dirname(p), exist_ok=True)
            with open(p, "wb") as f:
                f.write(data)
    mngr = CK.manager(run_dir, tcfg.keep)
    CK.save(mngr, manifest["step"], state, ST.acting_params(state), files)
    mngr.close()
    return int(manifest["step"])


def main(argv=None) -> int:  # host
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.train.export", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="RUN_OR_STEP -> DIR of parts")
    e.add_argument("src")
    e.add_argument("dst")
    e.add_argument("--max-bytes", type=int, default=MAX_BYTES)
    e.add_argument("--budget", type=int, default=BUDGET, help="the optimizer state goes along when all fits")
    e.add_argument("--optimizer", choices=("auto", "yes", "no"), default="auto")
    i = sub.add_parser("import", help="DIR of parts -> RUN (a resumable training run)")
    i.add_argument("run")
    i.add_argument("src")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "export":
            m = export(args.src, args.dst, max_bytes=args.max_bytes, budget=args.budget, optimizer=args.optimizer)
            print(f"step {m['step']}: {m['total_bytes']} bytes in {len(m['parts'])} parts -> {args.dst} "
                  f"(optimizer state {'included' if m['optimizer'] else 'not included: AdamW resumes fresh'})")
        else:
            step = import_checkpoint(args.run, args.src)
            print(f"imported step {step} -> {args.run}/checkpoints/{step}")
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
