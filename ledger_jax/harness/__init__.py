"""The closed loop: scenes, perception, ledger, step boundaries, planner and policy, for B episodes at once.

Device part (``device``: pure, single episode, ``vmap`` over the B slots at one edge, one ``jit``
per unit): ``fresh`` (a new episode in a slot), ``step`` (one 20 Hz control step: demonstration
robot or policy -> physics + live events + checks -> perception (``perception``: tracks, ledger)
-> step-boundary detection; waiting or finished slots are frozen), ``chunk`` (``step`` for all
slots, up to K control steps), ``begin`` (hand a step's subgoal to the policy), ``stop``.

Host part, between chunks only: ``scheduler`` (``TaskRunner``: continuous batching, the loop,
``run_task`` and its runner cache), ``planning`` (decisions sent to the planner asynchronously,
one batch per chunk; plans applied at the next chunk boundary), ``episodes`` (per-episode
book-keeping, the demonstration transcript, the episode record), ``video`` (MP4s and the
planner's annotated frame), ``timing`` (``RunTiming``).

The low-level policy is any ``policies.base.Policy`` (registry ``policies.POLICIES``): the loop
calls its ``init``/``begin``/``act`` on the device and ``before_chunk`` on the host.
"""
from ledger_jax.harness.scheduler import TaskRunner, keep_runners, run_task, warm_task
from ledger_jax.harness.timing import RunTiming, device_peak_bytes

__all__ = ["RunTiming", "TaskRunner", "device_peak_bytes", "keep_runners", "run_task", "warm_task"]
