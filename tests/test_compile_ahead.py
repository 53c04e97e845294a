"""``ledger_jax.compile_ahead.Ahead``: the next tasks' programs compiled in background threads.

Scheduler-only checks with a fake ``prepare`` that compiles one tiny program per task (a few
hundred milliseconds): tasks prepared in their own threads, in order, each once; a task's
compile counted in its own entry and not in the waiting thread's ``RunTiming``; a failure raised
in the task's turn; ``threads=0`` (and a single task) prepares in the caller's thread. That
compiling ahead changes no episode is checked on real runs in tests/test_sweep_records.py (a
two-task sweep compiled ahead against single-task sweeps compiled in turn).
"""
import threading

import jax
import jax.numpy as jnp
import pytest

from ledger_jax.compile_ahead import Ahead
from ledger_jax.harness import RunTiming


def _prepare(log, fail=()):
    def prepare(task):
        log.append((task, threading.current_thread().name))
        if task in fail:
            raise RuntimeError(f"cannot build {task}")
        k = float(len(task))
        jax.jit(lambda x: jnp.sin(x) * k + len(log)).lower(jnp.ones(3)).compile()
    return prepare


def test_tasks_prepared_in_background_threads_once_each_in_order():
    log = []
    ahead = Ahead(["a", "bb", "ccc"], _prepare(log), threads=1)
    main = RunTiming(1)                                  # the main thread's run timing
    try:
        out = [ahead.wait(t) for t in ("a", "bb", "ccc")]
    finally:
        main.close()
        ahead.close()
    assert [t for t, _ in log] == ["a", "bb", "ccc"]
    assert all(name.startswith("compile-ahead") for _, name in log)
    for o in out:
        assert o["ahead"] is True and o["s"] > 0 and o["parts_s"].get("xla", 0) > 0
        assert "<lambda>" in o["programs_s"] and o["waited_s"] >= 0
    assert main.compile_s == 0.0 and main.compile_parts == {}      # counted where it was compiled


def test_failure_is_raised_in_the_tasks_turn_and_later_tasks_still_run():
    log = []
    ahead = Ahead(["a", "bad", "c"], _prepare(log, fail=("bad",)), threads=2)
    try:
        assert ahead.wait("a")["ahead"]
        with pytest.raises(RuntimeError, match="cannot build bad"):
            ahead.wait("bad")
        assert ahead.wait("c")["s"] > 0
    finally:
        ahead.close()


@pytest.mark.parametrize("threads,tasks", [(0, ["a", "bb"]), (2, ["a"])])
def test_no_threads_or_one_task_prepares_in_the_callers_turn(threads, tasks):
    log = []
    ahead = Ahead(tasks, _prepare(log), threads=threads)
    assert log == []                                      # nothing started before its turn
    for t in tasks:
        o = ahead.wait(t)
        assert o["ahead"] is False and o["s"] > 0
        assert log[-1] == (t, threading.current_thread().name)
    ahead.close()


def test_wait_stops_when_asked():
    gate = threading.Event()
    ahead = Ahead(["a", "b"], lambda t: gate.wait(30), threads=1)
    calls = []

    def stop():
        calls.append(1)
        if len(calls) > 1:
            raise KeyboardInterrupt
    try:
        with pytest.raises(KeyboardInterrupt):
            ahead.wait("a", should_stop=stop)
    finally:
        gate.set()
        ahead.close()
