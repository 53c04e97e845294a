"""# host: where one task's run spent its wall time (reported per task in results.json ``metadata.timing``)."""
from __future__ import annotations

import threading
import time
from typing import Any, Dict, List

import jax

PROGRAMS_LISTED = 12       # programs named in ``compile_programs_s`` (the costliest), the rest summed

class RunTiming:
    """# host: where one ``TaskRunner.run`` spent its wall time (reported per task in results.json).

    ``compile_s``: JAX tracing, lowering and XLA compilation (or persistent-cache loads) seen by
    ``jax.monitoring`` in the thread that created it while it was active (a program compiled for
    another task in another thread is not this run's); ``steady_s`` = wall - compile. ``chunks``: device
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
        self.batch, self.t0, self.thread = batch, time.time(), threading.get_ident()
        self.compile_s, self.chunks, self.control_steps, self.slot_steps, self.wall_s = 0.0, 0, 0, 0, 0.0
        self.device_s, self.plan_wait_slot_steps = 0.0, 0
        self.compile_parts: Dict[str, float] = {}
        self.programs: Dict[str, Dict[str, float]] = {}     # program name -> part -> seconds
        with RunTiming._lock:
            if not RunTiming._registered:
                jax.monitoring.register_event_duration_secs_listener(RunTiming._listen)
                RunTiming._registered = True
            RunTiming._active.append(self)

    @staticmethod
    def _listen(event: str, duration: float, fun_name: str = "?", **_kw) -> None:
        if event.startswith("/jax/core/compile/"):
            part = _COMPILE_PARTS.get(event.rsplit("/", 1)[-1], "other")
            me = threading.get_ident()
            for t in list(RunTiming._active):
                if t.thread != me:
                    continue
                t.compile_s += duration
                t.compile_parts[part] = t.compile_parts.get(part, 0.0) + duration
                prog = t.programs.setdefault(_program_name(fun_name), {})
                prog[part] = prog.get(part, 0.0) + duration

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
               "compile_parts_s": {k: round(v, 3) for k, v in sorted(self.compile_parts.items())},
               "compile_programs_s": self.programs_table()}
        peak = device_peak_bytes()
        if peak is not None:     # accelerators only: how close this batch came to the memory limit
            out["device_peak_bytes"], out["device_bytes_limit"] = peak
        return out


    def programs_table(self, top: int = PROGRAMS_LISTED) -> Dict[str, Dict[str, float]]:
        """The ``top`` programs by compile seconds, ``{name: {part: s, "total": s}}`` costliest first;
        the rest summed under ``"(others: N)"``. A name JAX reports several times (the same function
        traced for other shapes or by another runner) is summed under that name."""
        rows = sorted(((sum(p.values()), n, p) for n, p in self.programs.items()), key=lambda r: (-r[0], r[1]))
        out = {n: {**{k: round(v, 3) for k, v in sorted(p.items())}, "total": round(tot, 3)}
               for tot, n, p in rows[:top]}
        rest = rows[top:]
        if rest:
            out[f"(others: {len(rest)})"] = {"total": round(sum(r[0] for r in rest), 3)}
        return out


def _program_name(fun_name: str) -> str:
    """JAX's name for a program without the ``jit(...)`` wrapper."""
    while fun_name.startswith("jit(") and fun_name.endswith(")"):
        fun_name = fun_name[4:-1]
    return fun_name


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
