"""``python -m ledger_jax.bench train --config tiny|small|pi05 --batch B [--json]``.

The training step of ``ledger_jax.train`` (flow-matching loss with the modulator's 32 memory
frames, backward, AdamW, EMA) on random weights and a random device-resident batch: uint8 front,
wrist and 32 memory frames per sample (256x256), prompt tokens and action chunks; the data
pipeline is not timed (``metrics.jsonl``'s ``data_wait_s`` measures it in a real run). Reports
compile time, step time, samples/s and model FLOP utilisation: the step's model FLOPs
(``policies.pi05.flops.train_step_flops``: 3x forward for the parts that get gradients, 1x for the
frames' resize and the memory frames' SigLIP pass, 2x for LoRA-frozen Gemma weights; recomputation
not counted) over the step time, against the matmul rate measured in the same process (an 8192^3
bf16 product on a GPU, 1024^3 float32 on a CPU) times the device count.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def _log(msg: str) -> None:  # host
    print(msg, file=sys.stderr, flush=True)


def synthetic_batch(cfg, B: int, res: int, key):
    """A random device batch of the training step's shapes (host images path)."""
    import jax
    import jax.numpy as jnp

    from ledger_jax.train.step import Batch
    ks = jax.random.split(key, 5)
    n, T = cfg.modulator.num_frames, cfg.max_token_len

    def u8(k, shape):
        return jax.random.bits(k, shape, jnp.uint8)

    return Batch(tokens=jax.random.randint(ks[0], (B, T), 1, cfg.vocab_size, jnp.int32),
                 token_mask=jnp.broadcast_to(jnp.arange(T) < int(0.75 * T), (B, T)),
                 actions=jax.random.uniform(ks[1], (B, cfg.action_horizon, cfg.action_dim), jnp.float32, -1, 1),
                 action_pad=jnp.zeros((B, cfg.action_horizon), bool),
                 front=u8(ks[2], (B, res, res, 3)), wrist=u8(ks[3], (B, res, res, 3)),
                 memory=u8(ks[4], (B, n, res, res, 3)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.bench train")
    ap.add_argument("--config", default="tiny", help="training config: tiny | small | pi05")
    ap.add_argument("--batch", type=int, default=None, help="global batch (default: the config's)")
    ap.add_argument("--steps", type=int, default=None, help="timed steps (default by config)")
    ap.add_argument("--res", type=int, default=256, help="side of the frames fed to the step")
    ap.add_argument("--dtype", default=None, help="compute dtype (default: the config's)")
    ap.add_argument("--lora", action=argparse.BooleanOptionalAction, default=None)
    ap.add_argument("--remat", action=argparse.BooleanOptionalAction, default=None)
    ap.add_argument("--fsdp", action=argparse.BooleanOptionalAction, default=None)
    ap.add_argument("--ema", action=argparse.BooleanOptionalAction, default=True, help="keep the EMA (--no-ema)")
    ap.add_argument("--memory-grad", action=argparse.BooleanOptionalAction, default=None)
    ap.add_argument("--json", action="store_true", help="print one JSON object last")
    args = ap.parse_args(argv)

    import jax

    from ledger_jax.train import config as TC
    from ledger_jax.train import loop as L
    from ledger_jax.train import metrics as MET
    from ledger_jax.train import sharding as SH
    from policies.pi05.flops import train_step_flops
    from policies.pi05.params import count_params

    try:
        tcfg = TC.get(args.config)
        ov = {k: v for k, v in dict(batch=args.batch, dtype=args.dtype, lora=args.lora, remat=args.remat,
                                    fsdp=args.fsdp, memory_grad=args.memory_grad).items() if v is not None}
        if not args.ema:
            ov["ema_decay"] = 0.0
        tcfg = tcfg.replace(**ov)
        if not tcfg.decay_steps:
            tcfg = tcfg.replace(decay_steps=tcfg.steps)
    except TC.TrainConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cfg = tcfg.model_config()
    dev = jax.devices()[0]
    mesh = SH.make_mesh()
    steps = args.steps or {"tiny": 5, "small": 20, "pi05": 5}.get(tcfg.name, 5)
    _log(f"[train] {len(jax.devices())} x {dev.device_kind} ({dev.platform}); config {tcfg.name} (model {cfg.name}); "
         f"batch {tcfg.batch}; dtype {tcfg.dtype}; lora {tcfg.lora}; remat {tcfg.remat}; ema {tcfg.ema_decay > 0}; "
         f"fsdp {tcfg.fsdp}")
    t = time.perf_counter()
    peak = MET.matmul_rate()
    _log(f"[train] matmul {peak['n']}^3 {peak['dtype']}: {peak['tflops']:.1f} TFLOP/s "
         f"({time.perf_counter() - t:.1f} s)")

    batch = SH.global_batch(jax.device_get(synthetic_batch(cfg, tcfg.batch, args.res, jax.random.key(1))), mesh,
                            tcfg.batch)
    structure = jax.tree.map(lambda _: 0, batch)
    abstract, state_sh, j_init, j_step = L.compiled(L.step_key(tcfg), cfg, None, mesh, SH.FSDP_MIN_BYTES, structure)
    t = time.perf_counter()
    state = j_init(*L.initial_params(tcfg, cfg))
    jax.block_until_ready(state)
    n_params = count_params(state["params"]) + count_params(state["frozen"])
    n_train = count_params(state["params"])
    _log(f"[train] {n_params / 1e6:.1f} M parameters ({n_train / 1e6:.1f} M trained) on device "
         f"({time.perf_counter() - t:.1f} s)")
    t = time.perf_counter()
    compiled = j_step.lower(state, batch, None).compile()
    compile_s = time.perf_counter() - t
    _log(f"[train] compile {compile_s:.1f} s")
    state, m = compiled(state, batch, None)       # warm-up
    loss0 = float(m["loss"])
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        state, m = compiled(state, batch, None)
        jax.block_until_ready(m["loss"])
        times.append(time.perf_counter() - t)
    step_s = float(np.median(times))
    fl = train_step_flops(cfg, text_len=cfg.max_token_len, memory_grad=tcfg.memory_grad, lora=tcfg.lora,
                          size_in=args.res)
    achieved = tcfg.batch * fl["total"] / step_s / 1e12
    mfu = achieved / (peak["tflops"] * mesh.size)
    mem = {}
    try:
        stats = dev.memory_stats() or {}
        if "peak_bytes_in_use" in stats:
            mem["peak_memory_gb"] = round(stats["peak_bytes_in_use"] / 2 ** 30, 2)
    except Exception:  # noqa: BLE001 - not every backend reports memory
        pass
    report = dict(bench="train", config=tcfg.name, model=cfg.name, device=dev.device_kind, platform=dev.platform,
                  devices=mesh.size, batch=tcfg.batch, dtype=tcfg.dtype, lora=tcfg.lora, remat=tcfg.remat,
                  ema=tcfg.ema_decay > 0, fsdp=tcfg.fsdp, memory_grad=tcfg.memory_grad, res=args.res,
                  params=n_params, params_trained=n_train, compile_s=round(compile_s, 2),
                  step_ms=round(1e3 * step_s, 3), step_ms_min=round(1e3 * min(times), 3),
                  samples_per_s=round(tcfg.batch / step_s, 2), model_tflop_per_sample=round(fl["total"] / 1e12, 6),
                  achieved_tflops=round(achieved, 3), matmul_peak_tflops=round(peak["tflops"], 2),
                  matmul_peak=f"{peak['n']}^3 {peak['dtype']}", mfu=round(mfu, 4), loss_first=loss0,
                  loss_last=float(m["loss"]), steps_timed=steps, flops_by_part={k: int(v) for k, v in fl.items()},
                  **mem)
    _log(f"[train] {tcfg.name}: {1e3 * step_s:.1f} ms/step, {tcfg.batch / step_s:.1f} samples/s, "
         f"{achieved:.1f} TFLOP/s = {100 * mfu:.1f}% of the measured matmul rate")
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report.items():
            print(f"{k}: {v}")
    if not np.isfinite(report["loss_last"]):
        _log("[train] error: non-finite loss")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
