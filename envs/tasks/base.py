"""Task framework: episodes, task state, observations, sub-checks, live-event helpers.

A task is a static Python object (scene, capacities, templates) plus pure single-episode
functions over pytrees; batching is ``jax.vmap`` at the edge (``policies.rollout``, the harness).

Episode identity
    An episode is fixed by (task, split, seed, index). Its key is
    ``fold_in(fold_in(fold_in(PRNGKey(seed), task_id), split_id), index)`` so the same
    episode comes out on either backend and at any batch size. The difficulty is a pure
    function of the index: within every block of 50 indices the first 26 are easy, the next
    12 medium, the last 12 hard (the RoboMME test split is exactly one block).

Per-episode data (``Episode``) are arrays with static shapes (capacity + masks), so one
compiled step serves every episode of a task. Host-side strings (the instruction, object
descriptions) are computed from a numpy copy of the episode (``jax.device_get``).

Status codes: 0 running, 1 success, 2 fail, 3 timeout, 4 error. ``reason`` indexes
``task.reasons`` (``BASE_REASONS`` followed by the task's own ``FAIL_REASONS``).

Success is an ordered list of sub-checks: ``task.progress`` reports whether the current
stage's condition holds this step (the stage then advances) and whether a failure check
fired; ``Task.check`` does the book-keeping (latched status, timeout, divergence).
"""
from __future__ import annotations

import dataclasses
import difflib
import zlib
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import vocab

# --------------------------------------------------------------------------- constants
SUITES = ("Counting", "Permanence", "Reference", "Imitation")
DIFFICULTIES = ("easy", "medium", "hard")
SPLITS = {"train": 100, "val": 50, "test": 50}
SPLIT_ID = {"train": 0, "val": 1, "test": 2}
EPISODE_LIMIT = 1300                 # non-demonstration control steps (docs/ROBOMME_TASKS.md)
DT = 0.05                            # s per control step (20 Hz)

RUNNING, SUCCESS, FAIL, TIMEOUT, ERROR = 0, 1, 2, 3, 4
STATUS_NAMES = ("running", "success", "fail", "timeout", "error")
BASE_REASONS = ("none", "success", "timeout", "diverged")
R_NONE, R_SUCCESS, R_TIMEOUT, R_DIVERGED = range(4)

# docs/ROBOMME_TASKS.md thresholds.
PICK_Z = 0.05                        # pick: object z > 0.05 m and grasped
PLACE_XY = 0.05                      # place onto: within 5 cm horizontally, released
LIFT_Z = 0.15                        # container lifted: z > 0.15 m
PRESS_DEPTH = 0.005                  # button pressed: depth > 5 mm
REST_TOL = 0.012                     # an object "rests" when its origin is this close to rest height

WORKSPACE_X = (-0.24, 0.10)          # reachable, camera-visible table area (world x)
WORKSPACE_Y = (-0.26, 0.26)

# Cube colours used by the tasks (names from envs.vocab.COLORS).
CUBE_COLORS = ("red", "green", "blue", "yellow", "purple", "orange")
COLOR_RGBA = {
    "red": (0.85, 0.12, 0.12, 1.0), "green": (0.12, 0.7, 0.2, 1.0), "blue": (0.12, 0.3, 0.9, 1.0),
    "yellow": (0.95, 0.85, 0.1, 1.0), "purple": (0.55, 0.2, 0.75, 1.0), "orange": (0.98, 0.5, 0.08, 1.0),
    "pink": (0.98, 0.55, 0.75, 1.0), "cyan": (0.1, 0.85, 0.9, 1.0), "white": (0.97, 0.97, 0.97, 1.0),
    "grey": (0.5, 0.5, 0.5, 1.0), "brown": (0.45, 0.28, 0.12, 1.0),
}
COLOR_TABLE = np.array([COLOR_RGBA[c] for c in vocab.COLORS], np.float32)   # [ncolors, 4]


