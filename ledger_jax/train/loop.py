"""The training loop (host code around one jitted step): ``train(tcfg, out, ...)``.

Set-up: the output folder (a new one, or ``resume`` of the run it holds: a folder of another run is
refused without ``resume``), the dataset and its checks, the norm stats (computed once, saved in
``RUN/assets`` and in every checkpoint), the tokenizer, the weights (``init`` from an openpi
checkpoint, else random; LoRA adapters added), the mesh and the sharded train state (restored from
the latest checkpoint on resume, after a tree check).

Loop: the batches come from a background thread (``Prefetcher``); the step is dispatched
asynchronously and its metrics are read at log steps, where every step since the last read is
checked for a non-finite loss. A checkpoint is written only after that check, so a NaN never
reaches one: training stops, the batch is written to ``RUN/nan_batch_<step>.json`` and the last
good checkpoint stays. SIGINT / SIGTERM stop at the next step boundary with a checkpoint.
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import functools
import json
import os
import signal
import threading
import time
from typing import Any, Callable, Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ledger_jax.train import checkpoints as CK
from ledger_jax.train import config as TC
from ledger_jax.train import data as D
from ledger_jax.train import evaluation as EV
from ledger_jax.train import images as IM
from ledger_jax.train import metrics as MET
from ledger_jax.train import sharding as SH
from ledger_jax.train import step as ST
from ledger_jax.train import tokenizer as TOK
from policies.pi05 import NormStats, PromptTokenizer, load_params
from policies.pi05 import lora as LO
from policies.pi05.checkpoint import CheckpointError
from policies.pi05.config import Pi05Config
from policies.pi05.flops import train_step_flops
from policies.pi05.params import flatten, init_params, init_params_numpy, unflatten

CONFIG_FILE = "train_config.json"


class TrainError(RuntimeError):
    """Training cannot start or go on (bad output folder, NaN loss, ...); the message says why."""


class NanLoss(TrainError):
    pass


@dataclasses.dataclass
class RunResult:
    status: str                      # "done" | "interrupted" | "nan"
    step: int                        # optimizer steps done
    checkpoint: Optional[str]        # the latest checkpoint directory
    out: str
    message: str = ""


# ----------------------------------------------------------------------------- set-up (host)


def prepare_out(out: str, tcfg: TC.TrainConfig, resume: bool, overrides: Dict[str, Any]) -> TC.TrainConfig:
    """The run's config: ``tcfg`` for a new run (its ``decay_steps`` fixed now), the saved one with
    ``overrides`` applied for ``resume``."""
    path = os.path.join(out, CONFIG_FILE)
    if resume:
        if not os.path.exists(path):
            raise TrainError(f"--resume: {out} holds no training run (no {CONFIG_FILE})")
        check_resume_config(out, tcfg, overrides)
        allowed = {k: v for k, v in overrides.items() if k in TC.RESUMABLE}
        return TC.load(path).replace(**allowed)
    if os.path.exists(path):
        raise TrainError(f"--out {out} is the output folder of another run ({CONFIG_FILE} exists); pass --resume "
                         "to continue it, or choose another --out")
    if os.path.isdir(out) and os.listdir(out):
        raise TrainError(f"--out {out} is not empty and holds no training run; choose another --out")
    if tcfg.decay_steps == 0:
        tcfg = tcfg.replace(decay_steps=tcfg.steps)
    return tcfg


def tokenizer_path(tcfg: TC.TrainConfig, run_assets: str, resume: bool) -> str:
    """The run's own copy on resume, else ``--tokenizer``, else the engine's shipped tokenizer."""
    return os.path.join(run_assets, "tokenizer.model") if resume else (tcfg.tokenizer or TOK.SHIPPED_MODEL)


def tokenizer_for(tcfg: TC.TrainConfig, cfg: Pi05Config, run_assets: str, resume: bool) -> PromptTokenizer:
    path = tokenizer_path(tcfg, run_assets, resume)
    if tcfg.init and not tcfg.tokenizer and not resume:
        raise TrainError("--init: an openpi checkpoint was trained with PaliGemma's tokenizer; pass --tokenizer "
                         "PATH/paligemma_tokenizer.model")
    tok = PromptTokenizer(path, cfg.max_token_len)
    if tok.vocab_size > cfg.vocab_size:
        raise TrainError(f"tokenizer {path}: {tok.vocab_size} pieces > model {cfg.name!r} vocab_size {cfg.vocab_size}")
    return tok


def initial_params(tcfg: TC.TrainConfig, cfg: Pi05Config):
    """(trainable, frozen) nested dicts: ``init`` or random weights, the modulator (film zero), LoRA."""
    if tcfg.init:
        params = load_params(tcfg.init, cfg, dtype=jnp.float32, modulator=True, seed=tcfg.seed)
    elif jax.default_backend() == "cpu":
        params = init_params_numpy(cfg, tcfg.seed, modulator=True)
    else:
        init = functools.partial(init_params, cfg, dtype=jnp.float32, modulator=True)
        params = jax.jit(init)(jax.random.key(tcfg.seed, impl="rbg"))
    flat = flatten(params)
    if tcfg.lora:
        flat.update({k: jnp.asarray(v) for k, v in LO.init_lora(cfg, tcfg.seed).items()})
        trainable = {k: v for k, v in flat.items() if not LO.is_frozen(k)}
        frozen = {k: jnp.asarray(v, jnp.bfloat16) for k, v in flat.items() if LO.is_frozen(k)}
        return unflatten(trainable), unflatten(frozen)
    return unflatten(flat), {}


# ----------------------------------------------------------------------------- compiled units


def step_key(tcfg: TC.TrainConfig) -> TC.TrainConfig:
    """``tcfg`` with the fields that do not enter the step reset: the key of its compiled program."""
    base = TC.TRAIN_CONFIGS["tiny"]
    return dataclasses.replace(tcfg, **{f: getattr(base, f) for f in (
        "log_every", "save_every", "keep", "eval_every", "eval_tasks", "eval_episodes", "eval_batch", "init",
        "tokenizer", "asset_id", "progress", "prefetch", "images", "dropout", "name")})


@functools.lru_cache(maxsize=8)
def compiled(tcfg: TC.TrainConfig, cfg: Pi05Config, render: Optional[Callable], mesh, fsdp_min_bytes: int,
             batch_structure):
    """(abstract state, its shardings, jitted init, jitted step) for one config, image path and mesh,
    cached per process (a resumed run in the same process reuses the compiled step)."""
    rep, bsh = SH.replicated(mesh), SH.batch_sharding(mesh)

    def init(params, frozen):
        return ST.init_state(tcfg, params, frozen)

    abstract = state_template(tcfg, cfg)
    state_sh = SH.state_shardings(abstract, mesh, tcfg.fsdp, fsdp_min_bytes)
    metrics_sh = {"loss": rep, "grad_norm": rep, "lr": rep, "per_sample_loss": bsh}
    batch_sh = jax.tree.map(lambda _: bsh, batch_structure)
    from ledger_jax.harness.device import jit_options  # CPU: cheaper XLA code generation (compile time dominates)
    j_init = jax.jit(init, out_shardings=state_sh)
    j_step = jax.jit(ST.make_step(tcfg, cfg, render), in_shardings=(state_sh, batch_sh, rep),
                     out_shardings=(state_sh, metrics_sh), donate_argnums=(0,), **jit_options())
    return abstract, state_sh, j_init, j_step


def image_path(tcfg: TC.TrainConfig, source) -> str:
    """host | device | device-apart: where the step's frames come from. ``auto`` renders on the device
    when the dataset can (states), apart from the step when it holds several tasks (their renderers
    then compile at once instead of inside the one training program)."""
    if source is None:
        return "host"
    if tcfg.images == "auto":
        return "device-apart" if len(getattr(source, "tasks", ())) > 1 else "device"
    return tcfg.images


def _with_shardings(abstract, shardings):
    """Shape/dtype leaves of ``abstract`` carrying ``shardings``: a state to lower the step for."""
    return jax.tree.map(lambda a, sh: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh), abstract, shardings)


def _structure(batch: ST.Batch):
    """The batch's pytree with every leaf 0: which image path (hashable, a ``compiled`` key)."""
    return jax.tree.map(lambda _: 0, batch)


