"""``Pi05Runner``: the closed loop driven by the Flax pi0.5 port (policy ``pi05``).

One policy query per device chunk: the chunk length is forced to ``EXECUTE`` = 16 control steps,
the executed part of the 20-step action chunk, so before every chunk (host, ``_before_chunk``)
all B slots are rendered (front + wrist, 256x256, one jitted vmap of the JAX renderer) and the
policy is called once for all of them; during the chunk (device, ``_policy_act``) each slot
executes actions 0..15 of its chunk. A slot that reaches a boundary mid-chunk freezes and gets a
fresh chunk with its next subgoal at the next chunk start.

Frame memory (the modulator's, ``Pi05Policy`` ``FrameMemory`` [B, capacity, ...], held here):
one front frame per chunk start per episode, demonstration included, so the memory's frames are
evenly spaced in time (every <= 16 control steps) and ``linspace(0, t, 32)`` samples the episode
uniformly. A frame enters only when its episode advanced since its last frame (a slot frozen
while waiting for a decision adds nothing). Demonstration-only chunks use ``add_frames`` (no
denoising); otherwise ``act`` encodes and appends the front frame of every slot, and rows that
must not grow are first shortened by one (``count - 1``): ``act`` then rewrites their newest
frame with the same frame (the state did not change), so the query reads every distinct frame
exactly once.

Several devices (``--devices N``): the slots are sharded as in ``TaskRunner``; the policy's frame
memory is split the same way over the episode axis and its parameters are replicated on every
device, so the policy's jitted step (pure JAX, no callback) is partitioned by GSPMD along the
batch: each device encodes and denoises its own episodes. Actions then differ from a 1-device
run by float rounding only (~1e-6 measured on CPU, batch 8 over 2 devices).

Robot state given to the policy: the 7 arm joint positions and the gripper as the action's
convention (aperture 0..0.08 m mapped to -1 closed .. 1 open). Actions: absolute joint targets 7
+ gripper (``envs.controller.joint_action_to_ctrl``). Per-query keys come from (task, split,
seed, episode index) and the episode's clock, so results do not depend on batch or timing.
The scripted executor stays the demonstration robot; its privileged-expert counter is zeroed
(pi05 gets no privileged steps: an empty subgoal is the policy's own memory).
"""
from __future__ import annotations

import dataclasses
import zlib
from typing import Any, List, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.tasks import base as TB
from ledger_jax import sharding as SH
from ledger_jax.harness import TaskRunner, _jit

GRIP_MAX = 0.08          # m, summed finger aperture fully open (Obs.grip)
_PLACED: dict = {}       # device count -> (model, model with parameters replicated on that many devices)


@struct.dataclass
class PolState:
    """Per-slot policy state (device): the current action chunk and the next action's index."""
    chunk: jax.Array      # f32[CHUNK, 8]
    k: jax.Array          # int32


def robot_state(obs) -> jax.Array:
    """f32[8]: 7 joint positions + gripper in [-1 closed, 1 open] (the action's convention)."""
    g = jnp.clip(obs.grip / GRIP_MAX, 0.0, 1.0) * 2.0 - 1.0
    return jnp.concatenate([obs.q.astype(jnp.float32), g[None].astype(jnp.float32)])