def difficulty_of(index) -> Any:
    """Difficulty (0 easy, 1 medium, 2 hard) of episode ``index``: 26/12/12 per 50."""
    r = index % 50
    if isinstance(r, (int, np.integer)):
        return 0 if r < 26 else (1 if r < 38 else 2)
    return jnp.where(r < 26, 0, jnp.where(r < 38, 1, 2)).astype(jnp.int32)


def task_id(name: str) -> int:
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def episode_key(name: str, split: str, seed: int, index):
    """Per-episode PRNG key (independent of batch size and backend)."""
    if split not in SPLIT_ID:
        raise ValueError(f"split: unknown split {split!r} (valid: {', '.join(SPLIT_ID)})")
    k = jax.random.fold_in(jax.random.PRNGKey(seed), task_id(name))
    k = jax.random.fold_in(k, SPLIT_ID[split])
    return jax.random.fold_in(k, index)


def closest_first(name: str, valid: Sequence[str]) -> List[str]:
    """``valid`` ordered by similarity to ``name`` (for registry errors)."""
    return sorted(valid, key=lambda v: -difflib.SequenceMatcher(None, name.lower(), v.lower()).ratio())


# --------------------------------------------------------------------------- pytrees
@struct.dataclass
class Episode:
    """Everything that varies per episode (arrays, static shapes).

    obj_pos/obj_quat: initial pose of each object slot (parked when inactive).
    obj_color: index into ``vocab.COLORS`` (-1: the kind's default colour).
    p: task-specific arrays (targets, N, schedules), documented in each task."""
    key: jax.Array
    index: jax.Array
    difficulty: jax.Array
    obj_active: jax.Array      # bool[nobj]
    obj_pos: jax.Array         # f32[nobj, 3]
    obj_quat: jax.Array        # f32[nobj, 4]
    obj_color: jax.Array       # int32[nobj]
    geom_rgba: jax.Array       # f32[ngeom, 4] per-episode colours (for the renderer)
    n_stages: jax.Array        # int32: sub-checks to pass for success
    p: Dict[str, jax.Array]


@struct.dataclass
class TaskState:
    """Dynamic task book-keeping carried through the step.

    t: control steps since the rollout began (the demonstration is not counted),
    demo_t: control steps of the demonstration so far, in_demo: checks are off while True,
    stage: index of the next sub-check, m: task memory (press ticks, pick counts, ...)."""
    t: jax.Array
    demo_t: jax.Array
    in_demo: jax.Array
    stage: jax.Array
    status: jax.Array
    reason: jax.Array
    m: Dict[str, jax.Array]


@struct.dataclass
class Obs:
    """What the harness, the executor, the tracker and the checks read each control step.

    q: arm joints [7]; grip: finger aperture (sum of both finger joints, m, 0..0.08);
    tcp_pos/tcp_quat: tool-centre point (world, wxyz); obj_pos/obj_quat: every slot's pose
    (free bodies from qpos, fixed ones from mocap); obj_vel: linear velocity [nobj,3];
    grasped: bool[nobj] (object between the closed fingers, see ``grasped``); button_depth:
    press depth per button slot (m); mocap_pos: current mocap targets."""
    q: jax.Array
    grip: jax.Array
    tcp_pos: jax.Array
    tcp_quat: jax.Array
    obj_pos: jax.Array
    obj_quat: jax.Array
    obj_vel: jax.Array
    grasped: jax.Array
    button_depth: jax.Array
    t: jax.Array
    stage: jax.Array
    status: jax.Array
    reason: jax.Array


class Progress(NamedTuple):
    """One step of a task's sub-check sequence (returned by ``task.progress``)."""
    advance: jax.Array         # bool: the current stage's condition holds now
    fail: jax.Array            # bool: a failure check fired
    reason: jax.Array          # int32: reason code of the failure (index in task.reasons)
    m: Dict[str, jax.Array]    # updated task memory


class Live(NamedTuple):
    """Live events of one control step (returned by ``task.events``).

    wrench: [nobj, 6] world force+torque on each free object's body (PD tracking of scripted
    motions: reveals, swaps, lifts); mocap_pos: [nobj, 3] commanded position of each fixed
    object (ignored for free slots); rgba: per-geom colours (highlights)."""
    wrench: jax.Array
    mocap_pos: jax.Array
    rgba: jax.Array