# ----------------------------------------------------------------------------- the loop


class _Stop:
    """SIGINT / SIGTERM set a flag the loop reads at each step boundary (main thread only); a second
    SIGINT interrupts at once."""

    def __init__(self):
        self.requested = None
        self._old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: stop now, without waiting for the step
        self.requested = signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


@dataclasses.dataclass
class Setup:
    """Everything the loop needs that does not change while it runs (host)."""
    tcfg: TC.TrainConfig
    cfg: Pi05Config
    out: str
    feeder: D.Feeder
    source: Any                      # DeviceFrames or None (host images)
    files: Dict[str, bytes]          # the checkpoint's assets
    mesh: Any
    flops_per_sample: int
    main: bool


def prepare(tcfg: TC.TrainConfig, out: str, *, data: Optional[str], dataset, resume: bool,
            overrides: Dict[str, Any]) -> Setup:
    """The run's folder, dataset (checked), norm stats, tokenizer and assets; nothing compiled yet."""
    tcfg = prepare_out(out, tcfg, resume, overrides)
    cfg = tcfg.model_config()
    main = jax.process_index() == 0
    run_assets = os.path.join(out, "assets")
    ds = dataset if dataset is not None else D.open_dataset(data)
    source = ds.device_source() if tcfg.images != "host" else None
    if tcfg.images.startswith("device") and source is None:
        raise TrainError(f"field 'images': {tcfg.images!r} needs a dataset with device_source() (the states format)")
    D.check_dataset(ds, tcfg, cfg, host_images=source is None)
    norm_path = os.path.join(run_assets, tcfg.asset_id, "norm_stats.json")
    norm_stats = json.load(open(norm_path))["norm_stats"] if resume else D.norm_stats_of(ds)
    tok = tokenizer_for(tcfg, cfg, run_assets, resume)
    tok_path = tokenizer_path(tcfg, run_assets, resume)
    if main and not resume:
        os.makedirs(os.path.dirname(norm_path), exist_ok=True)
        with open(norm_path, "w") as f:
            json.dump({"norm_stats": norm_stats}, f, indent=2)
        with open(os.path.join(run_assets, "tokenizer.model"), "wb") as f:
            f.write(open(tok_path, "rb").read())
        with open(os.path.join(out, CONFIG_FILE), "w") as f:
            json.dump(tcfg.to_dict(), f, indent=2)
    feeder = D.Feeder(ds, tcfg, cfg, tok, NormStats(norm_stats), device_images=source is not None,
                      rows=SH.local_rows(tcfg.batch))
    flops = train_step_flops(cfg, text_len=cfg.max_token_len, memory_grad=tcfg.memory_grad, lora=tcfg.lora,
                             size_in=int(getattr(ds, "res", 256)))["total"]
    return Setup(tcfg, cfg, out, feeder, source,
                 CK.assets(norm_stats, tcfg.asset_id, tok_path, cfg.to_dict(), tcfg.to_dict()),
                 SH.make_mesh(), flops, main)


