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
import os
import sys
import time

import numpy as np


def _log(msg: str) -> None:  # host
    print(msg, file=sys.stderr, flush=True)


def matmul_peak(jax, jnp, n: int, reps: int = 10, dtype=None) -> float:
    """Measured matmul rate of an n x n x n product in ``dtype`` (default bf16), TFLOP/s (best of ``reps``)."""
    dtype = jnp.bfloat16 if dtype is None else dtype
    k1, k2 = jax.random.split(jax.random.key(0, impl="rbg"))
    a = jax.random.normal(k1, (n, n), dtype)
    b = jax.random.normal(k2, (n, n), dtype)
    f = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=dtype))
    f(a, b).block_until_ready()
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        f(a, b).block_until_ready()
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best / 1e12


# step knobs a variant name may join with '+'
KNOBS = {"unroll": "unroll_expert", "fused": "fused", "steps": "unroll_steps", "cudnn": "attn_impl",
         "split": "presplit", "sattn": "split_attn"}


def parse_variants(spec: str) -> list:
    """'base;unroll;fused+unroll+steps' -> [{name, unroll_expert, fused, unroll_steps, attn_impl}]."""
    out = []
    for name in (v.strip() for v in spec.split(";")):
        if not name:
            continue
        v = dict(name=name, unroll_expert=False, fused=False, unroll_steps=False, attn_impl="xla",
                 presplit=False, split_attn=False)
        for knob in ([] if name == "base" else name.split("+")):
            if knob not in KNOBS:
                raise ValueError(f"--variants: unknown knob {knob!r} in {name!r}; valid: base, {', '.join(KNOBS)}")
            v[KNOBS[knob]] = "cudnn" if knob == "cudnn" else True
        for knob in ("steps", "split", "sattn"):
            if v[KNOBS[knob]] and not v["fused"]:
                raise ValueError(f"--variants: {name!r}: '{knob}' needs 'fused'")
        out.append(v)
    if not out:
        raise ValueError("--variants: no variant given")
    return out


def _time(call, iters):  # host: wall times of ``iters`` calls of an already compiled ``call()``
    import jax
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - t)
    return times


