"""Planner backends and their registry: ``PLANNERS``, ``make_planner(name, **cfg)`` (host code).

Every backend answers a whole batch of decisions: ``await planner.decide_batch(decisions)``
(or ``planner.decide_batch_sync``). The rule planners answer the batch in one call; the LLM
backends (``ledger_jax.planner.llm``) keep several requests in flight at once.
"""
from __future__ import annotations

import asyncio
import difflib
from typing import Callable, Dict, List, Optional, Sequence

from envs import vocab
from ledger_jax.planner import rules
from ledger_jax.planner.prompt import PromptError
from ledger_jax.planner.types import (STATUS_ERROR, STATUS_INVALID, STATUS_OK, Decision, PlanResult, Step)
from ledger_jax.planner.validate import PlanError, steps_json, validate


class Planner:
    """Base class. Subclasses implement ``decide_batch``; ``check`` fails fast on bad configuration.

    ``never_grounds``: every plan is empty (``none``), whatever the prompt says.

    ``answers_at_once``: the backend answers on this host within milliseconds (no network); the
    harness then applies its plans before the next device chunk instead of letting the waiting
    episodes sit one chunk out. Waiting episodes are frozen (world, clock, RNG), so this changes
    wall time only, never an episode's result."""
    name = "planner"
    answers_at_once = False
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


def _finish(d: Decision, r: PlanResult) -> PlanResult:
    if d.accounting is not None:
        d.accounting.add(r)
    return r


class RulePlanner(Planner):
    """Deterministic planner over the prompt text (``rules.reply``); history=False is the Tracker view."""
    history = True
    answers_at_once = True

    def reply(self, prompt: str) -> str:
        return rules.reply(prompt, history=self.history)

    def decide_one(self, d: Decision) -> PlanResult:
        try:
            text = self.reply(d.prompt)
        except PromptError as e:
            return _finish(d, PlanResult(d.episode_id, STATUS_ERROR, [], [], [f"prompt: {e}"]))
        except (ValueError, TypeError, KeyError, IndexError) as e:  # a memory field of an unexpected type
            return _finish(d, PlanResult(d.episode_id, STATUS_ERROR, [], [], [f"{self.name}: {type(e).__name__}: {e}"]))
        try:
            steps = validate(text, d.tracked_ids, d.gripper)
        except PlanError as e:
            return _finish(d, PlanResult(d.episode_id, STATUS_INVALID, [], [text], [str(e)]))
        return _finish(d, PlanResult(d.episode_id, STATUS_OK, steps, [text], []))

    async def decide_batch(self, decisions: Sequence[Decision]) -> List[PlanResult]:
        return [self.decide_one(d) for d in decisions]


class LedgerPlanner(RulePlanner):
    """``ledger``: the paper's referent rules over the full memory (rests, covers, transcript)."""
    name = "ledger"


class TrackerOnlyPlanner(RulePlanner):
    """``tracker-only``: the paper's Tracker row. Permanence and Reference: the same rules shown the
    current tracks only (positions, no history); Counting and Imitation: no subgoals (defers)."""
    name = "tracker-only"
    history = False


class NonePlanner(Planner):
    """``none``: never grounds (the paper's FrameSamp row): every decision is the empty plan, so the
    policy acts from its own memory for the whole episode. ``never_grounds``: the harness may skip
    building the prompt (no ledger is read)."""
    name = "none"
    answers_at_once = True
    never_grounds = True

    async def decide_batch(self, decisions: Sequence[Decision]) -> List[PlanResult]:
        return [_finish(d, PlanResult(d.episode_id, STATUS_OK, [], [steps_json([])], [])) for d in decisions]


def _as_step(s, i: int) -> Step:
    if isinstance(s, Step):
        return s
    if isinstance(s, dict) and "subgoal" in s:
        try:
            t = vocab.parse(s["subgoal"]).template
        except vocab.VocabError as e:
            raise ValueError(f"oracle_steps[{i}]: {e}") from None
        return Step(t.action, s.get("obj"), vocab.normalise(s["subgoal"]), t.event)
    raise ValueError(f"oracle_steps[{i}] must be a Step or a dict with 'subgoal', got {type(s).__name__}")


class OraclePlanner(Planner):
    """``oracle``: the task's ground-truth steps, passed in ``Decision.oracle_steps`` by the harness."""
    name = "oracle"
    answers_at_once = True

    async def decide_batch(self, decisions: Sequence[Decision]) -> List[PlanResult]:
        out = []
        for d in decisions:
            if d.oracle_steps is None:
                raise ValueError(f"planner 'oracle' needs Decision.oracle_steps (episode {d.episode_id} has none)")
            steps = [_as_step(s, i) for i, s in enumerate(d.oracle_steps)]
            out.append(_finish(d, PlanResult(d.episode_id, STATUS_OK, steps, [steps_json(steps)], [])))
        return out


def _llm(kind: str) -> Callable[..., Planner]:
    def make(**cfg) -> Planner:
        from ledger_jax.planner import llm  # host-only SDK imports stay out of the package import
        return (llm.OpenAIPlanner if kind == "openai" else llm.AnthropicPlanner)(**cfg)
    return make


PLANNERS: Dict[str, Callable[..., Planner]] = {
    "ledger": LedgerPlanner,
    "tracker-only": TrackerOnlyPlanner,
    "none": NonePlanner,
    "oracle": OraclePlanner,
    "openai": _llm("openai"),
    "anthropic": _llm("anthropic"),
}
DEFAULT_PLANNER = "ledger"


def make_planner(name: str = DEFAULT_PLANNER, **cfg) -> Planner:
    """Build a registered planner; unknown names list the valid ones, closest first."""
    if name not in PLANNERS:
        ranked = sorted(PLANNERS, key=lambda n: -difflib.SequenceMatcher(None, name, n).ratio())
        raise KeyError(f"unknown planner {name!r}; valid: {', '.join(ranked)} (closest first)")
    if name in ("ledger", "tracker-only", "none", "oracle") and cfg:
        raise TypeError(f"planner {name!r} takes no options, got {sorted(cfg)}")
    return PLANNERS[name](**cfg)
