"""The low-level policy protocol: what the closed loop (``ledger_jax.harness``) drives.

``policies.make_policy(name, **options)`` loads a policy once (weights, options);
``policy.bind(env, task, split, mesh)`` gives the copy that drives one task's episodes. A
bound policy has four parts, two on the device and two on the host:

device (one episode, pure; the harness vmaps them over its slots and jits them into its programs)
  ``init(ep, s) -> state``                     the policy's state for a new episode
  ``begin(state, subgoal, s, ep) -> state``    hand over one plan step's subgoal (an
                                               ``envs.tasks.subgoal.SubgoalArray``; the empty
                                               subgoal: no grounding, the policy's own memory)
  ``act(state, s, ep) -> (action f32[8], state, done)``
                                               one control step; ``done``: the policy's own
                                               end-of-step signal (True when it has none)
host (between device chunks)
  ``before_chunk(pol, start: ChunkStart) -> pol``  before every chunk; ``pol`` is the batched
                                               device state of every slot (a learned policy
                                               renders the slots and queries its action chunk here)

and three read-outs for the records: ``privileged_steps(state) -> int32`` (steps the task's
privileged expert issued for this episode: such an episode is assisted), ``target_slot(state)
-> int32`` (the object slot the current step's first ``<y, x>`` landed on, -1 when the policy does
not resolve pixels to objects: a decision's identity error is checked on it) and, on the host,
``weights() -> dict`` (where the policy's weights came from, the record's ``checkpoint``: path,
step, model and training config; empty for a policy without weights).

``with_on_defer(on_defer) -> Policy`` (host): the policy with the run's deferral (``hold``: an empty
subgoal leaves the policy to its own memory; ``oracle``: the task's privileged expert runs it,
which only a policy that has one, the scripted executor, can do).

Static attributes the harness reads: ``name``; ``chunk`` (control steps per device chunk the
policy needs, None: the sweep's ``chunk``); ``early_exit`` (a chunk may end as soon as some of
its slots stop; off for a policy whose chunk is its own action chunk); ``reports_done`` (``done``
is a real end-of-step signal, so a boundary is confirmed a fixed number of steps after it even
when the awaited event never fires); ``exportable`` (its programs may go to the traced-program
cache: false when they close over large constants such as weights); ``executor`` (the scripted
``Executor`` when the policy is one: it then plays a task's demonstration with its own state, so
the robot carries over from the demonstration to the rollout; None: the harness plays
demonstrations with an executor of its own). ``key`` covers all of these and the policy's
options: two bound policies of equal ``key`` trace the same device programs.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np


@dataclasses.dataclass(frozen=True)
class ChunkStart:
    """# host: what ``before_chunk`` sees: the slots as the next device chunk starts."""
    env_state: Any                 # batched envs.tasks.env.EnvState [B, ...] (device arrays)
    live: np.ndarray               # bool[B]: the slot holds a running episode
    waiting: np.ndarray            # bool[B]: frozen until a decision is applied (does not step this chunk)
    episodes: Sequence[Any]        # per slot: the harness's episode (``seed``, ``index``, ``instruction``,
                                   # ``subgoal``: the sentence handed over, '' none), or None; a new
                                   # object for every episode that enters the slot


def unkeyed(default=None):
    """A dataclass field left out of ``Policy.key`` (a bound part: the env, an executor, weights)."""
    return dataclasses.field(default=default, compare=False, repr=False, metadata={"unkeyed": True})


class Policy:
    """Base of the registered policies: the defaults of the protocol (module docstring)."""
    name = "policy"
    chunk: Optional[int] = None
    early_exit = True
    reports_done = True
    exportable = True
    executor = None

    def weights(self) -> Dict[str, Any]:
        """# host: where the weights came from (the episode record's ``checkpoint``); none here."""
        return {}

    def options(self) -> Tuple[Tuple[str, Any], ...]:
        """What the policy was built with (a dataclass's fields, ``unkeyed`` ones left out)."""
        if not dataclasses.is_dataclass(self):
            return ()
        return tuple((f.name, getattr(self, f.name)) for f in dataclasses.fields(self)
                     if not f.metadata.get("unkeyed"))

    @property
    def key(self) -> Tuple[Any, ...]:
        """Everything that shapes the closed loop's device programs for this policy (runner cache
        and traced-program cache keys)."""
        t = type(self)
        return (f"{t.__module__}.{t.__qualname__}", self.name, self.chunk, self.early_exit, self.reports_done,
                self.exportable, self.options())

    def bind(self, env, task, split: str, mesh) -> "Policy":
        raise NotImplementedError

    def privileged_steps(self, state):
        import jax.numpy as jnp
        return jnp.int32(0)

    def target_slot(self, state):
        import jax.numpy as jnp
        return jnp.int32(-1)

    def with_on_defer(self, on_defer: str) -> "Policy":
        if on_defer != "hold":
            raise ValueError(f"on_defer: policy {self.name!r} has no privileged expert to run on an empty subgoal "
                             f"(got {on_defer!r}); use 'hold'")
        return self

    def before_chunk(self, pol, start: ChunkStart):
        """# host: the batched policy state the next chunk runs with (unchanged by default)."""
        return pol
