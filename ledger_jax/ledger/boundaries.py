"""Step completion from proprioception: grasp, release, press, arrive.

Inputs per control step: the gripper aperture (any unit, e.g. the summed finger joint
positions in metres) and the tool-centre point position (world metres, z up).

- The aperture is normalised by the maximum observed so far (floored by
  ``min_max_aperture``) and read as one of three regimes: shut (< ``shut_below``),
  open (> ``open_above``) or hold (in between). A regime change is confirmed only after
  the candidate regime persists ``persist`` consecutive steps; hold needs
  ``persist_hold`` steps (longer) *and* the aperture no longer moving (change per step
  <= ``hold_still``: the fingers are blocked by an object), because a gripper closing on
  nothing passes through the hold band on its way to shut.
- grasp = entering hold; release = hold -> open. A step awaiting a release whose fingers
  go hold -> shut first lost its object on the way (it slipped out): ``dropped`` is set, and
  that step did not do what it was for even if its boundary is confirmed later (the opening of
  an empty gripper is no release).
- press = a reach and retreat of the arm with the gripper shut: the TCP descends (vertical
  speed below -``press_speed``) by at least ``press_depth`` in total, and within
  ``press_window`` steps of its last descending step it rises (vertical speed above
  ``press_speed``) for ``press_persist`` consecutive steps. A descent followed by a long
  pause is a move, not a press.
- arrive = the arm settles after moving: TCP speed above ``move_speed`` at some point,
  then below ``settle_speed`` for ``settle_persist`` consecutive steps.

Event codes follow ``envs.vocab.EVENTS`` (grasp 0, release 1, press 2, arrive 3, none 4;
"none" never fires). A planned step states its terminating event (:func:`begin_step`);
the state's ``done``/``done_t`` report when it happened.

Single-episode pure functions over :class:`BoundaryState`; batch with ``vmap``.

GRIPPER NOW for the planner comes from the same regimes (:func:`gripper_now`, host): the
hold regime means an object is held, and which one is the object of the last confirmed
pick with no confirmed release after it (proprioception and the execution log; no
contact physics, no object identity from the simulator).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from envs.vocab import EVENTS

GRASP, RELEASE, PRESS, ARRIVE, NONE = (EVENTS.index(k) for k in ("grasp", "release", "press", "arrive", "none"))
N_EVENTS = 4                                   # events that can fire (none excluded)
SHUT, HOLD, OPEN = 0, 1, 2                     # regimes
REGIMES = ("shut", "hold", "open")


@dataclasses.dataclass(frozen=True)
class BoundaryConfig:
    """Thresholds of the detector (static; hashable for jit)."""
    shut_below: float = 0.15
    open_above: float = 0.85
    hold_still: float = 0.03          # max |change| of normalised aperture per step in hold
    persist: int = 2
    persist_hold: int = 3
    min_max_aperture: float = 0.0
    press_depth: float = 0.02         # m
    press_speed: float = 0.03         # m/s
    press_window: int = 6             # steps from the last descending step to the retreat
    press_persist: int = 2
    move_speed: float = 0.05          # m/s
    settle_speed: float = 0.01        # m/s
    settle_persist: int = 3
    dt: float = 0.05                  # s per control step (20 Hz)

    def __post_init__(self):
        if not 0.0 < self.shut_below < self.open_above < 1.0:
            raise ValueError(f"shut_below/open_above: need 0 < shut_below < open_above < 1, got "
                             f"{self.shut_below}, {self.open_above}")
        for f in ("persist", "persist_hold", "press_persist", "settle_persist"):
            if getattr(self, f) < 1:
                raise ValueError(f"{f}: expected >= 1, got {getattr(self, f)}")
        if self.press_window < self.press_persist:
            raise ValueError(f"press_window: must be >= press_persist ({self.press_persist}), got {self.press_window}")
        if self.settle_speed >= self.move_speed:
            raise ValueError(f"settle_speed: must be below move_speed ({self.move_speed}), got {self.settle_speed}")


@struct.dataclass
class BoundaryState:
    t: jax.Array               # steps consumed
    max_ap: jax.Array          # running max of the raw aperture
    prev_a: jax.Array          # previous normalised aperture
    regime: jax.Array          # confirmed regime (SHUT/HOLD/OPEN)
    cand: jax.Array            # candidate regime and its run length
    cand_n: jax.Array
    prev_tcp: jax.Array        # float[3]
    depth: jax.Array           # descended so far in the current reach (m)
    down_t: jax.Array          # last descending step
    rise_n: jax.Array
    moved: jax.Array
    settle_n: jax.Array
    awaited: jax.Array         # event code the current step waits for (NONE: nothing)
    step_start: jax.Array
    done: jax.Array
    done_t: jax.Array
    dropped: jax.Array         # bool: awaiting a release, the held object was lost (hold -> shut) first


def _raw_regime(cfg, a):
    return jnp.where(a < cfg.shut_below, SHUT, jnp.where(a > cfg.open_above, OPEN, HOLD)).astype(jnp.int32)


def boundary_init(cfg: BoundaryConfig, aperture, tcp) -> BoundaryState:
    """State after the first sample (which fires no event)."""
    aperture = jnp.asarray(aperture, jnp.float32)
    tcp = jnp.asarray(tcp, jnp.float32)
    max_ap = jnp.maximum(aperture, cfg.min_max_aperture)
    a = aperture / jnp.maximum(max_ap, 1e-9)
    r = _raw_regime(cfg, a)
    i0 = jnp.zeros((), jnp.int32)
    return BoundaryState(t=jnp.ones((), jnp.int32), max_ap=max_ap, prev_a=a, regime=r, cand=r, cand_n=i0,
                         prev_tcp=tcp, depth=jnp.zeros((), jnp.float32), down_t=jnp.full((), -10 ** 6, jnp.int32),
                         rise_n=i0, moved=jnp.zeros((), bool),
                         settle_n=i0, awaited=jnp.full((), NONE, jnp.int32), step_start=i0,
                         done=jnp.zeros((), bool), done_t=jnp.full((), -1, jnp.int32),
                         dropped=jnp.zeros((), bool))


def begin_step(state: BoundaryState, event) -> BoundaryState:
    """Start a planned step that ends with ``event`` (code, see ``EVENTS``)."""
    return state.replace(awaited=jnp.asarray(event, jnp.int32), step_start=state.t,
                         done=jnp.zeros((), bool), done_t=jnp.full((), -1, jnp.int32),
                         moved=jnp.zeros((), bool), settle_n=jnp.zeros((), jnp.int32), dropped=jnp.zeros((), bool))


def boundary_step(cfg: BoundaryConfig, state: BoundaryState, aperture, tcp):
    """Consume one control step. Returns (state, fired bool[4] over grasp/release/press/arrive).

    The sample consumed here has index ``state.t`` (0-based over the whole trace)."""
    aperture = jnp.asarray(aperture, jnp.float32)
    tcp = jnp.asarray(tcp, jnp.float32)
    max_ap = jnp.maximum(state.max_ap, aperture)
    a = aperture / jnp.maximum(max_ap, 1e-9)
    raw = _raw_regime(cfg, a)
    cand_n = jnp.where(raw == state.cand, state.cand_n + 1, 1)
    still = jnp.abs(a - state.prev_a) <= cfg.hold_still
    ok = jnp.where(raw == HOLD, (cand_n >= cfg.persist_hold) & still, cand_n >= cfg.persist)
    confirm = (raw != state.regime) & ok
    regime = jnp.where(confirm, raw, state.regime)
    grasp = confirm & (raw == HOLD)
    release = confirm & (raw == OPEN) & (state.regime == HOLD)
    lost = confirm & (raw == SHUT) & (state.regime == HOLD)

    # press: reach and retreat with the gripper shut
    vz = (tcp[2] - state.prev_tcp[2]) / cfg.dt
    shut = regime == SHUT
    down = shut & (vz < -cfg.press_speed)
    fresh = shut & (state.t - state.down_t <= cfg.press_window)
    depth = jnp.where(down, jnp.where(fresh, state.depth, 0.0) - vz * cfg.dt, jnp.where(fresh, state.depth, 0.0))
    down_t = jnp.where(down, state.t, state.down_t)
    up = fresh & ~down & (vz > cfg.press_speed) & (depth >= cfg.press_depth)
    rise_n = jnp.where(up, state.rise_n + 1, 0)
    press = rise_n >= cfg.press_persist
    depth = jnp.where(press, 0.0, depth)
    rise_n = jnp.where(press, 0, rise_n)

    # arrive: settles after moving
    speed = jnp.linalg.norm(tcp - state.prev_tcp) / cfg.dt
    moved = state.moved | (speed > cfg.move_speed)
    settle_n = jnp.where(speed < cfg.settle_speed, state.settle_n + 1, 0)
    arrive = moved & (settle_n >= cfg.settle_persist)
    moved = moved & ~arrive

    fired = jnp.stack([grasp, release, press, arrive])
    hit = (state.awaited < N_EVENTS) & fired[jnp.minimum(state.awaited, N_EVENTS - 1)] & ~state.done
    new = BoundaryState(t=state.t + 1, max_ap=max_ap, prev_a=a, regime=regime, cand=raw, cand_n=cand_n,
                        prev_tcp=tcp, depth=depth, down_t=down_t, rise_n=rise_n, moved=moved,
                        settle_n=settle_n, awaited=state.awaited, step_start=state.step_start,
                        done=state.done | hit, done_t=jnp.where(hit, state.t, state.done_t),
                        dropped=state.dropped | (lost & (state.awaited == RELEASE) & ~state.done))
    return new, fired


def detect_events(cfg: BoundaryConfig, aperture, tcp):
    """Whole-trace form: aperture float[T], tcp float[T, 3] -> fired bool[T, 4] (row 0 is
    all False), by scanning :func:`boundary_step`; vmap for batches."""
    aperture = jnp.asarray(aperture, jnp.float32)
    tcp = jnp.asarray(tcp, jnp.float32)
    if aperture.ndim != 1 or tcp.shape != aperture.shape + (3,):
        raise ValueError(f"aperture/tcp: expected float[T] and float[T, 3], got {aperture.shape} and {tcp.shape}")
    s0 = boundary_init(cfg, aperture[0], tcp[0])
    _, fired = jax.lax.scan(lambda s, x: boundary_step(cfg, s, *x), s0, (aperture[1:], tcp[1:]))
    return jnp.concatenate([jnp.zeros((1, N_EVENTS), bool), fired], axis=0)


def event_ticks(fired) -> dict:
    """# host: {event name: [0-based steps]} from a fired bool[T, 4] array."""
    import numpy as np
    fired = np.asarray(fired)
    return {EVENTS[k]: [int(t) for t in np.flatnonzero(fired[:, k])] for k in range(N_EVENTS)}


RELEASING_ACTIONS = ("place", "put down", "insert")     # steps that end with the held object let go


def gripper_now(regime, completed):
    """# host: the GRIPPER NOW letter from proprioception: None (empty) unless the confirmed regime
    is hold; then the object of the last completed pick when no releasing step (``RELEASING_ACTIONS``)
    completed after it, else None (something is held that no completed step names).

    ``regime``: ``BoundaryState.regime`` of one episode (SHUT/HOLD/OPEN); ``completed``: the
    episode's completed steps in order (objects with ``.step.action`` and ``.step.objs``, as
    ``ledger_jax.planner.Completed``)."""
    if int(regime) != HOLD:
        return None
    for c in reversed(list(completed)):
        if c.step.action in RELEASING_ACTIONS:
            return None
        if c.step.action == "pick":
            return c.step.objs[0] if c.step.objs else None
    return None