def train(tcfg: TC.TrainConfig, out: str, *, data: Optional[str] = None, dataset=None, resume: bool = False,
          overrides: Optional[Dict[str, Any]] = None, eval_runner: Callable = EV.run_sweep,
          on_step: Optional[Callable[[int], None]] = None, fsdp_min_bytes: int = SH.FSDP_MIN_BYTES) -> RunResult:
    """Train ``tcfg`` into ``out`` (see the module docstring). ``dataset`` (an object with the
    ``ledger_jax.data`` interface) or ``data`` (its path) gives the samples; ``on_step(step)`` is
    called after each dispatched step (tests use it to raise a signal)."""
    su = prepare(tcfg, out, data=data, dataset=dataset, resume=resume, overrides=overrides or {})
    tcfg = su.tcfg
    mngr = CK.manager(out, tcfg.keep)
    restored = mngr.latest_step() if resume else None
    start = restored or 0
    if start >= tcfg.steps:
        mngr.close()
        return RunResult("done", start, _step_dir(out, start), out, f"already at step {start} >= steps {tcfg.steps}")
    pre = D.Prefetcher(su.feeder.batch, start, tcfg.steps, tcfg.prefetch)
    log = bar = None
    status, message, step, last_ckpt = "done", "", start, (_step_dir(out, start) if restored else None)
    try:
        first = pre.get(start)
        tables = jax.device_put(su.source.tables, SH.replicated(su.mesh)) if su.source else None
        apart = image_path(tcfg, su.source) == "device-apart"
        images = IM.ApartImages(su.source, tcfg.batch, su.mesh) if apart else None
        in_step = su.source.render if su.source is not None and not apart else None
        if apart:
            first_global = SH.global_batch(first[0], su.mesh, tcfg.batch)
            image_batch = images.image_batch(first_global, tables)
            abstract, state_sh, j_init, j_step = compiled(step_key(tcfg), su.cfg, None, su.mesh, fsdp_min_bytes,
                                                          _structure(image_batch))
            # the renderers compile in threads while this thread compiles the step (XLA releases the GIL)
            with cf.ThreadPoolExecutor(max_workers=1) as pool:
                rendering = pool.submit(images.compile, tables, first_global)
                run_step = j_step.lower(_with_shardings(abstract, state_sh), image_batch, None).compile()
                rendering.result()
            step_fn = lambda state, b: run_step(state, images(SH.global_batch(b, su.mesh, tcfg.batch), tables), None)
        else:
            abstract, state_sh, j_init, j_step = compiled(step_key(tcfg), su.cfg, in_step, su.mesh, fsdp_min_bytes,
                                                          _structure(first[0]))
            step_fn = lambda state, b: j_step(state, SH.global_batch(b, su.mesh, tcfg.batch), tables)
        if restored:
            state = CK.restore(mngr, start, CK.abstract_of(abstract, state_sh))
        else:
            state = j_init(*initial_params(tcfg, su.cfg))
        peak = MET.matmul_rate()
        if su.main:
            log, bar = MET.MetricsLog(os.path.join(out, "metrics.jsonl"), start), _progress(tcfg, start)
        pending: List[tuple] = []
        t0 = time.perf_counter()
        win = {"t": t0, "wait": 0.0, "skip": 1}
        with _Stop() as stop:
            for s in range(start, tcfg.steps):
                b, info = first if s == start else pre.get(s)
                state, m = step_fn(state, b)
                step = s + 1
                pending.append((step, m, info))
                if s == start:  # the first step compiles: rates are measured from its end
                    jax.block_until_ready(m["loss"])
                    win.update(t=time.perf_counter(), wait=pre.wait_s)
                if on_step is not None:
                    on_step(step)
                stopping = bool(stop.requested)   # read once: a signal arriving later stops after the next step's save
                is_eval = bool(tcfg.eval_every) and step % tcfg.eval_every == 0
                is_save = step % tcfg.save_every == 0 or is_eval or step == tcfg.steps or stopping
                if step % tcfg.log_every == 0 or is_save:
                    rec = _drain(pending, out, last_ckpt, tcfg, win, pre, su.flops_per_sample, peak, su.mesh, t0)
                    if is_save:
                        CK.save(mngr, step, state, ST.acting_params(state), su.files)
                        last_ckpt = _step_dir(out, step)
                    if is_eval and su.main:
                        rec.update(EV.evaluate(tcfg, out, step, last_ckpt, eval_runner))
                    if is_save:   # saving and evaluating are not training time
                        win.update(t=time.perf_counter(), wait=pre.wait_s)
                    if log is not None:
                        log.write(rec)
                        _bar(bar, rec, step)
                if stopping:
                    status, message = "interrupted", f"{stop.requested}: stopped at step {step}, checkpoint saved"
                    break
    except NanLoss as e:
        status, message, step = "nan", str(e), mngr.latest_step() or 0
    finally:
        pre.close()
        if bar is not None:
            bar.close()
        if log is not None:
            log.close()
            MET.plot(os.path.join(out, "metrics.jsonl"), os.path.join(out, "loss.png"))
        mngr.close()
    return RunResult(status, step, last_ckpt, out, message)


