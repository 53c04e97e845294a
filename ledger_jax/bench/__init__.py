"""Benchmarks: ``python -m ledger_jax.bench <name> [args]``.

Each benchmark is a module ``ledger_jax.bench.<name>`` with ``main(argv) -> int``.
Performance claims live here (and in BENCHMARKS.md), never as timing thresholds in tests.
"""
BENCHMARKS = ("physics", "render", "ledger", "policy", "episodes", "scaling", "compare", "record", "data", "train",
              "perception", "curve")
