"""``python -m ledger_jax.bench policy --config pi05 --batch 1,8,32,128 [--json]``.

Random weights drawn on device in bf16 (3.35B parameters + the modulator), then per batch size:
compile time, latency of one action chunk (the whole jitted policy step: two 256->224 resizes,
two SigLIP passes, the frame-cache write, memory keys/values, the 2B prefix pass filling the KV
cache and 10 Euler steps of the action expert with the modulator) and throughput in chunks/s.
FLOPs are counted analytically (``policies.pi05.flops``) and compared with a bf16 matmul
measured in the same run. Inputs are already on device; host tokenisation is not timed.
``--config small`` runs the same code on CPU as a smoke check.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def _log(msg: str) -> None:  # host
    print(msg, file=sys.stderr, flush=True)


def matmul_peak(jax, jnp, n: int, reps: int = 10) -> float:
    """Measured bf16 matmul rate, TFLOP/s (best of ``reps``)."""
    k1, k2 = jax.random.split(jax.random.key(0, impl="rbg"))
    a = jax.random.normal(k1, (n, n), jnp.bfloat16)
    b = jax.random.normal(k2, (n, n), jnp.bfloat16)
    f = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=jnp.bfloat16))
    f(a, b).block_until_ready()
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        f(a, b).block_until_ready()
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best / 1e12


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.bench policy")
    ap.add_argument("--config", default="pi05")
    ap.add_argument("--batch", default=None, help="batch size or comma list (default 1,8,32,128; small: 1,8)")
    ap.add_argument("--dtype", default="bfloat16")
    ap.add_argument("--steps", type=int, default=10, help="Euler steps per chunk")
    ap.add_argument("--iters", type=int, default=None, help="timed calls per batch size (default by size)")
    ap.add_argument("--prompt-tokens", type=int, default=64, help="valid prompt tokens of max_token_len")
    ap.add_argument("--memory-frames", type=int, default=200, help="frames already in each frame cache")
    ap.add_argument("--no-modulator", action="store_true")
    ap.add_argument("--unroll-expert", action="store_true",
                    help="unroll the action expert's layers inside the denoising loop (longer compile)")
    ap.add_argument("--json", action="store_true", help="print one JSON object last")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from policies.pi05 import CHUNK, ROBOT_DIM, Pi05Policy, get_config
    from policies.pi05.flops import chunk_flops
    from policies.pi05.params import count_params
    from policies.pi05.policy import _jitted_step

    try:
        cfg = get_config(args.config)
    except KeyError as e:
        print(f"error: {e.args[0]}", file=sys.stderr)
        return 2
    batches = [int(b) for b in (args.batch or ("1,8,32,128" if cfg.name == "pi05" else "1,8")).split(",")]
    dev = jax.devices()[0]
    modulator = not args.no_modulator
    _log(f"[policy] device {dev.device_kind} ({dev.platform}); config {cfg.name}; dtype {args.dtype}")

    t = time.perf_counter()
    peak = matmul_peak(jax, jnp, 8192 if dev.platform != "cpu" else 1024)
    _log(f"[policy] bf16 matmul: {peak:.1f} TFLOP/s ({time.perf_counter() - t:.1f} s)")

    t = time.perf_counter()
    init_key = None if dev.platform == "cpu" else jax.random.key(0, impl="rbg")  # CPU: NumPy init, no compile
    policy = Pi05Policy.random(cfg, init_key, dtype=args.dtype,
                               use_modulator=modulator, num_steps=args.steps, buckets=tuple(batches),
                               unroll_expert=args.unroll_expert)
    jax.block_until_ready(policy.params)
    n_params = count_params(policy.params)
    _log(f"[policy] random params: {n_params / 1e9:.3f} B on device ({time.perf_counter() - t:.1f} s)")
    cfg = policy.cfg  # action_horizon = CHUNK
    prefix_len = 2 * cfg.siglip.tokens + cfg.max_token_len
    flops = chunk_flops(cfg, prefix_len=prefix_len, num_steps=args.steps, modulator=modulator)
    step = _jitted_step(cfg, policy.dtype, policy.num_steps, modulator, args.unroll_expert)
    q01, q99 = jnp.full((ROBOT_DIM,), -1.0), jnp.full((ROBOT_DIM,), 1.0)

    results = []
    for B in batches:
        key = jax.random.key(B, impl="rbg")
        k1, k2, k3 = jax.random.split(key, 3)
        front = jax.random.randint(k1, (B, 256, 256, 3), 0, 256, jnp.int32).astype(jnp.uint8)
        wrist = jax.random.randint(k2, (B, 256, 256, 3), 0, 256, jnp.int32).astype(jnp.uint8)
        tokens = jax.random.randint(k3, (B, cfg.max_token_len), 1, cfg.vocab_size, jnp.int32)
        mask = jnp.broadcast_to(jnp.arange(cfg.max_token_len) < args.prompt_tokens, tokens.shape)
        memory = policy.init_memory(B)
        memory = memory._replace(count=jnp.full((B,), min(args.memory_frames, cfg.modulator.capacity - 1), jnp.int32))
        keys = jax.random.split(jax.random.key(1), B)
        call_args = (policy.params, memory, front, wrist, tokens, mask, keys)
        t = time.perf_counter()
        compiled = step.lower(*call_args, q01=q01, q99=q99).compile()
        compile_s = time.perf_counter() - t
        out = compiled(*call_args, q01=q01, q99=q99)
        jax.block_until_ready(out)
        assert out[0].shape == (B, CHUNK, ROBOT_DIM) and bool(jnp.isfinite(out[0]).all()), "non-finite actions"
        iters = args.iters or (20 if B <= 8 else 8 if B <= 32 else 4)
        times = []
        for _ in range(iters):
            t = time.perf_counter()
            jax.block_until_ready(compiled(*call_args, q01=q01, q99=q99))
            times.append(time.perf_counter() - t)
        med = float(np.median(times))
        tflops = B * flops["total"] / med / 1e12
        row = dict(batch=B, compile_s=round(compile_s, 2), latency_ms=round(1e3 * med, 3),
                   latency_ms_p10=round(1e3 * float(np.percentile(times, 10)), 3),
                   latency_ms_p90=round(1e3 * float(np.percentile(times, 90)), 3),
                   chunks_per_s=round(B / med, 3), tflops=round(tflops, 4),
                   fraction_of_bf16_matmul=round(tflops / peak, 4), iters=iters)
        results.append(row)
        _log(f"[policy] B={B:4d}: compile {compile_s:6.1f} s  latency {1e3 * med:9.2f} ms  "
             f"{B / med:8.2f} chunks/s  {tflops:7.1f} TFLOP/s  ({100 * tflops / peak:.1f}% of matmul)")
        del out, compiled, memory, call_args

    report = dict(bench="policy", config=cfg.name, device=dev.device_kind, platform=dev.platform,
                  dtype=args.dtype, num_steps=args.steps, chunk=CHUNK, modulator=modulator,
                  unroll_expert=args.unroll_expert,
                  cameras=2, prefix_len=prefix_len, prompt_tokens=args.prompt_tokens,
                  memory_frames=args.memory_frames, params=n_params,
                  flops_per_chunk=flops, bf16_matmul_tflops=round(peak, 2), results=results)
    if args.json:
        print(json.dumps(report))
    else:
        for r in results:
            print(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
