"""Device-kernel summaries of a few calls under ``jax.profiler`` (the benches' ``--profile DIR``). Host code."""
from __future__ import annotations

import glob
import gzip
import json
import os


def profile_calls(call, log_dir: str, calls: int = 5) -> dict:
    """Trace ``calls`` calls of the compiled, warmed-up ``call()`` and summarise the device kernels.
    A profiler that cannot start (no CUPTI, ...) returns ``{"error": ...}`` instead of raising, so a
    bench never loses its timings to it."""
    try:
        import jax
        import jax.profiler
        with jax.profiler.trace(log_dir):
            for _ in range(calls):
                jax.block_until_ready(call())
        return summarize_trace(log_dir, calls)
    except Exception as e:  # noqa: BLE001
        return {"error": f"{type(e).__name__}: {str(e)[:300]}"}


def summarize_trace(log_dir: str, calls: int, top: int = 15) -> dict:
    """Device kernels in a ``jax.profiler`` trace (``*.trace.json.gz``, Chrome trace format): per
    call, the kernel count, summed kernel time and busy time (union of kernel intervals) on the
    device's streams, and the kernels that took the most time."""
    paths = sorted(glob.glob(os.path.join(log_dir, "plugins", "profile", "*", "*.trace.json.gz")),
                   key=os.path.getmtime)
    if not paths:
        return {"error": f"no *.trace.json.gz under {log_dir}"}
    with gzip.open(paths[-1], "rt") as f:
        events = json.load(f).get("traceEvents", [])
    pname = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    dev = {pid for pid, n in pname.items() if "/device:" in n and "CPU" not in n.upper()}
    kern = [e for e in events if e.get("ph") == "X" and e.get("pid") in dev and e.get("dur") is not None]
    if not kern:
        return {"error": "no device events in the trace", "processes": sorted(set(pname.values()))[:20]}
    spans = sorted((float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in kern)
    busy, cur_s, cur_e = 0.0, spans[0][0], spans[0][1]
    for a, b in spans[1:]:
        if a > cur_e:
            busy += cur_e - cur_s
            cur_s, cur_e = a, b
        else:
            cur_e = max(cur_e, b)
    busy += cur_e - cur_s
    by_name: dict = {}
    for e in kern:
        n = by_name.setdefault(e["name"], [0, 0.0])
        n[0] += 1
        n[1] += float(e["dur"])
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    total = sum(float(e["dur"]) for e in kern)
    return {"trace": paths[-1], "calls": calls, "kernels_per_call": round(len(kern) / calls, 1),
            "kernel_ms_per_call": round(total / calls / 1e3, 3), "busy_ms_per_call": round(busy / calls / 1e3, 3),
            "span_ms": round((spans[-1][1] - spans[0][0]) / 1e3, 3),
            "top": [{"name": k[:120], "count_per_call": round(v[0] / calls, 1), "ms_per_call": round(v[1] / calls / 1e3, 4)}
                    for k, v in ranked]}
