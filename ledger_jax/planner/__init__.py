"""Step-boundary planners (issue 7): the prompt, strict reply validation, and the backends.

Public API (docs/ARCHITECTURE.md, section Planner):
- ``build_prompt(memory, completed, remaining, gripper, instruction) -> str``; ``system_message()``;
  ``parse_prompt(text) -> PromptView``; ``tracker_view(memory)``.
- ``validate(reply, tracked_ids, gripper) -> list[Step]`` (raises ``PlanError``); ``step.ground(positions_by_id)``
  (the step with its ``<>`` filled, as the policy gets it).
- ``PLANNERS`` (name -> class), ``make_planner(name, **cfg)``, ``planner_label(name)``; ``await planner.decide_batch(list[Decision]) -> list[PlanResult]``,
  ``planner.decide_batch_sync(...)``, ``planner.check()``.
- ``DECISION_LOOPS`` (``once`` / ``redecide`` / ``carry``): what the harness does in each (see ``types``).
"""
from ledger_jax.planner.backends import PLANNERS, DEFAULT_PLANNER, Planner, make_planner, planner_label
from ledger_jax.planner.prompt import PromptError, PromptView, build_prompt, format_memory, parse_prompt, \
    system_message, tracker_view
from ledger_jax.planner.types import (DECISION_LOOPS, DEFAULT_DECISION_LOOP, STATUS_ERROR, STATUS_INVALID, STATUS_OK,
                                      Accounting, Completed, Decision, PlanResult, Step, check_decision_loop)
from ledger_jax.planner.validate import PlanError, steps_json, validate

__all__ = ["PLANNERS", "DEFAULT_PLANNER", "Planner", "make_planner", "planner_label", "PromptError", "PromptView", "build_prompt",
           "format_memory", "parse_prompt", "system_message", "tracker_view", "DECISION_LOOPS",
           "DEFAULT_DECISION_LOOP", "STATUS_OK", "STATUS_INVALID", "STATUS_ERROR", "Accounting", "Completed",
           "Decision", "PlanResult", "Step", "check_decision_loop", "PlanError", "steps_json", "validate"]
