"""The planner base class (host code): what every backend answers and the attributes the closed loop reads."""
from __future__ import annotations

import asyncio
from typing import List, Sequence

from ledger_jax.planner.types import Decision, PlanResult


class Planner:
    """Base class. Subclasses implement ``decide_batch``; ``check`` fails fast on bad configuration.

    ``answers_at_once``: the backend answers on this host within milliseconds (no network); the
    harness then applies its plans before the next device chunk instead of letting the waiting
    episodes sit one chunk out. Waiting episodes are frozen (world, clock, RNG), so this changes
    wall time only, never an episode's result.

    ``never_grounds``: every plan is empty (``none``), whatever the prompt says.

    ``label``: the method's name in result tables. ``takes_options``: built with the sweep's LLM
    options (model, base URL, concurrency, ...). ``wants_image``: every decision carries the
    annotated front frame. ``needs_oracle``: every decision carries the task's ground-truth steps
    (``Decision.oracle_steps``)."""
    name = "planner"
    label = "planner"
    answers_at_once = False
    takes_options = False
    wants_image = False
    needs_oracle = False
    never_grounds = False

    def check(self) -> None:
        """Raise a clear error now (before a sweep starts) if this backend cannot run."""

    async def decide_batch(self, decisions: Sequence[Decision]) -> List[PlanResult]:
        raise NotImplementedError

    def decide_batch_sync(self, decisions: Sequence[Decision]) -> List[PlanResult]:
        """``decide_batch`` from synchronous code (not from inside a running event loop)."""
        return asyncio.run(self.decide_batch(list(decisions)))

    def decide(self, decision: Decision) -> PlanResult:
        return self.decide_batch_sync([decision])[0]


def accounted(d: Decision, r: PlanResult) -> PlanResult:
    """``r``, added to its episode's accounting."""
    if d.accounting is not None:
        d.accounting.add(r)
    return r