@dataclasses.dataclass(frozen=True)
class Tracked:
    """An object the tracker may enumerate (host side)."""
    slot: int
    description: str


@dataclasses.dataclass(frozen=True)
class OracleSpec:
    """Host form of a ground-truth subgoal: template, slot values, target object slots."""
    template: vocab.Template
    slots: Dict[str, str]
    objs: Tuple[int, ...]


# --------------------------------------------------------------------------- checks
def rest_height(scene, obj):
    return jnp.asarray(scene.obj_rest_z)[obj]


def picked(obs: Obs, obj) -> jax.Array:
    """Pick: object z > 0.05 m (above its rest) and grasped."""
    return (obs.obj_pos[obj, 2] > PICK_Z) & obs.grasped[obj]


def lifted(obs: Obs, obj) -> jax.Array:
    """Container lifted: origin z > 0.15 m."""
    return obs.obj_pos[obj, 2] > LIFT_Z


def raised(obs: Obs, scene, obj, dz=0.03) -> jax.Array:
    """Grasped and raised more than ``dz`` above its rest height (any-container failure check)."""
    return obs.grasped[obj] & (obs.obj_pos[obj, 2] > rest_height(scene, obj) + dz)


def resting(obs: Obs, scene, obj) -> jax.Array:
    """Released and at rest height on the table (not grasped, not moving)."""
    z_ok = jnp.abs(obs.obj_pos[obj, 2] - rest_height(scene, obj)) < REST_TOL
    still = jnp.linalg.norm(obs.obj_vel[obj], axis=-1) < 0.05
    return z_ok & still & ~obs.grasped[obj]


def put_down(obs: Obs, scene, obj) -> jax.Array:
    """Put down: released, low (origin < 4.5 cm above rest, e.g. a container set down over
    the cube it hides may sit tilted on it) and still."""
    low = obs.obj_pos[obj, 2] < rest_height(scene, obj) + 0.045
    still = jnp.linalg.norm(obs.obj_vel[obj], axis=-1) < 0.05
    return low & still & ~obs.grasped[obj]


def near_xy(a, b, r=PLACE_XY) -> jax.Array:
    return jnp.linalg.norm(a[..., :2] - b[..., :2], axis=-1) < r


def placed_on(obs: Obs, scene, obj, target_xy) -> jax.Array:
    """Place onto: within 5 cm horizontally of ``target_xy`` and released (resting)."""
    return near_xy(obs.obj_pos[obj], target_xy) & resting(obs, scene, obj)


def pressed(obs: Obs, button_k) -> jax.Array:
    """Button ``button_k`` (index among the scene's buttons) pressed deeper than 5 mm."""
    return obs.button_depth[button_k] > PRESS_DEPTH


def grasped(finger_contact, grip) -> jax.Array:
    """Object slots held by the gripper: bool[nobj]. Both finger pads touch the object
    (physics contacts, the same on every backend) and the fingers stopped apart."""
    return finger_contact[:, 0] & finger_contact[:, 1] & (grip > 0.004)


# Height of each kind's grasp point above its origin (a container is held by its knob).
_GRASP_Z = {"cube": 0.0, "container": 0.078, "peg": 0.0}   # knob: pads 8 mm above the top plate


def grasp_height(kind: str) -> float:
    return _GRASP_Z.get(kind, 0.0)


