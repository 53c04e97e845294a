"""Simulated RoboMME environments: scenes, physics backends, renderer, the 16 tasks.

``envs.TASKS``: registry name -> task object; ``envs.make(name, backend="auto")`` builds an
``Env`` (task on a physics backend; see ``envs.tasks.env``).
"""
from __future__ import annotations


def make(name: str, backend: str = "auto", **physics_opts):
    """The ``Env`` of task ``name`` on ``backend`` ("auto" | "cpu" | "mjx")."""
    from envs.tasks import TASKS
    from envs.tasks.env import Env
    return Env(TASKS[name], backend=backend, **physics_opts)


def __getattr__(name):
    if name == "TASKS":
        from envs.tasks import TASKS
        return TASKS
    raise AttributeError(f"module 'envs' has no attribute {name!r}")
