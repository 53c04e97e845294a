"""Typed requests and results exchanged between the closed-loop harness and the planners (host code).

The harness builds one ``Decision`` per episode that reached a step boundary and
calls ``await planner.decide_batch(decisions)`` (or ``decide_batch_sync``); it
gets one ``PlanResult`` per decision, in the same order.

Decision loops (the paper's Table "Ablation of the decision loop"); what the
harness must do in each mode:

- ``once``: decide at the start of the episode only. Execute the returned steps
  in order, one per confirmed boundary, and never call the planner again; when
  the plan is exhausted the policy gets the empty subgoal.
- ``redecide``: decide at the start and after every confirmed step, executing
  only the first step of each plan. The prompt shows the completed steps but no
  carried plan (``build_prompt(..., remaining=None)``, rendered as
  "none: this is the first decision" at the start and "none: re-deciding from
  scratch" later).
- ``carry`` (default): as ``redecide``, and the prompt also shows the rest of
  the previous plan (``remaining=previous_plan[1:]``).

In every mode an accepted empty plan hands the rest of the episode to the
policy's own memory (the paper's empty subgoal): the harness stops asking. A
result with status ``invalid_plan`` or ``planner_error`` ends the episode as
failed with that reason; it is never executed.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

DECISION_LOOPS: Dict[str, str] = {
    "once": "plan at the start only; execute the steps in order, never re-decide",
    "redecide": "re-decide after every confirmed step; no carried plan in the prompt",
    "carry": "re-decide after every confirmed step and show the remaining plan (default)",
}
DEFAULT_DECISION_LOOP = "carry"

STATUS_OK = "ok"
STATUS_INVALID = "invalid_plan"
STATUS_ERROR = "planner_error"  # the backend gave no reply (network, auth, retries spent)
STATUSES = (STATUS_OK, STATUS_INVALID, STATUS_ERROR)


def check_decision_loop(mode: str) -> str:
    if mode not in DECISION_LOOPS:
        import difflib
        close = difflib.get_close_matches(mode, DECISION_LOOPS, n=1, cutoff=0.0)
        raise ValueError(f"decision_loop={mode!r} is not one of {sorted(DECISION_LOOPS)}; closest: {close[0]!r}")
    return mode


@dataclasses.dataclass(frozen=True)
class Step:
    """One planned step, from the planner to the policy. ``subgoal`` keeps its ``<>`` slots until
    the step is handed over (``ground``: the live positions of ``obj`` fill them); ``obj`` names the
    tracked id(s), comma separated for two-slot templates ("C,D"); ``event`` ends the step."""
    action: str
    obj: Optional[str]
    subgoal: str
    event: str

    @property
    def objs(self) -> Tuple[str, ...]:
        return tuple(o.strip() for o in self.obj.split(",")) if self.obj else ()

    def ground(self, positions_by_id: Mapping[str, Any]) -> "Step":
        """The step as the policy gets it: each ``<>`` of ``subgoal`` filled with its object's live
        ``<y, x>`` (rounded (pos[1], pos[0]) of the ledger's [x, y]); a step without slots as it is.
        ``ValueError`` when ``obj`` does not name one id per slot or an id has no live position."""
        n = self.subgoal.count("<>")
        if n == 0:
            return self
        ids = self.objs
        if len(ids) != n:
            raise ValueError(f"step {self.subgoal!r} has {n} slot(s) but obj={self.obj!r}")
        coords = []
        for o in ids:
            p = positions_by_id.get(o)
            if p is None:
                raise ValueError(f"no live position for obj {o!r} (positions known for {sorted(positions_by_id)})")
            coords.append((float(p[1]), float(p[0])))
        from envs import vocab
        return dataclasses.replace(self, subgoal=vocab.fill_coords(self.subgoal, coords))

    def to_json(self) -> dict:
        return {"action": self.action, "obj": self.obj, "subgoal": self.subgoal}


@dataclasses.dataclass(frozen=True)
class Completed:
    """A step the harness confirmed from proprioception at tick ``t`` (1-based, as the ledger)."""
    step: Step
    t: int


@dataclasses.dataclass
class Accounting:
    """Per-episode planner cost; the harness keeps one per episode and passes it in every Decision."""
    decisions: int = 0
    calls: int = 0          # requests sent to a backend (cache hits excluded)
    cache_hits: int = 0
    tokens_in: int = 0
    tokens_out: int = 0
    latency_s: float = 0.0  # summed wall time of this episode's backend calls
    invalid: int = 0        # replies rejected by the validator

    def add(self, r: "PlanResult") -> None:
        self.decisions += 1
        self.calls += r.calls
        self.cache_hits += r.cache_hits
        self.tokens_in += r.tokens_in
        self.tokens_out += r.tokens_out
        self.latency_s += r.latency_s
        self.invalid += len(r.errors)


@dataclasses.dataclass
class Decision:
    """One episode's request at a step boundary.

    prompt: the full text of ``build_prompt`` (the rule planners read only this).
    image: the annotated front frame, uint8 [H, W, 3], for multimodal backends.
    tracked_ids: ids the reply may reference (the ledger's object ids).
    gripper: the id held now, or None when the gripper is empty.
    oracle_steps: the task's ground-truth steps, used only by the ``oracle`` backend: ``Step``s, or
        ``{"subgoal": sentence, "obj": ids}`` dicts that the backend makes into ``Step``s.
    accounting: this episode's running cost; the planner adds each result to it."""
    episode_id: int
    prompt: str
    tracked_ids: Sequence[str]
    gripper: Optional[str] = None
    image: Optional[np.ndarray] = None
    oracle_steps: Optional[Sequence[Step]] = None
    accounting: Optional[Accounting] = None

    def __post_init__(self):
        if not isinstance(self.prompt, str) or not self.prompt.strip():
            raise ValueError(f"Decision.prompt must be a non-empty string (episode {self.episode_id})")
        self.tracked_ids = tuple(str(i) for i in self.tracked_ids)
        if self.gripper is not None and not isinstance(self.gripper, str):
            raise ValueError(f"Decision.gripper must be an id string or None, got {self.gripper!r}")
        if self.image is not None:
            img = np.asarray(self.image)
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"Decision.image must be uint8 [H, W, 3], got {img.dtype} {img.shape}")
            self.image = img


@dataclasses.dataclass
class PlanResult:
    """The planner's answer to one Decision."""
    episode_id: int
    status: str
    steps: List[Step]
    replies: List[str]
    errors: List[str]
    calls: int = 0
    cache_hits: int = 0
    tokens_in: int = 0
    tokens_out: int = 0
    latency_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK

    @property
    def deferred(self) -> bool:
        """An accepted empty plan: hand control to the policy's own memory."""
        return self.ok and not self.steps

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["steps"] = [s.to_json() for s in self.steps]
        return d