# --------------------------------------------------------------------------- the task
class Task:
    """Base class of every task. Subclasses set the class attributes and implement the
    hooks; everything named ``# device`` must be jittable single-episode jnp code.

    Class attributes
      name, suite: registry key and RoboMME suite.
      spec: ``envs.scene.builder.SceneSpec`` capacities (one compiled model per task).
      demo_steps: static length of the demonstration scan (0: no demonstration).
      demo_plan_len: capacity of the demonstration robot's subgoal plan.
      FAIL_REASONS: names of the task's failure reasons (codes follow BASE_REASONS).

    Hooks
      sample(key, difficulty) -> Episode                       # device
      init_memory(ep) -> dict of arrays                        # device
      events(ep, ts, obs) -> Live                              # device (live events, demo too)
      progress(ep, ts, obs) -> Progress                        # device (sub-checks + failures)
      oracle(ep, ts, obs) -> SubgoalArray (obj slots set, no pixels yet)   # device
      demo_plan(ep) -> (SubgoalArray stacked [demo_plan_len], count)       # device
      demo_finished(ep, ts, obs) -> bool (live demo events done)          # device
      instruction(ep) -> str, tracked(ep) -> [Tracked]                     # host (numpy ep)
    """

    name: str = ""
    short: str = ""           # the column name in the paper's tables
    suite: str = ""
    spec: Any = None
    demo_steps: int = 0
    demo_plan_len: int = 1
    FAIL_REASONS: Tuple[str, ...] = ()

    def __init__(self):
        self._scene = None

    # ---- static data
    @property
    def scene(self):
        if self._scene is None:
            from envs.scene.builder import build_scene
            self._scene = build_scene(self.spec)
        return self._scene

    @property
    def capacity(self) -> Dict[str, int]:
        from envs.scene import objects
        return {k: getattr(self.spec, k) for k in objects.KINDS if getattr(self.spec, k)}

    @property
    def reasons(self) -> Tuple[str, ...]:
        return BASE_REASONS + tuple(self.FAIL_REASONS)

    def reason_code(self, name: str) -> int:
        if name not in self.reasons:
            raise ValueError(f"reason: {name!r} is not a reason of {self.name} (valid: {self.reasons})")
        return self.reasons.index(name)

    @property
    def has_demo(self) -> bool:
        return self.demo_steps > 0

    def slots(self, kind: str) -> np.ndarray:
        return self.scene.slots(kind)

    # ---- episodes
    def episode(self, split: str, seed: int, index) -> Episode:  # device (index may be traced)
        """The episode (task, split, seed, index); jit/vmap over ``index``."""
        if split not in SPLITS:
            raise ValueError(f"split: unknown split {split!r} (valid: {', '.join(SPLITS)})")
        if isinstance(index, (int, np.integer)) and not 0 <= index < SPLITS[split]:
            raise ValueError(f"index: {index} outside split {split!r} of {SPLITS[split]} episodes")
        key = episode_key(self.name, split, seed, index)
        return self.sample(key, difficulty_of(jnp.asarray(index, jnp.int32))).replace(
            index=jnp.asarray(index, jnp.int32))

    def new_episode(self, key, index, difficulty, active, pos, yaw, color, n_stages, p) -> Episode:  # device
        """Assemble an Episode: poses from (pos, yaw), colours into per-geom rgba."""
        from envs.tasks.geometry import yaw_quat
        scene = self.scene
        active = jnp.asarray(active, bool)
        pos = jnp.where(active[:, None], jnp.asarray(pos, jnp.float32), jnp.asarray(scene.park_pos))
        quat = jnp.where(active[:, None], yaw_quat(jnp.asarray(yaw, jnp.float32)),
                         jnp.array([1.0, 0, 0, 0], jnp.float32))
        color = jnp.asarray(color, jnp.int32)
        return Episode(key=key, index=jnp.asarray(index, jnp.int32), difficulty=jnp.asarray(difficulty, jnp.int32),
                       obj_active=active, obj_pos=pos, obj_quat=quat, obj_color=color,
                       geom_rgba=self.colour_geoms(color), n_stages=jnp.asarray(n_stages, jnp.int32), p=p)

    def colour_geoms(self, color) -> jax.Array:  # device
        """Per-geom rgba: each object's geoms take its colour (a button: its cap only)."""
        scene = self.scene
        rgba = jnp.asarray(scene.geom_rgba)
        for i in range(scene.nobj):
            geoms = scene.obj_geoms[i]
            if scene.obj_kind[i] == "button":
                geoms = np.array([g for g in geoms if "cap" in (scene.mj_model.geom(g).name or "")], np.int32)
            if scene.obj_kind[i] == "peg":
                geoms = geoms[:1]            # the two-tone peg keeps its second colour
            if len(geoms) == 0:
                continue
            c = jnp.asarray(COLOR_TABLE)[jnp.maximum(color[i], 0)]
            rgba = rgba.at[geoms].set(jnp.where(color[i] >= 0, c, rgba[geoms]))
        return rgba

    def init_state(self, ep: Episode, in_demo) -> TaskState:  # device
        z = jnp.int32(0)
        return TaskState(t=z, demo_t=z, in_demo=jnp.asarray(in_demo, bool), stage=z, status=z, reason=z,
                         m=self.init_memory(ep))

    # ---- the checks (book-keeping around task.progress)
    def check(self, ep: Episode, ts: TaskState, obs: Obs, diverged) -> TaskState:  # device
        """Advance the sub-check sequence one step; latch the status once decided."""
        pr = self.progress(ep, ts, obs)
        running = (ts.status == RUNNING) & ~ts.in_demo
        stage = jnp.where(running & pr.advance, ts.stage + 1, ts.stage)
        bad = diverged | ~jnp.all(jnp.isfinite(obs.obj_pos))
        success = stage >= ep.n_stages
        status = jnp.select([bad, pr.fail, success, ts.t >= EPISODE_LIMIT],
                            [ERROR, FAIL, SUCCESS, TIMEOUT], RUNNING)
        reason = jnp.select([bad, pr.fail, success, ts.t >= EPISODE_LIMIT],
                            [R_DIVERGED, pr.reason, R_SUCCESS, R_TIMEOUT], R_NONE)
        m = jax.tree.map(lambda new, old: jnp.where(running | ts.in_demo, new, old), pr.m, ts.m)
        return ts.replace(stage=stage, status=jnp.where(running, status, ts.status).astype(jnp.int32),
                          reason=jnp.where(running, reason, ts.reason).astype(jnp.int32), m=m)

    # ---- hooks (override)
    def sample(self, key, difficulty) -> Episode:
        raise NotImplementedError(f"{type(self).__name__}.sample")

    def init_memory(self, ep: Episode) -> Dict[str, jax.Array]:
        return {}

    def events(self, ep: Episode, ts: TaskState, obs: Obs) -> Live:
        return self.no_events(ep)

    def progress(self, ep: Episode, ts: TaskState, obs: Obs) -> Progress:
        raise NotImplementedError(f"{type(self).__name__}.progress")

    def oracle(self, ep: Episode, ts: TaskState, obs: Obs):
        raise NotImplementedError(f"{type(self).__name__}.oracle")

    def expert(self, ep: Episode, ts: TaskState, obs: Obs):
        """The subgoal the executor's privileged expert (an empty subgoal handed over) runs now; it
        is asked again each time a step completes, at the executor's pace, not at step boundaries.
        Default: the oracle. A task whose oracle defers (returns the empty subgoal) to have its
        timing kept by the task overrides this."""
        return self.oracle(ep, ts, obs)

    def demo_plan(self, ep: Episode):
        from envs.tasks import subgoal
        return subgoal.stack([subgoal.home()] * self.demo_plan_len), jnp.int32(0)

    def demo_finished(self, ep: Episode, ts: TaskState, obs: Obs) -> jax.Array:
        return jnp.bool_(True)

    def instruction(self, ep: Episode) -> str:  # host
        raise NotImplementedError(f"{type(self).__name__}.instruction")

    def tracked(self, ep: Episode) -> List[Tracked]:  # host
        """Default: every active cube, described by colour."""
        out = []
        for i in self.slots("cube"):
            if bool(ep.obj_active[i]):
                c = color_name(ep.obj_color[i])
                out.append(Tracked(int(i), f"{c} cube (small {c} cube)"))
        return out

    # ---- helpers for subclasses
    def no_events(self, ep: Episode) -> Live:  # device
        nobj = self.scene.nobj
        return Live(jnp.zeros((nobj, 6), jnp.float32), ep.obj_pos, ep.geom_rgba)

    def __repr__(self):
        return f"<Task {self.name} ({self.suite})>"


def color_name(idx) -> str:  # host
    i = int(idx)
    return vocab.COLORS[i] if i >= 0 else "grey"


NUMBER_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten")
