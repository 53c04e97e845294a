"""# host: where one task's run spent its wall time (reported per task in results.json ``metadata.timing``)."""
from __future__ import annotations

import threading
import time
from typing import Any, Dict, List

import jax


class RunTiming:
    """# host: where one ``TaskRunner.run`` spent its wall time (reported per task in results.json).

    ``compile_s``: JAX tracing, lowering and XLA compilation (or persistent-cache loads) seen by
    ``jax.monitoring`` while the run was active; ``steady_s`` = wall - compile. ``chunks``: device
    chunks launched; ``slot_steps``: control steps of slots that were runnable when their chunk
    started (the rest of the batch was waiting for a plan, finished or empty). ``device_s``: time
    from launching each chunk until its outputs were ready, compile time taken out (the device's
    share of the steady state); ``host_s`` = steady - device (planner, refills, bookkeeping).
    ``plan_wait_slot_steps``: control steps that episodes sat out, frozen, because their plan had
    not arrived when a chunk started (0 with a local planner: ``Planner.answers_at_once``)."""
    _lock = threading.Lock()
    _active: List["RunTiming"] = []
    _registered = False

    def __init__(self, batch: int):
        self.batch, self.t0 = batch, time.time()
        self.compile_s, self.chunks, self.control_steps, self.slot_steps, self.wall_s = 0.0, 0, 0, 0, 0.0
        self.device_s, self.plan_wait_slot_steps = 0.0, 0
        self.compile_parts: Dict[str, float] = {}
        with RunTiming._lock:
            if not RunTiming._registered:
                jax.monitoring.register_event_duration_secs_listener(RunTiming._listen)
                RunTiming._registered = True
            RunTiming._active.append(self)

    @staticmethod
    def _listen(event: str, duration: float, **_kw) -> None:
        if event.startswith("/jax/core/compile/"):
            part = _COMPILE_PARTS.get(event.rsplit("/", 1)[-1], "other")
            for t in list(RunTiming._active):
                t.compile_s += duration
                t.compile_parts[part] = t.compile_parts.get(part, 0.0) + duration

    def chunk(self, runnable: int, K: int, waited_s: float = 0.0) -> None:
        """One chunk launched with ``runnable`` slots of K steps; ``waited_s``: from its launch to
        its outputs being ready, the compile time of that launch already taken out."""
        self.device_s += max(0.0, waited_s)
        self.chunks += 1
        self.control_steps += K
        self.slot_steps += runnable * K

    def close(self) -> None:
        self.wall_s = time.time() - self.t0
        with RunTiming._lock:
            if self in RunTiming._active:
                RunTiming._active.remove(self)

    def as_dict(self) -> Dict[str, Any]:
        steady = max(self.wall_s - self.compile_s, 1e-9)
        out = {"batch": self.batch, "wall_s": round(self.wall_s, 3), "compile_s": round(self.compile_s, 3),
               "steady_s": round(steady, 3), "chunks": self.chunks, "control_steps": self.control_steps,
               "slot_steps": self.slot_steps,
               "ms_per_control_step": round(1e3 * steady / max(self.control_steps, 1), 3),
               "slot_steps_per_s": round(self.slot_steps / steady, 1),
               "device_s": round(min(self.device_s, steady), 3),
               "host_s": round(max(steady - self.device_s, 0.0), 3),
               "plan_wait_slot_steps": self.plan_wait_slot_steps,
               "compile_parts_s": {k: round(v, 3) for k, v in sorted(self.compile_parts.items())}}
        peak = device_peak_bytes()
        if peak is not None:     # accelerators only: how close this batch came to the memory limit
            out["device_peak_bytes"], out["device_bytes_limit"] = peak
        return out


# JAX's compile events -> the parts of ``compile_s``: Python tracing, lowering to StableHLO, XLA
# (a persistent-cache hit is counted here too: loading the compiled program), and reading traced
# programs from ledger_jax.export_cache.
_COMPILE_PARTS = {"jaxpr_trace_duration": "trace", "jaxpr_to_mlir_module_duration": "lower",
                  "backend_compile_duration": "xla", "ledger_export_load_duration": "export_load"}


def device_peak_bytes():
    """# host: (peak bytes in use, bytes limit) of the first device since the process started, or None
    where the backend keeps no such statistics (CPU)."""
    try:
        st = jax.devices()[0].memory_stats() or {}
    except Exception:          # backends without memory statistics
        return None
    if "peak_bytes_in_use" not in st:
        return None
    return int(st["peak_bytes_in_use"]), int(st.get("bytes_limit", 0))
