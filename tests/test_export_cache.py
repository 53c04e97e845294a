"""The traced-program cache (ledger_jax.export_cache): same values as ``jax.jit``, a second process
runs the stored program without tracing, bad files and changed code never give a stale program."""
import os
import subprocess
import sys
import textwrap
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from ledger_jax import export_cache as EC


@struct.dataclass
class St:
    x: jax.Array
    n: jax.Array


CALLS = [0]


def step(s: St, k):
    CALLS[0] += 1
    y = jnp.sin(s.x) * 2.0 + k
    return s.replace(x=y, n=s.n + 1), {"sum": y.sum(), "max": jnp.max(y)}


@pytest.fixture
def export_dir(tmp_path):
    old = EC.directory()
    EC.set_directory(str(tmp_path / "traced"))
    yield str(tmp_path / "traced")
    EC.set_directory(old)


def _args(n=5):
    return St(x=jnp.linspace(0.0, 1.0, n), n=jnp.int32(3)), jnp.float32(0.5)


def test_same_values_as_jit_and_second_instance_does_not_trace(export_dir):
    ref_s, ref_r = jax.jit(step)(*_args())
    CALLS[0] = 0
    a = EC.ExportedJit("step", step, ("k",), donate_argnums=(0,))
    s, r = a(*_args())
    assert CALLS[0] == 1                                  # traced once, to export
    np.testing.assert_array_equal(np.asarray(s.x), np.asarray(ref_s.x))
    assert int(s.n) == 4 and isinstance(s, St)
    np.testing.assert_array_equal(np.asarray(r["sum"]), np.asarray(ref_r["sum"]))
    a(s, jnp.float32(0.5))                                # same signature: same program, no trace
    assert CALLS[0] == 1
    files = os.listdir(export_dir)
    assert len(files) == 1 and files[0].startswith("step-") and files[0].endswith(".jaxexport")

    b = EC.ExportedJit("step", step, ("k",), donate_argnums=(0,))   # a new runner / process
    s2, r2 = b(*_args())
    assert CALLS[0] == 1                                  # loaded from disk, not traced
    np.testing.assert_array_equal(np.asarray(s2.x), np.asarray(ref_s.x))
    sh = b.out_shapes(*_args())
    assert sh[0].x.shape == (5,) and sh[1]["max"].dtype == jnp.float32

    b(*_args(7))                                          # another shape: another file
    assert CALLS[0] == 2 and len(os.listdir(export_dir)) == 2


def test_key_and_code_change_give_new_files(export_dir, monkeypatch):
    EC.ExportedJit("step", step, ("a",))(*_args())
    EC.ExportedJit("step", step, ("b",))(*_args())
    assert len(os.listdir(export_dir)) == 2
    monkeypatch.setattr(EC, "code_fingerprint", lambda: "edited source")
    CALLS[0] = 0
    EC.ExportedJit("step", step, ("a",))(*_args())
    assert CALLS[0] == 1 and len(os.listdir(export_dir)) == 3


def test_a_constant_patched_at_run_time_gives_a_new_file(export_dir, monkeypatch):
    """The source hash cannot see ``EPISODE_LIMIT = 200`` set by a test or a user at run time, but
    a trace reads the patched value: the key must change, and change back with the patch undone."""
    from envs.tasks import base as TB
    a = EC.ExportedJit("step", step, ("k",))
    sig = a._signature(_args())[2]
    before = a.path_for(sig)
    monkeypatch.setattr(TB, "EPISODE_LIMIT", 200)
    assert EC.patched_constants() == (("envs.tasks.base", "EPISODE_LIMIT", "200"),)
    assert a.path_for(sig) != before
    monkeypatch.undo()
    assert EC.patched_constants() == () and a.path_for(sig) == before


def test_source_literals_leave_out_module_state_and_computed_values(tmp_path):
    m = tmp_path / "consts.py"
    m.write_text(textwrap.dedent("""
        LIMIT = 1300
        PAIR: tuple = (0.05, "cube")
        _PRIVATE = -2.5
        TABLE = {"a": 1}          # a mutable container: state, not a constant
        COMPUTED = LIMIT * 2      # not a literal
        _DIR = None               # rebound with 'global' below: module state
        lower = 3                 # not UPPER_CASE
        REBOUND = 1
        REBOUND = max(1, 2)       # last top-level assignment not a literal
        def set_dir(p):
            global _DIR
            _DIR = p
    """))
    assert EC._source_literals(str(m)) == {"LIMIT": 1300, "PAIR": (0.05, "cube"), "_PRIVATE": -2.5}


def test_no_constant_reads_as_patched_in_a_fresh_process():
    """In a process that changed nothing, every loaded project module's literal constants equal
    their source (else unpatched processes would miss each other's files)."""
    code = ("import envs, envs.tasks, ledger_jax.sweep, ledger_jax.harness, policies.scripted, ledger_jax.bench\n"
            "from envs.tasks import TASKS\n"
            "[TASKS[t] for t in TASKS]\n"
            "from ledger_jax import export_cache as EC\n"
            "print(repr(EC.patched_constants()))")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "()"


