"""Shared pytest set-up: GPU tests are marked ``gpu`` and skipped without an accelerator."""
import os

import pytest

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# mujoco picks its OpenGL backend when it is first imported: set it before any test imports mujoco
# (tests/test_render.py compares against mujoco.Renderer through headless EGL).
os.environ.setdefault("MUJOCO_GL", "egl")


def _has_accelerator() -> bool:
    try:
        import jax
        return any(d.platform != "cpu" for d in jax.devices())
    except Exception:  # pragma: no cover - no jax backend at all
        return False


def pytest_collection_modifyitems(config, items):
    if _has_accelerator():
        return
    skip = pytest.mark.skip(reason="needs an accelerator (GPU); run on the device machine")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared")


@pytest.fixture(scope="session")
def shared_dir():
    """../shared beside the checkout (golden data, paper, task facts)."""
    path = os.path.abspath(os.environ.get("LEDGER_JAX_SHARED", SHARED))
    if not os.path.isdir(path):
        pytest.skip(f"shared data folder not found at {path}")
    return path
