"""ledger_jax: a JAX-accelerated, batched evaluation engine for memory-augmented robot policies.

Sub-packages: ``ledger_jax.ledger`` (long-term object memory as jitted array ops),
``ledger_jax.planner`` (step-boundary planners), ``ledger_jax.harness`` (closed loop),
``ledger_jax.sweep`` (the main job), ``ledger_jax.bench`` (benchmarks).
Scenes, physics, rendering and tasks live in the top-level ``envs`` package;
low-level policies in ``policies``.
"""
__version__ = "0.1.0"
