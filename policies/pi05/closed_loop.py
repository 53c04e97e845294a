"""Policy ``pi05`` in the closed loop: the Flax pi0.5 port behind the ``policies.base`` protocol.

One policy query per device chunk: the chunk length is ``EXECUTE`` = 16 control steps, the
executed part of the 20-step action chunk, so before every chunk (host, ``before_chunk``) all B
slots are rendered (front + wrist, 256x256, one jitted vmap of the JAX renderer) and the policy
is called once for all of them; during the chunk (device, ``act``) each slot executes actions
0..15 of its chunk. A slot that reaches a boundary mid-chunk freezes and gets a fresh chunk with
its next subgoal at the next chunk start.

Frame memory (the modulator's, ``Pi05Policy`` ``FrameMemory`` [B, capacity, ...], held here):
one front frame per chunk start per episode, demonstration included, so the memory's frames are
evenly spaced in time (every <= 16 control steps) and ``linspace(0, t, 32)`` samples the episode
uniformly. A frame enters only when its episode advanced since its last frame (a slot frozen
while waiting for a decision adds nothing). Demonstration-only chunks use ``add_frames`` (no
denoising); otherwise ``act`` encodes and appends the front frame of every slot, and rows that
must not grow are first shortened by one (``count - 1``): ``act`` then rewrites their newest
frame with the same frame (the state did not change), so the query reads every distinct frame
exactly once. A new episode in a slot (a new episode object in ``ChunkStart.episodes``) starts
with an empty memory row.

Several devices (``--devices N``): the slots are sharded over the episode mesh; the frame memory
is split the same way over the episode axis and the parameters are replicated on every device,
so the policy's jitted step (pure JAX, no callback) is partitioned by GSPMD along the batch:
each device encodes and denoises its own episodes. Actions then differ from a 1-device run by
float rounding only (~1e-6 measured on CPU, batch 8 over 2 devices).

Robot state given to the policy: the 7 arm joint positions and the gripper as the action's
convention (aperture 0..0.08 m mapped to -1 closed .. 1 open). Actions: absolute joint targets 7
+ gripper (``envs.controller.joint_action_to_ctrl``). Per-query keys come from (task, split,
seed, episode index) and the episode's clock, so results do not depend on batch or timing.
The scripted executor plays the demonstrations (``executor`` is None); pi05 gets no privileged
steps: an empty subgoal is the policy's own memory.
"""
from __future__ import annotations

import dataclasses
import functools
import zlib
from typing import Any, List, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.tasks import base as TB
from policies.base import ChunkStart, Policy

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


@functools.lru_cache(maxsize=None)
def _observe_fn(env):
    """One jitted vmap per env: front + wrist uint8[B,256,256,3], robot state f32[B,8], episode clock."""
    def one(s):
        r = env.renderer
        front = r.render(s.phys.xpos, s.phys.xquat, s.rgba, "front")[0]
        wrist = r.render(s.phys.xpos, s.phys.xquat, s.rgba, "wrist")[0]
        return front, wrist, robot_state(s.obs), s.task.demo_t + s.task.t
    return jax.jit(jax.vmap(one))


_mem_reset = jax.jit(lambda c, m: jnp.where(m, 0, c))
_mem_unpush = jax.jit(lambda c, m: jnp.where(m & (c > 0), c - 1, c))
_keys = jax.jit(jax.vmap(lambda s, i, t, k: jax.random.fold_in(jax.random.fold_in(
    jax.random.fold_in(jax.random.key(s), i), t), k), in_axes=(0, 0, 0, None)))
_set_chunks = jax.jit(lambda actions: PolState(chunk=actions.astype(jnp.float32),
                                               k=jnp.zeros(actions.shape[0], jnp.int32)))


def _shard(tree, mesh, replicated: bool = False):
    """# host: ``tree`` on ``mesh``: split along the episode axis (axis 0), or a full copy per device."""
    spec = jax.sharding.PartitionSpec() if replicated else jax.sharding.PartitionSpec(mesh.axis_names[0])
    sh = jax.sharding.NamedSharding(mesh, spec)
    return jax.tree.map(lambda x: jax.device_put(x, sh), tree)


