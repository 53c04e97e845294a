"""Planner backends and their registry: ``PLANNERS``, ``make_planner(name, **cfg)`` (host code).

Every backend answers a whole batch of decisions: ``await planner.decide_batch(decisions)``
(or ``planner.decide_batch_sync``). The rule planners answer the batch in one call; the LLM
backends (``ledger_jax.planner.llm``) keep several requests in flight at once. ``PLANNERS`` maps
every name to its class; what the closed loop needs to know of a backend (``label``,
``takes_options``, ``wants_image``, ``needs_oracle``) are class attributes (``planner.base``).
"""
from __future__ import annotations

import difflib
from typing import Dict, List, Sequence, Type

from envs import vocab
from ledger_jax.planner import rules
from ledger_jax.planner.base import Planner, accounted
from ledger_jax.planner.llm import AnthropicPlanner, OpenAIPlanner
from ledger_jax.planner.prompt import PromptError
from ledger_jax.planner.types import (STATUS_ERROR, STATUS_INVALID, STATUS_OK, Decision, PlanResult, Step)
from ledger_jax.planner.validate import PlanError, steps_json, validate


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
            return accounted(d, PlanResult(d.episode_id, STATUS_ERROR, [], [], [f"prompt: {e}"]))
        except (ValueError, TypeError, KeyError, IndexError) as e:  # a memory field of an unexpected type
            return accounted(d, PlanResult(d.episode_id, STATUS_ERROR, [], [], [f"{self.name}: {type(e).__name__}: {e}"]))
        try:
            steps = validate(text, d.tracked_ids, d.gripper)
        except PlanError as e:
            return accounted(d, PlanResult(d.episode_id, STATUS_INVALID, [], [text], [str(e)]))
        return accounted(d, PlanResult(d.episode_id, STATUS_OK, steps, [text], []))

    async def decide_batch(self, decisions: Sequence[Decision]) -> List[PlanResult]:
        return [self.decide_one(d) for d in decisions]


class LedgerPlanner(RulePlanner):
    """``ledger``: the paper's referent rules over the full memory (rests, covers, transcript)."""
    name = "ledger"
    label = "Ledger"


class TrackerOnlyPlanner(RulePlanner):
    """``tracker-only``: the paper's Tracker row. Permanence and Reference: the same rules shown the
    current tracks only (positions, no history); Counting and Imitation: no subgoals (defers)."""
    name = "tracker-only"
    label = "Tracker"
    history = False


class NonePlanner(Planner):
    """``none``: never grounds (the paper's FrameSamp row): every decision is the empty plan, so the
    policy acts from its own memory for the whole episode. ``never_grounds``: the harness may skip
    building the prompt (no ledger is read)."""
    name = "none"
    label = "FrameSamp"
    answers_at_once = True
    never_grounds = True

    async def decide_batch(self, decisions: Sequence[Decision]) -> List[PlanResult]:
        return [accounted(d, PlanResult(d.episode_id, STATUS_OK, [], [steps_json([])], [])) for d in decisions]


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
    """``oracle``: the task's ground-truth steps, passed in ``Decision.oracle_steps`` by the harness
    (the task oracle's subgoal sentences and objects; this backend makes them ``Step``s)."""
    name = "oracle"
    label = "Oracle"
    answers_at_once = True
    needs_oracle = True

    async def decide_batch(self, decisions: Sequence[Decision]) -> List[PlanResult]:
        out = []
        for d in decisions:
            if d.oracle_steps is None:
                raise ValueError(f"planner 'oracle' needs Decision.oracle_steps (episode {d.episode_id} has none)")
            steps = [_as_step(s, i) for i, s in enumerate(d.oracle_steps)]
            out.append(accounted(d, PlanResult(d.episode_id, STATUS_OK, steps, [steps_json(steps)], [])))
        return out


PLANNERS: Dict[str, Type[Planner]] = {
    "ledger": LedgerPlanner,
    "tracker-only": TrackerOnlyPlanner,
    "none": NonePlanner,
    "oracle": OraclePlanner,
    "openai": OpenAIPlanner,
    "anthropic": AnthropicPlanner,
}
DEFAULT_PLANNER = "ledger"


def make_planner(name: str = DEFAULT_PLANNER, **cfg) -> Planner:
    """Build a registered planner; unknown names list the valid ones, closest first."""
    if name not in PLANNERS:
        ranked = sorted(PLANNERS, key=lambda n: -difflib.SequenceMatcher(None, name, n).ratio())
        raise KeyError(f"unknown planner {name!r}; valid: {', '.join(ranked)} (closest first)")
    if cfg and not PLANNERS[name].takes_options:
        raise TypeError(f"planner {name!r} takes no options, got {sorted(cfg)}")
    return PLANNERS[name](**cfg)


def planner_label(name: str) -> str:
    """The method's name in result tables (``Ledger``, ``Tracker``, ...; an unknown name as it is)."""
    return PLANNERS[name].label if name in PLANNERS else name
