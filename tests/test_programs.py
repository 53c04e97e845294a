"""``envs.programs.ProgramCache``: the runner caches keep a bounded number of compiled runners, and
an evicted runner's executables are freed (the process's memory mappings go down)."""
import gc
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.programs import ProgramCache, clear_all


def test_least_recently_used_is_evicted_and_first_put_wins():
    c = ProgramCache(2)
    assert c.put("a", 1) == 1 and c.put("b", 2) == 2
    assert c.get("a") == 1            # a is now the most recent
    assert c.put("b", 20) == 2        # a second builder of b gets the first one
    c.put("c", 3)                     # evicts a? no: b was touched by the put, so a is older
    assert "a" not in c and c.get("b") == 2 and c.get("c") == 3 and len(c) == 2
    c.ensure(3)
    c.put("d", 4)
    assert len(c) == 3 and c.get("b") == 2
    c.ensure(1)                       # never shrinks
    assert c.capacity == 3
    clear_all()
    assert len(c) == 0
    with pytest.raises(ValueError, match="capacity"):
        ProgramCache(0)


def _maps() -> int:
    with open(f"/proc/{os.getpid()}/maps") as f:
        return sum(1 for _ in f)


class _Runner:
    """Holds compiled programs as a runner does (one jit per unit, closed over its own constants)."""

    def __init__(self, i):
        w = jnp.asarray(np.random.default_rng(i).normal(size=(64, 64)), jnp.float32)
        self.progs = [jax.jit(lambda x, w=w, k=k: jnp.tanh(x @ w + k)) for k in range(8)]
        for p in self.progs:
            p(jnp.ones((4, 64), jnp.float32)).block_until_ready()


def test_evicted_runners_release_their_executables():
    warm = ProgramCache(1)
    warm.put(99, _Runner(99))         # the runtime's own first mappings are not counted
    warm.clear()
    gc.collect()
    before = _maps()
    cache = ProgramCache(2)
    for i in range(12):
        cache.put(i, _Runner(i))
    gc.collect()
    bounded = _maps() - before
    kept = ProgramCache(12)
    for i in range(12, 24):
        kept.put(i, _Runner(i))
    gc.collect()
    unbounded = _maps() - before - bounded
    # 12 runners kept map several times what the 2 of a bounded cache do ...
    assert unbounded > 3 * max(bounded, 1), (bounded, unbounded)
    kept.clear()
    gc.collect()
    # ... and their mappings go when they are evicted.
    assert _maps() - before < bounded + unbounded / 3, (bounded, unbounded, _maps() - before)