class Pi05LoopPolicy(Policy):
    """Policy ``pi05``: a loaded ``Pi05Policy`` (``model``) and, once bound, one task's closed-loop state."""
    name = "pi05"
    early_exit = False        # a chunk is the executed part of the policy's action chunk
    reports_done = False      # boundaries from proprioception only (the policy has no end-of-step signal)
    exportable = False        # its programs close over the model's weights (ledger_jax.export_cache)

    def __init__(self, model, checkpoint: Optional[str] = None):
        from policies.pi05 import CHUNK, EXECUTE
        self.model, self.checkpoint = model, checkpoint
        self.CHUNK, self.chunk = CHUNK, EXECUTE
        self.env = self.mesh = None
        # introspection (tests, logs): queries, frames added per kind, last actions handed over
        self.stats = {"queries": 0, "chunks": 0, "demo_frames": 0, "rollout_frames": 0}
        self.last_actions = None
        self.mem = None

    def options(self):
        return (("checkpoint", self.checkpoint),)

    def bind(self, env, task, split, mesh) -> "Pi05LoopPolicy":
        cap = self.model.cfg.modulator.capacity
        need = frames_needed(task.demo_steps, self.chunk)
        if need > cap:
            raise ValueError(f"policy 'pi05': {task.name} episodes add up to {need} memory frames but the "
                             f"frame memory holds {cap} (ModulatorConfig.capacity; random:CONFIG,capacity=N)")
        out = Pi05LoopPolicy(self.model, self.checkpoint)
        out.env, out.mesh = env, mesh
        out.model = out._on_mesh(self.model)
        out.observe = _observe_fn(env)
        out._task_key = zlib.crc32(f"{task.name}/{split}".encode()) & 0x7FFFFFFF
        return out

    def _on_mesh(self, model):
        """# host: the model with its parameters replicated on every device of the episode mesh. One
        copy per (model, device count), shared by every task's runner (a 3B-parameter tree is not
        copied again per task). One device: the model as it is."""
        n = self.mesh.devices.size
        if n == 1:
            return model
        held = _PLACED.get(n)
        if held is None or held[0] is not model:
            held = _PLACED[n] = (model, dataclasses.replace(model, params=_shard(model.params, self.mesh, True)))
        return held[1]

    # ------------------------------------------------------------------ device (single episode)
    def init(self, ep, s) -> PolState:
        return PolState(chunk=jnp.zeros((self.CHUNK, 8), jnp.float32), k=jnp.int32(0))

    def begin(self, state: PolState, subgoal, s, ep) -> PolState:
        return state        # the subgoal reaches the model as text, at the next query (before_chunk)

    def act(self, state: PolState, s, ep):
        a = state.chunk[jnp.minimum(state.k, self.CHUNK - 1)]
        return a, state.replace(k=state.k + 1), jnp.bool_(True)

    # ------------------------------------------------------------------ host
    def _rows(self, episodes) -> None:
        """# host: new episodes in their slots: empty frame memory rows, per-episode keys."""
        B = len(episodes)
        if self.mem is None or self.mem.count.shape[0] != B:
            self.mem = _shard(self.model.init_memory(B), self.mesh)     # split over the episode axis
            self._seen: List[Any] = [None] * B
            self._last_tick = np.full(B, -1, np.int64)
            self._seed = np.zeros(B, np.int32)
            self._index = np.zeros(B, np.int32)
        new = np.array([h is not None and h is not self._seen[i] for i, h in enumerate(episodes)])
        if not new.any():
            return
        for i in np.nonzero(new)[0]:
            h = self._seen[i] = episodes[i]
            self._last_tick[i] = -1
            self._seed[i], self._index[i] = h.seed, h.index
        self.mem = self.mem._replace(count=_mem_reset(self.mem.count, jnp.asarray(new)))

    def before_chunk(self, pol: PolState, start: ChunkStart) -> PolState:
        """# host: render all slots, add the new front frames, query one action chunk for all slots."""
        self._rows(start.episodes)
        front, wrist, state, tick = self.observe(start.env_state)
        in_demo, tick = (np.asarray(x) for x in jax.device_get((start.env_state.task.in_demo, tick)))
        live = start.live
        add = live & (tick != self._last_tick)
        act = live & ~start.waiting & ~in_demo
        self.stats["chunks"] += 1
        if act.any():
            self.mem = self.mem._replace(count=_mem_unpush(self.mem.count, jnp.asarray(~add)))
            keys = _keys(jnp.asarray(self._seed), jnp.asarray(self._index), jnp.asarray(tick, jnp.int32),
                         self._task_key)
            instr = [h.instruction if h is not None else "" for h in start.episodes]
            subs = [h.subgoal if h is not None else "" for h in start.episodes]
            actions, self.mem = self.model.act(self.mem, front, wrist, np.asarray(state), instr, subs, keys)
            self.stats["queries"] += 1
            self.last_actions = actions
            pol = _set_chunks(jnp.asarray(actions[:, :self.CHUNK]))
        elif add.any():
            self.mem = self.model.add_frames(self.mem, np.asarray(front)[:, None], add[:, None])
        self.stats["demo_frames"] += int((add & in_demo).sum())
        self.stats["rollout_frames"] += int((add & ~in_demo).sum())
        self._last_tick = np.where(add, tick, self._last_tick)
        return pol
