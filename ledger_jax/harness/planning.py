"""# host: the planner side of the closed loop: asynchronous batched decisions between device chunks.

``request``: a decision for every episode waiting at its start (after its demonstration) or at a
confirmed boundary, built from the ledger (``perception.memory`` + ``build_prompt``), sent to
the planner in one ``decide_batch`` on a background asyncio loop (``AsyncPlanner``). ``apply``:
the plans that have arrived are applied at the next chunk boundary: the plan's first ``Step`` is
grounded in the live tracks (``Step.ground`` fills its ``<>``) and its subgoal, encoded
(``envs.tasks.subgoal.encode``), handed to the slot (``device.begin``). Decision loops: ``once`` pops the stored plan at each boundary, ``redecide``
asks again without the carried plan, ``carry`` shows it. An empty plan defers: the empty subgoal
for the rest of the episode. ``invalid_plan`` / ``planner_error`` end the episode as failed.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import hashlib
import threading
import jax
import jax.numpy as jnp
import numpy as np

from envs.tasks import base as TB
from envs.tasks import subgoal as sg
from envs.vocab import EVENTS, TEMPLATES
from ledger_jax.ledger.boundaries import gripper_now


class AsyncPlanner:
    """# host: the planner's asyncio loop on a background thread; ``submit`` returns a Future."""

    def __init__(self, planner):
        self.planner = planner
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="planner-loop", daemon=True)
        self.thread.start()

    def submit(self, decisions) -> concurrent.futures.Future:
        return asyncio.run_coroutine_threadsafe(self.planner.decide_batch(list(decisions)), self.loop)

    def close(self):
        """Cancel what is still pending, shut the loop's async generators and default executor down
        (as ``asyncio.run`` does: a thread finishing after ``loop.close`` would call into a closed
        loop), then stop the loop and its thread."""
        async def drain():
            pending = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in pending:
                t.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
            await self.loop.shutdown_asyncgens()
            await self.loop.shutdown_default_executor()
        if self.loop.is_running():
            try:
                asyncio.run_coroutine_threadsafe(drain(), self.loop).result(timeout=10)
            except Exception:   # a stuck executor thread: stop anyway (the thread is a daemon)
                pass
            self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)
        if not self.thread.is_alive():
            self.loop.close()


def done_future(value) -> concurrent.futures.Future:
    f = concurrent.futures.Future()
    f.set_result(value)
    return f


def index_future(fut: concurrent.futures.Future, j: int) -> concurrent.futures.Future:
    out = concurrent.futures.Future()

    def cb(f):
        try:
            out.set_result(f.result()[j])
        except Exception as e:  # noqa: BLE001
            out.set_exception(e)
    fut.add_done_callback(cb)
    return out


def wait_any(host, when=concurrent.futures.FIRST_COMPLETED, timeout: float = 1.0):
    """Wait for a pending plan (``when=ALL_COMPLETED``: for all of them)."""
    futs = [h.pending for h in host if h is not None and h.pending is not None]
    if futs:
        concurrent.futures.wait(futs, return_when=when, timeout=timeout)


def request(r, host, aplanner: AsyncPlanner, st) -> bool:
    """Start a decision for every waiting episode of runner ``r`` that has none in flight. True if any
    started. ``st``: (active, waiting, status) of every slot, on the host."""
    from ledger_jax.planner import Completed, Decision, build_prompt
    waiting = [i for i in range(r.B) if host[i] is not None and st[0][i] and st[1][i]
               and st[2][i] == TB.RUNNING and host[i].pending is None and host[i].end_reason is None]
    if not waiting:
        return False
    slots = r.slots
    view = jax.device_get((slots.trk, slots.s.obs.grasped, slots.boundary_t, slots.bnd.dropped, slots.bnd.regime))
    for i in waiting:
        host[i].refresh_tracks(jax.tree.map(lambda x: x[i], view[0]), r.perception)
    # A completed step is recorded once per boundary; a release step whose held object slipped
    # out before the release (boundaries: ``dropped``) did not complete and is not recorded.
    for i in waiting:
        h = host[i]
        if h.step is not None:
            if bool(view[3][i]):
                h.dropped_steps += 1
            else:
                h.completed.append(Completed(h.step, int(view[2][i])))
            h.step = None
    # Steps that need no planner call: a carried 'once' plan, or a deferral.
    decide = []
    for i in waiting:
        h = host[i]
        if h.deferred or (r.mode == "once" and h.decisions):
            h.pending = done_future(None)
        elif r.planner.never_grounds:          # planner 'none': defer at once, no ledger read, no prompt
            h.deferred = True
            h.decisions.append({"tick": int(view[0].t[i]), "status": "ok", "plan": []})
            h.pending = done_future(None)
        else:
            decide.append(i)
    if not decide:
        return True
    rests_events = r.perception.view(slots.trk)   # every slot's, in one call
    oracle = None
    if r.planner.needs_oracle:
        oracle = jax.device_get(r._jit_oracle(slots.ep, slots.s))
    decisions = []
    for i in decide:
        h = host[i]
        trk_i = jax.tree.map(lambda x: x[i], view[0])
        memory = r.perception.memory(trk_i, h.descriptions, h.transcript, jax.tree.map(lambda x: x[i], rests_events))
        if r.perception.by_slot:               # oracle perception: contact physics
            gripper = h.gripper(np.nonzero(view[1][i])[0])
        else:                                  # the aperture regime and the completed steps
            gripper = gripper_now(view[4][i], h.completed)
        letter = h.letter_of_slot()
        remaining = h.steps if r.mode == "carry" else None
        if not h.decisions:
            remaining = None
        prompt = build_prompt(memory, h.completed, remaining, gripper, h.instruction)
        oracle_steps = None
        if oracle is not None:        # the task oracle's next subgoal; the planner makes it a Step
            subgoal = jax.tree.map(lambda x: x[i], oracle[0])
            objs = [letter.get(int(o)) for o in oracle[1][i] if int(o) >= 0]
            oracle_steps = ([{"subgoal": sg.sentence(subgoal), "obj": ",".join(o for o in objs if o) or None}]
                            if int(subgoal.tid) >= 0 else [])
        d = Decision(episode_id=i, prompt=prompt, tracked_ids=h.letters, gripper=gripper,
                     oracle_steps=oracle_steps, accounting=h.accounting,
                     image=r.frames.annotated(slots.s, i, h, trk_i) if r.planner.wants_image else None)
        h.decisions.append({"tick": int(view[2][i]) if h.completed else int(trk_i.t),
                            "prompt_sha": hashlib.sha256(prompt.encode()).hexdigest()[:16]})
        decisions.append(d)
    fut = aplanner.submit(decisions)
    for j, i in enumerate(decide):
        host[i].pending = index_future(fut, j)
    return True