def state_template(tcfg: TC.TrainConfig, cfg: Pi05Config):
    """The train state's structure, shapes and dtypes (``jax.ShapeDtypeStruct`` leaves; nothing drawn)."""
    return jax.eval_shape(functools.partial(ST.init_state, tcfg), *_abstract_params(tcfg, cfg))


def _abstract_params(tcfg: TC.TrainConfig, cfg: Pi05Config):
    """Shapes of (trainable, frozen) without drawing weights: the restore target of a resume."""
    def make():
        params = init_params(cfg, jax.random.key(0), modulator=True)
        flat = flatten(params)
        if tcfg.lora:
            flat.update({k: jnp.zeros(s, jnp.float32) for k, (s, _, _) in LO.lora_specs(cfg).items()})
            return (unflatten({k: v for k, v in flat.items() if not LO.is_frozen(k)}),
                    unflatten({k: v.astype(jnp.bfloat16) for k, v in flat.items() if LO.is_frozen(k)}))
        return unflatten(flat), {}
    return jax.eval_shape(make)


def _step_dir(out: str, step: int) -> str:
    return os.path.join(os.path.abspath(out), "checkpoints", str(step))


def _drain(pending, out, last_ckpt, tcfg, win, pre, per_sample_flops, peak, mesh, t0) -> Dict[str, Any]:
    """Read every pending step's metrics, stop on a non-finite loss, return the log record."""
    host = [(s, jax.device_get(m), info) for s, m, info in pending]
    pending.clear()
    for s, m, info in host:
        if not np.isfinite(m["loss"]) or not np.isfinite(m["grad_norm"]):
            _nan_report(out, s, m, info, last_ckpt)
    s, m, _ = host[-1]
    now = time.perf_counter()
    n = len(host) - win.pop("skip", 0)   # the first window: the compiling step is not in the rate
    wait = pre.wait_s - win["wait"]
    rate = tcfg.batch * n / (now - win["t"]) if n > 0 and now > win["t"] else None
    win.update(t=now, wait=pre.wait_s)
    mfu = rate * per_sample_flops / (peak["tflops"] * 1e12 * mesh.size) if rate else None
    return {"step": int(s), "loss": float(m["loss"]), "grad_norm": float(m["grad_norm"]), "lr": float(m["lr"]),
            "samples_per_s": rate, "mfu": mfu, "data_wait_s": wait / max(n, 1), "wall_s": now - t0}


