"""The data the tests read, vendored under tests/data/: a missing file fails the test, never skips it."""
import os

import pytest

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")


def data_file(*parts: str) -> str:
    """Path of a file under tests/data/; ``pytest.fail`` naming it when it is missing."""
    path = os.path.join(DATA, *parts)
    if not os.path.exists(path):
        pytest.fail(f"test data missing: {path} (vendored in the repository: restore it from git)")
    return path