def apply(r, host) -> None:
    """Apply every plan that has arrived for runner ``r``: ground its first step in the live tracks
    and hand its subgoal to the slot; end the episodes whose plan is invalid (``r.stop``)."""
    ready = [i for i in range(r.B) if host[i] is not None and host[i].pending is not None
             and host[i].pending.done()]
    if not ready:
        return
    pos = np.asarray(jax.device_get(r.slots.trk.position))
    mask = np.zeros(r.B, bool)
    subgoals = {}                                # slot -> its step's subgoal, encoded (SubgoalArray, numpy)
    events = np.full(r.B, EVENTS.index("none"), np.int32)
    stop = np.zeros(r.B, bool)
    for i in ready:
        h = host[i]
        fut, h.pending = h.pending, None
        try:
            res = fut.result()
        except Exception as e:  # noqa: BLE001 - a planner crash ends this episode, not the sweep
            h.end_reason = "planner_error"
            h.decisions[-1].update({"status": "planner_error", "errors": [f"{type(e).__name__}: {e}"]})
            stop[i] = True
            continue
        if res is not None:                       # a planner call (None: carried 'once' plan / deferral)
            h.decisions[-1].update({"status": res.status, "reply": res.replies[-1] if res.replies else "",
                                    "replies": len(res.replies), "errors": res.errors,
                                    "plan": [s.to_json() for s in res.steps]})
            if not res.ok:
                h.end_reason = res.status
                stop[i] = True
                continue
            h.steps = list(res.steps)
            if not res.steps:
                h.deferred = True
        step = h.steps.pop(0) if (h.steps and not h.deferred) else None
        if step is None:
            h.deferred = True
            h.subgoal, event = "", "none"
        else:
            try:
                grounded = step.ground({l: pos[i, k] for k, l in enumerate(h.letters)})
                subgoals[i] = sg.encode(grounded.subgoal)
            except Exception as e:  # noqa: BLE001 - an unfillable step is an invalid plan
                h.end_reason = "invalid_plan"
                h.decisions[-1].setdefault("errors", []).append(f"fill: {e}")
                stop[i] = True
                continue
            h.step, h.subgoal, event = step, grounded.subgoal, step.event
        if res is not None or step is not None:
            h.decisions[-1].setdefault("subgoal", h.subgoal)
        mask[i] = True
        events[i] = EVENTS.index(event)
    if stop.any():
        r.stop(stop)
    oracle = oracle_slots(r, host, subgoals)
    if mask.any():
        batch = sg.empty_np(r.B)              # empty subgoals, then the grounded steps' rows
        leaves = jax.tree.leaves(batch)
        for i, subgoal in subgoals.items():
            for dst, src in zip(leaves, jax.tree.leaves(subgoal)):
                dst[i] = src
        r.slots = r._jit_begin(r.slots, jnp.asarray(mask), jax.tree.map(jnp.asarray, batch), jnp.asarray(events))
    if subgoals:
        target = np.asarray(jax.device_get(r._jit_target(r.slots.pol)))
        for i in subgoals:
            if "<" in host[i].step.subgoal:   # a step with a pixel: the object it landed on
                t = int(target[i])
                host[i].decisions[-1].update(target_slot=t if t >= 0 else None, oracle_slot=oracle.get(i))


def oracle_slots(r, host, subgoals) -> dict:
    """# host: for each slot about to be handed a grounded step, the object the task's oracle would
    act on now (its step's first object), when the oracle's step has the same action as the step
    handed over (else the two are not comparable and it is left out). The slots still wait, so
    their state is the one the decision was made on."""
    if not any("<" in host[i].step.subgoal for i in subgoals):
        return {}
    sub, objs = jax.device_get(r._jit_oracle(r.slots.ep, r.slots.s))
    out = {}
    for i in subgoals:
        tid = int(np.asarray(sub.tid)[i])
        if tid >= 0 and TEMPLATES[tid].action == host[i].step.action and int(objs[i][0]) >= 0:
            out[i] = int(objs[i][0])
    return out