def _nan_report(out, step, m, info, last_ckpt):
    path = os.path.join(out, f"nan_batch_{step}.json")
    samples = np.asarray(info["samples"]).tolist()
    per = np.asarray(m["per_sample_loss"]).tolist()
    bad = [samples[i] for i, v in enumerate(per) if not np.isfinite(v)]
    if jax.process_index() == 0:
        with open(path, "w") as f:
            json.dump({"step": step, "loss": float(m["loss"]), "grad_norm": float(m["grad_norm"]),
                       "samples": samples, "per_sample_loss": per, "tasks": info["tasks"],
                       "subgoal_dropped": np.asarray(info["dropped"]).tolist()}, f)
    raise NanLoss(f"loss is {float(m['loss'])} at step {step} (its batch: {len(samples)} (episode, frame) samples, "
                  f"non-finite per-sample loss at {bad[:8]}; all in {path}); training stopped, last good checkpoint: "
                  f"{last_ckpt or 'none'}")


def _progress(tcfg, start):
    if not tcfg.progress:
        return None
    from tqdm import tqdm
    return tqdm(total=tcfg.steps, initial=start, desc=f"train {tcfg.name}", unit="step", dynamic_ncols=True)


def _bar(bar, rec, step):
    if bar is None:
        return
    bar.update(step - bar.n)
    post = {"loss": f"{rec['loss']:.4f}", "lr": f"{rec['lr']:.2e}"}
    if rec.get("samples_per_s"):
        post["samples/s"] = f"{rec['samples_per_s']:.0f}"
    bar.set_postfix(post, refresh=False)


def check_resume_config(out: str, tcfg: TC.TrainConfig, overrides: Dict[str, Any]) -> None:
    """A resume with another config: the checkpoint's tree against the new config's (CheckpointError
    naming the first differing path), else the conflicting fields."""
    saved = TC.load(os.path.join(out, CONFIG_FILE))
    if saved.model != tcfg.model or saved.lora != tcfg.lora:
        mngr = CK.manager(out, saved.keep)
        step = mngr.latest_step()
        if step is not None:
            params, frozen = _abstract_params(tcfg, tcfg.model_config())
            CK.check_state_tree(mngr, step, {"params": params, "frozen": frozen})
        mngr.close()
    conflicts = TC.resume_conflicts(saved, dataclasses.replace(saved, **{
        k: v for k, v in overrides.items() if k not in TC.RESUMABLE}))
    if conflicts:
        k, (a, b) = next(iter(sorted(conflicts.items())))
        raise TrainError(f"--resume: field {k!r} is {a!r} in the run's {CONFIG_FILE}, the command line gives {b!r} "
                         f"(a resumed run may change only {', '.join(TC.RESUMABLE)})")


__all__ = ["CheckpointError", "NanLoss", "RunResult", "TrainError", "check_resume_config", "train"]
