"""# host: compile the next tasks' programs while the current task steps (a sweep's start-up).

Every task has its own scene and so its own runner programs (``harness.TaskRunner``); on a CPU
they take tens of seconds each to compile, most of a short sweep's time, and one XLA compile
keeps one core busy. ``Ahead`` builds the runners of a sweep's tasks in registry order in
``threads`` background threads and compiles their programs (``TaskRunner.warm``), while the main
thread steps the tasks that are ready: with two threads on two cores, two tasks compile at once
and the stepping overlaps them. ``wait(task)`` blocks until that task's programs are compiled;
the main thread then runs it through the same runner (``harness.run_task`` finds it in its cache).

Compiling ahead changes no result: ``warm`` runs the episode generator and ``fresh`` on the first
episodes and throws the slots away, and compiles ``chunk`` and ``begin`` from shapes alone; every
episode is run afterwards exactly as without it (``tests/test_compile_ahead.py``).

Timing: the compile work done in a background thread is that task's ``compile_ahead`` entry in
``metadata.timing`` (seconds by part and by program, as ``compile_parts_s``); the time the main
thread waited for it is ``compile_ahead.waited_s`` and is counted in the task's ``compile_s``
(start-up on the critical path).
"""
from __future__ import annotations

import concurrent.futures
import threading
import time
from typing import Any, Callable, Dict, Optional, Sequence


class Ahead:
    """# host: background compilation of the tasks' runners (module docstring). ``prepare(task)``
    (called in a worker thread) builds and warms that task's runner and returns nothing; it must
    be safe to call for different tasks at once."""

    def __init__(self, tasks: Sequence[str], prepare: Callable[[str], None], threads: int):
        from ledger_jax.harness import RunTiming
        self._timing_cls = RunTiming
        self.prepare = prepare
        self.compiling: Dict[str, float] = {}        # task -> start time, while a thread compiles it
        self._lock = threading.Lock()
        self.pool = self.futures = None
        if threads > 0 and len(tasks) > 1:           # one task: nothing to overlap, compiled in its turn
            self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=threads, thread_name_prefix="compile-ahead")
            self.futures = {t: self.pool.submit(self._warm, t) for t in tasks}

    def _warm(self, task: str) -> Dict[str, Any]:
        tm = self._timing_cls(0)                      # counts this thread's compile events only
        with self._lock:
            self.compiling[task] = time.time()
        try:
            self.prepare(task)
        finally:
            tm.close()
            with self._lock:
                self.compiling.pop(task, None)
        d = tm.as_dict()
        return {"s": d["compile_s"], "wall_s": d["wall_s"], "parts_s": d["compile_parts_s"],
                "programs_s": d["compile_programs_s"]}

    def wait(self, task: str, should_stop: Optional[Callable[[], None]] = None) -> Dict[str, Any]:
        """Block until ``task``'s programs are compiled (without background threads: compile them
        now, in this thread); its ``compile_ahead`` timing entry, with ``waited_s``. A failure in
        ``prepare`` is raised here, in the task's turn. ``should_stop()`` is called every
        ``POLL_S`` while waiting and may raise (KeyboardInterrupt) to stop waiting."""
        t0 = time.time()
        if self.futures is None or task not in self.futures:
            out = self._warm(task)
        else:
            fut = self.futures[task]
            while should_stop is not None and not fut.done():
                should_stop()
                concurrent.futures.wait([fut], timeout=POLL_S)
            out = dict(fut.result())
        out["waited_s"] = round(time.time() - t0, 3)
        out["ahead"] = self.futures is not None
        return out

    def close(self) -> None:
        """Drop the tasks not started; a compile under way finishes in its thread."""
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)


POLL_S = 0.5
