"""Moved to ``policies.rollout`` (the executor's rollouts sit above ``envs``): this re-export keeps the
old import path working until every caller uses the new one."""
from policies.rollout import MODES, Carry, Runner, cached_runner, run_episodes  # noqa: F401