def test_fingerprint_covers_the_sources():
    fp = EC.code_fingerprint()
    assert len(fp) == 64 and fp == EC.code_fingerprint()


def test_corrupt_file_is_replaced_with_a_warning(export_dir):
    a = EC.ExportedJit("step", step, ("k",))
    ref = a(*_args())[0].x
    (path,) = [os.path.join(export_dir, f) for f in os.listdir(export_dir)]
    with open(path, "wb") as f:
        f.write(b"not a pickle")
    CALLS[0] = 0
    with pytest.warns(UserWarning, match="cannot load"):
        s, _ = EC.ExportedJit("step", step, ("k",))(*_args())
    assert CALLS[0] == 1
    np.testing.assert_array_equal(np.asarray(s.x), np.asarray(ref))
    with warnings.catch_warnings():
        warnings.simplefilter("error")                    # the replacement loads cleanly
        EC.ExportedJit("step", step, ("k",))(*_args())


def test_a_program_that_cannot_be_exported_runs_as_a_plain_jit(export_dir):
    def with_callback(x):
        y = jax.pure_callback(lambda v: np.asarray(v) * 3, jax.ShapeDtypeStruct(x.shape, x.dtype), x)
        return y + 1
    a = EC.ExportedJit("cb", with_callback, ("k",))
    with pytest.warns(UserWarning, match="cannot export"):
        out = a(jnp.arange(3.0))
    np.testing.assert_array_equal(np.asarray(out), [1.0, 4.0, 7.0])
    np.testing.assert_array_equal(np.asarray(a(jnp.arange(3.0))), [1.0, 4.0, 7.0])
    assert a.out_shapes(jnp.arange(3.0)).shape == (3,) and os.listdir(export_dir) == []


def test_off_without_a_directory():
    old = EC.directory()
    EC.set_directory(None)
    try:
        CALLS[0] = 0
        a = EC.ExportedJit("step", lambda s, k: step(s, k), ("k",))   # a new function: jit's own cache is cold
        a(*_args())
        a(*_args())
        assert CALLS[0] == 1                              # a plain jit
        assert a.out_shapes(*_args())[0].x.shape == (5,)
    finally:
        EC.set_directory(old)


def test_second_process_runs_the_stored_program_without_tracing(tmp_path):
    mod = tmp_path / "exmod.py"
    mod.write_text(textwrap.dedent("""
        import sys, jax, jax.numpy as jnp
        from ledger_jax import export_cache as EC
        traced = [0]
        def f(x, y):
            traced[0] += 1
            return {"a": jnp.cumsum(x) * y, "b": (x.max(), y)}
        EC.set_directory(sys.argv[1])
        out = EC.ExportedJit("f", f, ("m",))(jnp.arange(6.0), jnp.float32(3))
        print(traced[0], float(out["a"][-1]), float(out["b"][0]))
    """))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.getcwd(), os.environ.get("PYTHONPATH", "")]),
               JAX_PLATFORMS="cpu")
    runs = [subprocess.run([sys.executable, str(mod), str(tmp_path / "tr")], capture_output=True, text=True, env=env,
                           timeout=300) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr[-2000:]
    first, second = (r.stdout.strip().splitlines()[-1].split() for r in runs)   # mjx may print first
    assert first == ["1", "45.0", "5.0"]
    assert second == ["0", "45.0", "5.0"]


def test_runner_uses_it_on_both_backends(export_dir):
    """A mjx runner's programs go through the cache (the episode sampler checked value for value
    against the plain program); so do a cpu runner's (C MuJoCo is a named custom call, not a host
    callback); a runner given a caller's own env does not."""
    import dataclasses

    from envs.tasks import TASKS
    from ledger_jax import config as C
    from ledger_jax import harness as H
    from ledger_jax.harness import device as D
    from policies import make_policy
    cfg = dataclasses.replace(C.SweepConfig(backend="mjx", batch=2), tasks=("PickXtimes",))
    r = H.TaskRunner(TASKS["PickXtimes"], cfg, None, make_policy("scripted"))
    assert r._export is not None and isinstance(r._jit_chunk, EC.ExportedJit)
    seeds, idx = jnp.asarray([7, 42], jnp.int32), jnp.asarray([0, 3], jnp.int32)
    got = r._jit_episodes(seeds, idx)
    ref = jax.jit(jax.vmap(lambda s, i: TASKS["PickXtimes"].episode(cfg.split, s, i)), **D.jit_options())(seeds, idx)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    assert any(f.startswith("episodes-") for f in os.listdir(export_dir))
    rc = H.TaskRunner(TASKS["PickXtimes"], dataclasses.replace(cfg, backend="cpu"), None, make_policy("scripted"))
    assert rc._export is not None and isinstance(rc._jit_chunk, EC.ExportedJit)
    assert rc._export != r._export                       # backend in the key
    ro = H.TaskRunner(TASKS["PickXtimes"], dataclasses.replace(cfg, backend="cpu"), None, make_policy("scripted"),
                      env=rc.env)
    assert ro._export is None and not isinstance(ro._jit_chunk, EC.ExportedJit)
