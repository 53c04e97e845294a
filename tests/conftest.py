"""Shared pytest set-up: GPU tests are marked ``gpu`` and skipped without an accelerator."""
import os

import pytest

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# mujoco picks its OpenGL backend when it is first imported: set it before any test imports mujoco
# (tests/test_render.py compares against mujoco.Renderer through headless EGL).
os.environ.setdefault("MUJOCO_GL", "egl")
# One persistent compilation cache for the whole test session and its subprocesses (a fresh folder
# unless $LEDGER_JAX_CACHE_DIR names one): tests building the same task's programs again (new
# runners, sweep subprocesses) load them instead of compiling. Removed at the end of the test run.
_OWN_CACHE = None
if not os.environ.get("LEDGER_JAX_CACHE_DIR"):
    import tempfile
    _OWN_CACHE = tempfile.mkdtemp(prefix="ledger_jax_test_cache_")
    os.environ["LEDGER_JAX_CACHE_DIR"] = _OWN_CACHE


def _has_accelerator() -> bool:
    try:
        import jax
        return any(d.platform != "cpu" for d in jax.devices())
    except Exception:  # pragma: no cover - no jax backend at all
        return False


def pytest_sessionstart(session):
    from envs.physics import enable_compilation_cache
    enable_compilation_cache()


@pytest.fixture(autouse=True, scope="module")
def _release_programs():
    """Each test file's runners and compiled programs go when the file is done: a worker that kept
    every file's would reach the kernel's limit on memory mappings (``envs.programs``) and die in
    the compiler. The next file that needs a program loads it from the persistent cache."""
    yield
    import jax

    from envs.programs import clear_all
    clear_all()
    jax.clear_caches()


def pytest_sessionfinish(session, exitstatus):
    if _skipped_outside_gpu and not os.environ.get("PYTEST_XDIST_WORKER") and session.exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # An xdist worker's tests are over here and its reports about to go. The controller then
        # closes the worker's channel, and execnet sends SIGINT to a worker still busy 5 s later
        # (its os._exit comes 10 s after that): a worker's last clean-up can take that long on a
        # slow machine, and the interrupt printed a KeyboardInterrupt raised inside a gc callback.
        import signal
        import threading
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
    if _OWN_CACHE:
        import shutil
        for d in (_OWN_CACHE, _OWN_CACHE + "-traced"):
            shutil.rmtree(d, ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    if _has_accelerator():
        return
    skip = pytest.mark.skip(reason="needs an accelerator (GPU); run on the device machine")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


# CI fails when a test outside the ``gpu`` marker skips: a skip would hide a check that never ran
# (missing data, no OpenGL context, a missing package). The controller sees every worker's reports.
_skipped_outside_gpu: list = []


def pytest_runtest_logreport(report):
    if report.skipped and "gpu" not in report.keywords and not hasattr(report, "wasxfail"):
        _skipped_outside_gpu.append(report.nodeid)


@pytest.hookimpl(trylast=True)
def pytest_terminal_summary(terminalreporter):
    if _COMPILE_REPORT:
        _compile_summary(terminalreporter)
    if _skipped_outside_gpu:
        terminalreporter.section("skipped outside the gpu marker (a failure)")
        for nodeid in _skipped_outside_gpu:
            terminalreporter.write_line(nodeid)


# Opt-in (LEDGER_JAX_TEST_COMPILE_REPORT=N): JAX's compile time (trace + lowering + XLA) and program
# count per test, the N costliest listed at the end; what to look at when the suite gets slow.
_COMPILE_REPORT = int(os.environ.get("LEDGER_JAX_TEST_COMPILE_REPORT", "0") or 0)
_compile_by_test: dict = {}
_current_test = [None]

if _COMPILE_REPORT:
    def _on_duration(name, secs, **_):
        if name.startswith("/jax/core/compile/") and _current_test[0] is not None:
            s = _compile_by_test.setdefault(_current_test[0], [0.0, 0, 0.0])
            s[0] += secs
            s[1] += name.endswith("backend_compile_duration")
            s[2] += secs if name.endswith("backend_compile_duration") else 0.0

    def pytest_configure(config):
        from jax import monitoring
        monitoring.register_event_duration_secs_listener(_on_duration)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        _current_test[0] = item.nodeid
        yield
        _current_test[0] = None

    def _compile_summary(terminalreporter):
        rows = sorted(_compile_by_test.items(), key=lambda kv: -kv[1][0])[:_COMPILE_REPORT]
        terminalreporter.section("JAX compile time per test (setup + call; subprocesses not counted)")
        total = sum(v[0] for v in _compile_by_test.values())
        xla = sum(v[2] for v in _compile_by_test.values())
        terminalreporter.write_line(f"{total:8.1f}s ({xla:.1f}s of it XLA, the rest tracing and lowering) in "
                                    f"{sum(v[1] for v in _compile_by_test.values())} programs over all tests")
        for nodeid, (secs, n, xla) in rows:
            terminalreporter.write_line(f"{secs:8.1f}s ({xla:6.1f}s XLA) {n:5d} programs  {nodeid}")