def frames_needed(demo_steps: int, chunk: int) -> int:
    """Frames an episode can add: one per chunk start over the demonstration and the rollout."""
    return -(-demo_steps // chunk) + -(-TB.EPISODE_LIMIT // chunk) + 2


class Pi05Runner(TaskRunner):
    """``TaskRunner`` whose rollout actions come from ``Pi05Policy`` (``policy.options["model"]``)."""

    exec_fallback = False     # boundaries from proprioception only (the policy has no step_done)
    exportable = False        # its programs close over the model's weights (ledger_jax.export_cache)
    early_exit = False        # a chunk is the executed part of the policy's action chunk

    def __init__(self, task, cfg, planner, policy, env=None):
        from policies.pi05 import CHUNK, EXECUTE
        self.model = self._model_of(policy)
        self.CHUNK, self.EXECUTE = CHUNK, EXECUTE
        cfg = dataclasses.replace(cfg, chunk=EXECUTE)
        cap = self.model.cfg.modulator.capacity
        need = frames_needed(task.demo_steps, EXECUTE)
        if need > cap:
            raise ValueError(f"policy 'pi05': {task.name} episodes add up to {need} memory frames but the "
                             f"frame memory holds {cap} (ModulatorConfig.capacity; random:CONFIG,capacity=N)")
        super().__init__(task, cfg, planner, policy, env=env)
        self.model = self._on_mesh(self.model)
        self._task_key = zlib.crc32(f"{task.name}/{cfg.split}".encode()) & 0x7FFFFFFF
        self._jit_obs = _jit(jax.vmap(self._observe_policy))
        self._jit_set = _jit(self._set_chunks, donate_argnums=0)
        self._jit_mem_reset = _jit(lambda c, m: jnp.where(m, 0, c))
        self._jit_mem_unpush = _jit(lambda c, m: jnp.where(m & (c > 0), c - 1, c))
        self._jit_keys = _jit(jax.vmap(lambda s, i, t, k: jax.random.fold_in(jax.random.fold_in(
            jax.random.fold_in(jax.random.key(s), i), t), k), in_axes=(0, 0, 0, None)))
        self.mem = None
        # introspection (tests, logs): queries, frames added per kind, last actions handed over
        self.stats = {"queries": 0, "chunks": 0, "demo_frames": 0, "rollout_frames": 0}
        self.last_actions = None

    @staticmethod
    def _model_of(policy):
        model = getattr(policy, "options", {}).get("model") if policy is not None else None
        if model is None:
            raise ValueError("policy 'pi05': no loaded model (build the spec with policies.make_policy('pi05', "
                             "checkpoint=...))")
        return model

    def _on_mesh(self, model):
        """# host: the model with its parameters replicated on every device of the episode mesh. One
        copy per (model, device count), shared by every task's runner (a 3B-parameter tree is not
        copied again per task). One device: the model as it is."""
        if self.n_dev == 1:
            return model
        held = _PLACED.get(self.n_dev)
        if held is None or held[0] is not model:
            held = _PLACED[self.n_dev] = (model, dataclasses.replace(model, params=SH.replicate(model.params, self.mesh)))
        return held[1]

    # ------------------------------------------------------------------ device (single episode)
    def _policy_fresh(self, ep, s):
        return PolState(chunk=jnp.zeros((self.CHUNK, 8), jnp.float32), k=jnp.int32(0))

    def _policy_act(self, sl, est, demo_action):
        pol = sl.pol
        a = pol.chunk[jnp.minimum(pol.k, self.CHUNK - 1)]
        return a, est.replace(n_privileged=jnp.zeros_like(est.n_privileged)), pol.replace(k=pol.k + 1), \
            jnp.bool_(True)

    def _observe_policy(self, s):
        """Front + wrist uint8[256,256,3], the robot state f32[8] and the episode clock."""
        r = self.env.renderer
        front = r.render(s.phys.xpos, s.phys.xquat, s.rgba, "front")[0]
        wrist = r.render(s.phys.xpos, s.phys.xquat, s.rgba, "wrist")[0]
        return front, wrist, robot_state(s.obs), s.task.demo_t + s.task.t

    def _set_chunks(self, slots, actions):
        pol = PolState(chunk=actions.astype(jnp.float32), k=jnp.zeros(actions.shape[0], jnp.int32))
        return slots.replace(pol=pol)

    # ------------------------------------------------------------------ host
    def run(self, queue, on_done, should_stop=None) -> None:
        """# host: as ``TaskRunner.run``; the model is re-read from the spec (runners are cached)."""
        self.model = self._on_mesh(self._model_of(self.policy))
        self.mem = None
        super().run(queue, on_done, should_stop)

    def _on_fill(self, idx: Sequence[int], host) -> None:
        """# host: new episodes in ``idx``: empty frame memory rows, no subgoal, per-episode keys."""
        B = self.B
        if self.mem is None or self.mem.count.shape[0] != B:
            self.mem = SH.put(self.model.init_memory(B), self.mesh)     # split over the episode axis
            self._sub: List[str] = [""] * B
            self._last_tick = np.full(B, -1, np.int64)
            self._seed = np.zeros(B, np.int32)
            self._index = np.zeros(B, np.int32)
        mask = np.zeros(B, bool)
        for i in idx:
            mask[i] = True
            self._sub[i] = ""
            self._last_tick[i] = -1
            self._seed[i], self._index[i] = host[i].seed, host[i].index
        self.mem = self.mem._replace(count=self._jit_mem_reset(self.mem.count, jnp.asarray(mask)))

    def _on_subgoal(self, i: int, sentence: str, host) -> None:
        self._sub[i] = sentence

    def _before_chunk(self, host) -> None:
        """# host: render all slots, add the new front frames, query one action chunk for all slots."""
        slots = self.slots
        front, wrist, state, tick = self._jit_obs(slots.s)
        st = jax.device_get((slots.active, slots.waiting, slots.s.task.status, slots.s.task.in_demo, tick))
        active, waiting, status, in_demo, tick = (np.asarray(x) for x in st)
        live = np.array([h is not None for h in host]) & active & (status == TB.RUNNING)
        add = live & (tick != self._last_tick)
        act = live & ~waiting & ~in_demo
        self.stats["chunks"] += 1
        if act.any():
            self.mem = self.mem._replace(count=self._jit_mem_unpush(self.mem.count, jnp.asarray(~add)))
            keys = self._jit_keys(jnp.asarray(self._seed), jnp.asarray(self._index),
                                  jnp.asarray(tick, jnp.int32), self._task_key)
            instr = [h.instruction if h is not None else "" for h in host]
            actions, self.mem = self.model.act(self.mem, front, wrist, np.asarray(state), instr, list(self._sub), keys)
            self.stats["queries"] += 1
            self.last_actions = actions
            self.slots = self._jit_set(self.slots, jnp.asarray(actions[:, :self.CHUNK]))
        elif add.any():
            self.mem = self.model.add_frames(self.mem, np.asarray(front)[:, None], add[:, None])
        self.stats["demo_frames"] += int((add & in_demo).sum())
        self.stats["rollout_frames"] += int((add & ~in_demo).sum())
        self._last_tick = np.where(add, tick, self._last_tick)