def breakdown(policy, cfg, dt, variant, call_args, iters) -> dict:
    """Latency of the step's parts alone, each its own jit on the same inputs (ms, median)."""
    import jax
    import jax.numpy as jnp

    from policies.pi05 import model as M
    from policies.pi05 import modulator as MOD
    from policies.pi05.params import MODULATOR_KEY
    from policies.pi05.policy import _encode

    params, memory, front, wrist, tokens, mask, keys = call_args
    B = front.shape[0]
    attn = variant["attn_impl"]
    unroll = True if variant["unroll_expert"] else 1
    enc = jax.jit(lambda p, f, w: jnp.split(_encode(p, jnp.concatenate([f, w], 0), cfg, dt), 2, 0))
    img = enc(params, front, wrist)

    def mem_fn(p, memory, tok0):
        mp = p[MODULATOR_KEY]
        memory = MOD.push(memory, MOD.frame_features(mp, tok0, cfg, dt), jnp.ones(B, bool))
        return MOD.layer_inputs(mp, MOD.memory_tokens(mp, memory, cfg, dt), dt)
    mem_j = jax.jit(mem_fn)
    mod = mem_j(params, memory, img[0]) if policy.use_modulator else None
    obs = M.Observation((None, None), (jnp.ones(B, bool), jnp.ones(B, bool)), tokens, mask)
    pre = jax.jit(lambda p, im, o: M.fill_kv_cache(p, o, cfg, dt, im, attn_impl=attn)[1:])
    kv, pm = pre(params, img, obs)
    noise = jax.vmap(lambda k: jax.random.normal(k, (cfg.action_horizon, cfg.action_dim)))(keys)
    if variant["fused"]:
        den = jax.jit(lambda p, kv, pm, n, m: M.denoise_fused(p, kv, pm, n, cfg, dt, policy.num_steps, m, unroll=unroll,
                                                              unroll_steps=variant["unroll_steps"], attn_impl=attn,
                                                              presplit=variant["presplit"],
                                                              split_attn=variant["split_attn"]))
    else:
        den = jax.jit(lambda p, kv, pm, n, m: M.denoise(p, kv, pm, n, cfg, dt, policy.num_steps, m, unroll=unroll))
    parts = {"siglip_2cams": (enc, (params, front, wrist)), "prefix": (pre, (params, img, obs)),
             "denoise": (den, (params, kv, pm, noise, mod))}
    if policy.use_modulator:
        parts["memory"] = (mem_j, (params, memory, img[0]))
    out = {}
    for name, (fn, a) in parts.items():
        jax.block_until_ready(fn(*a))                      # compile
        out[name + "_ms"] = round(1e3 * float(np.median(_time(lambda: fn(*a), iters))), 3)
    return out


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
    ap.add_argument("--variants", default=None,
                    help="';'-separated step variants timed in one process, each '+'-joined knobs of "
                         f"{sorted(KNOBS)} or 'base' (e.g. 'base;unroll;fused+unroll+steps'); "
                         "default: the knobs given by the other flags")
    ap.add_argument("--fused-denoise", action="store_true", help="model.denoise_fused (fewer kernels per layer)")
    ap.add_argument("--unroll-steps", action="store_true", help="unroll the Euler steps (with --fused-denoise)")
    ap.add_argument("--attention", default="xla", choices=("xla", "cudnn"), help="attention kernel")
    ap.add_argument("--breakdown", action="store_true",
                    help="also time the step's parts alone (SigLIP, modulator memory, prefix, denoising), "
                         "for the first variant")
    ap.add_argument("--profile", default=None, metavar="DIR",
                    help="trace 5 calls of the first variant with jax.profiler into DIR and summarise the "
                         "device kernels (count, busy time, top kernels)")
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
    if args.variants:
        try:
            variants = parse_variants(args.variants)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    else:
        knobs = [k for k, on in (("unroll", args.unroll_expert), ("fused", args.fused_denoise),
                                 ("steps", args.unroll_steps), ("cudnn", args.attention == "cudnn")) if on]
        variants = parse_variants("+".join(knobs) or "base")
    q01, q99 = jnp.full((ROBOT_DIM,), -1.0), jnp.full((ROBOT_DIM,), 1.0)
    dt = jnp.dtype(args.dtype)
    profile = None

    results = []
    for B, variant in ((b, v) for b in batches for v in variants):
        step = _jitted_step(cfg, policy.dtype, policy.num_steps, modulator, variant["unroll_expert"],
                            variant["fused"], variant["unroll_steps"], variant["attn_impl"],
                            variant["presplit"], variant["split_attn"])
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
        try:
            compiled = step.lower(*call_args, q01=q01, q99=q99).compile()
        except Exception as e:  # noqa: BLE001 - a variant this card/runtime cannot build (e.g. cudnn)
            _log(f"[policy] B={B} {variant['name']}: does not compile: {type(e).__name__}: {str(e)[:300]}")
            results.append(dict(batch=B, variant=variant["name"], error=f"{type(e).__name__}: {str(e)[:300]}"))
            continue
        compile_s = time.perf_counter() - t
        out = compiled(*call_args, q01=q01, q99=q99)
        jax.block_until_ready(out)
        assert out[0].shape == (B, CHUNK, ROBOT_DIM) and bool(jnp.isfinite(out[0]).all()), "non-finite actions"
        iters = args.iters or (20 if B <= 8 else 8 if B <= 32 else 4)
        times = _time(lambda: compiled(*call_args, q01=q01, q99=q99), iters)
        med = float(np.median(times))
        tflops = B * flops["total"] / med / 1e12
        row = dict(batch=B, variant=variant["name"], compile_s=round(compile_s, 2), latency_ms=round(1e3 * med, 3),
                   latency_ms_p10=round(1e3 * float(np.percentile(times, 10)), 3),
                   latency_ms_p90=round(1e3 * float(np.percentile(times, 90)), 3),
                   chunks_per_s=round(B / med, 3), tflops=round(tflops, 4),
                   fraction_of_bf16_matmul=round(tflops / peak, 4), iters=iters)
        # the variants compute the same function: their actions against the first variant's (same inputs)
        a = np.asarray(out[0], np.float64)
        if variant is variants[0]:
            first_actions = a
        row["max_abs_diff_vs_first"] = float(np.abs(a - first_actions).max())
        row["actions_abs_max"] = float(np.abs(first_actions).max())
        if args.breakdown and variant is variants[0]:
            row["breakdown"] = breakdown(policy, cfg, dt, variant, call_args, iters)
        if args.profile and profile is None:
            from ledger_jax.bench.profiling import profile_calls
            profile = dict(batch=B, variant=variant["name"],
                           **profile_calls(lambda: compiled(*call_args, q01=q01, q99=q99), args.profile))
            _log(f"[policy] profile {json.dumps(profile)}")
        results.append(row)
        _log(f"[policy] row {json.dumps(row)}")
        _log(f"[policy] B={B:4d} {variant['name']:>22}: compile {compile_s:6.1f} s  latency {1e3 * med:9.2f} ms  "
             f"{B / med:8.2f} chunks/s  {tflops:7.1f} TFLOP/s  ({100 * tflops / peak:.1f}% of matmul)"
             + (f"  parts {row['breakdown']}" if "breakdown" in row else ""))
        del out, compiled, memory, call_args

    report = dict(bench="policy", config=cfg.name, device=dev.device_kind, platform=dev.platform,
                  dtype=args.dtype, num_steps=args.steps, chunk=CHUNK, modulator=modulator,
                  variants=[v["name"] for v in variants],
                  cameras=2, prefix_len=prefix_len, prompt_tokens=args.prompt_tokens,
                  memory_frames=args.memory_frames, params=n_params,
                  flops_per_chunk=flops, bf16_matmul_tflops=round(peak, 2), results=results)
    if profile is not None:
        report["profile"] = profile
    if args.json:
        print(json.dumps(report))
    else:
        for r in results:
            print(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
