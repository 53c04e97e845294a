"""Step boundaries from proprioception on noisy synthetic traces (and a NumPy reference)."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ledger_jax.ledger.boundaries import (ARRIVE, GRASP, HOLD, NONE, PRESS, RELEASE, BoundaryConfig, begin_step,
                                          boundary_init, boundary_step, detect_events, gripper_now)

CFG = BoundaryConfig(move_speed=0.06, settle_speed=0.02)
MAX_AP = 0.08
TOL = 3


def synth_trace(seed, n_phases=14, ap_noise=4e-4, tcp_noise=1e-4):
    """A random but physically ordered sequence of phases with ground-truth events.

    Ground truth: grasp = first sample with the fingers settled on the object; release =
    first sample in the open regime; press = first sample of the retreat; arrive = first
    stopped sample after a motion."""
    rng = np.random.default_rng(seed)
    ap, tcp, gt = [MAX_AP], [np.array([0.3, 0.0, 0.25])], {k: [] for k in (GRASP, RELEASE, PRESS, ARRIVE)}
    state = "open"

    def hold(n):
        for _ in range(n):
            ap.append(ap[-1])
            tcp.append(tcp[-1].copy())

    def ramp(to, n):
        a0 = ap[-1]
        for k in range(1, n + 1):
            ap.append(a0 + (to - a0) * k / n)
            tcp.append(tcp[-1].copy())

    def move(delta, n):
        p0 = tcp[-1].copy()
        for k in range(1, n + 1):
            tcp.append(p0 + delta * k / n)
            ap.append(ap[-1])

    for _ in range(n_phases):
        options = {"open": ["move", "grasp", "close"], "hold": ["move", "release"],
                   "shut": ["move", "press", "open"]}[state]
        ph = rng.choice(options)
        if ph == "move":
            n = int(rng.integers(4, 12))
            d = rng.normal(0, 1, 3) * [1, 1, 0.3]
            d *= rng.uniform(0.1, 0.3) * n * CFG.dt / np.linalg.norm(d)     # 0.1-0.3 m/s
            move(d, n)
            gt[ARRIVE].append(len(ap))
            hold(int(rng.integers(8, 12)))              # a pause, so moves never read as presses
        elif ph == "grasp":
            w = rng.uniform(0.25, 0.65) * MAX_AP
            ramp(w, int(rng.integers(3, 7)))
            gt[GRASP].append(len(ap) - 1)
            hold(int(rng.integers(5, 9)))
            state = "hold"
        elif ph == "release":
            n = int(rng.integers(2, 6))
            a0 = ap[-1] / MAX_AP
            first_open = next(k for k in range(1, n + 1) if a0 + (1 - a0) * k / n > CFG.open_above)
            gt[RELEASE].append(len(ap) - 1 + first_open)
            ramp(MAX_AP, n)
            hold(int(rng.integers(4, 8)))
            state = "open"
        elif ph == "close":
            ramp(0.0, int(rng.integers(2, 5)))
            hold(int(rng.integers(4, 8)))
            state = "shut"
        elif ph == "open":
            ramp(MAX_AP, int(rng.integers(2, 5)))
            hold(int(rng.integers(4, 8)))
            state = "open"
        elif ph == "press":
            depth = rng.uniform(0.03, 0.07)
            n = int(rng.integers(4, 8))
            move(np.array([0, 0, -depth]), n)
            hold(1)                                     # at the bottom: the button goes down
            gt[PRESS].append(len(ap))
            move(np.array([0, 0, depth]), n)
            gt[ARRIVE].append(len(ap))
            hold(int(rng.integers(4, 8)))
    ap = np.asarray(ap) + rng.normal(0, ap_noise, len(ap))
    tcp = np.asarray(tcp) + rng.normal(0, tcp_noise, (len(ap), 3))
    return np.clip(ap, 0, None).astype(np.float32), tcp.astype(np.float32), gt


def ref_detect(cfg, ap, tcp):
    """NumPy reference of the detector (same state machine, plain loop, float64)."""
    T = len(ap)
    fired = np.zeros((T, 4), bool)
    max_ap = max(ap[0], cfg.min_max_aperture)
    prev_a = ap[0] / max_ap

    def raw_of(a):
        return 0 if a < cfg.shut_below else (2 if a > cfg.open_above else 1)

    r0 = raw_of(prev_a)
    regime, cand, cand_n = r0, r0, 0
    depth, down_t = 0.0, -10 ** 6
    rise_n, moved, settle_n, prev = 0, False, 0, tcp[0]
    for t in range(1, T):
        max_ap = max(max_ap, ap[t])
        a = ap[t] / max_ap
        raw = raw_of(a)
        cand_n = cand_n + 1 if raw == cand else 1
        still = abs(a - prev_a) <= cfg.hold_still
        cand, prev_a = raw, a
        ok = (cand_n >= cfg.persist_hold and still) if raw == 1 else cand_n >= cfg.persist
        if raw != regime and ok:
            fired[t, GRASP] = raw == 1
            fired[t, RELEASE] = raw == 2 and regime == 1
            regime = raw
        vz = (tcp[t, 2] - prev[2]) / cfg.dt
        shut = regime == 0
        down = shut and vz < -cfg.press_speed
        fresh = shut and t - down_t <= cfg.press_window
        depth = depth if fresh else 0.0
        if down:
            depth -= vz * cfg.dt
            down_t = t
        up = fresh and not down and vz > cfg.press_speed and depth >= cfg.press_depth
        rise_n = rise_n + 1 if up else 0
        if rise_n >= cfg.press_persist:
            fired[t, PRESS] = True
            depth, rise_n = 0.0, 0
        speed = np.linalg.norm(tcp[t] - prev) / cfg.dt
        prev = tcp[t]
        moved = moved or speed > cfg.move_speed
        settle_n = settle_n + 1 if speed < cfg.settle_speed else 0
        if moved and settle_n >= cfg.settle_persist:
            fired[t, ARRIVE] = True
            moved = False
    return fired


_detect = jax.jit(functools.partial(detect_events, CFG))


def match_events(fired, gt):
    """Every ground-truth event found within TOL steps after it, and nothing else."""
    for k, truth in gt.items():
        found = list(np.flatnonzero(fired[:, k]))
        assert len(found) == len(truth), (k, found, truth)
        for f, g in zip(found, truth):
            assert 0 <= f - g <= TOL, (k, f, g)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2 ** 31 - 1))
def test_synthetic_noisy_traces(seed):
    ap, tcp, gt = synth_trace(seed)
    fired = np.asarray(_detect(ap, tcp))
    match_events(fired, gt)
    np.testing.assert_array_equal(fired, ref_detect(CFG, ap.astype(np.float64), tcp.astype(np.float64)))


def test_closing_on_nothing_is_not_a_grasp():
    """Slow exponential closure through the hold band: the hold filter must reject it."""
    ap = np.concatenate([np.full(5, MAX_AP), MAX_AP * 0.7 ** np.arange(1, 20)]).astype(np.float32)
    tcp = np.tile([[0.3, 0.0, 0.2]], (len(ap), 1)).astype(np.float32)
    fired = np.asarray(_detect(ap, tcp))
    assert not fired.any()


def test_step_waits_for_its_event():
    """A pick step (grasp) ignores the arrival before the grasp and reports the grasp tick."""
    ap, tcp, gt = synth_trace(3)
    s = boundary_init(CFG, ap[0], tcp[0])
    s = begin_step(s, GRASP)
    step = jax.jit(functools.partial(boundary_step, CFG))
    for t in range(1, len(ap)):
        s, _ = step(s, ap[t], tcp[t])
    if gt[GRASP]:
        assert bool(s.done) and 0 <= int(s.done_t) - gt[GRASP][0] <= TOL
    else:
        assert not bool(s.done)
    s2 = begin_step(s, NONE)
    s2, _ = step(s2, ap[-1], tcp[-1])
    assert not bool(s2.done)


def test_bad_config_names_field():
    with pytest.raises(ValueError, match="shut_below"):
        BoundaryConfig(shut_below=0.9, open_above=0.5)
    with pytest.raises(ValueError, match="persist_hold"):
        BoundaryConfig(persist_hold=0)
    with pytest.raises(ValueError, match="aperture/tcp"):
        detect_events(CFG, np.zeros(5), np.zeros((5, 2)))


def test_batched_by_vmap():
    traces = [synth_trace(s) for s in (1, 2)]
    T = min(len(t[0]) for t in traces)
    ap = np.stack([t[0][:T] for t in traces])
    tcp = np.stack([t[1][:T] for t in traces])
    fired = np.asarray(jax.vmap(functools.partial(detect_events, CFG))(ap, tcp))
    for b in range(2):
        np.testing.assert_array_equal(fired[b], np.asarray(_detect(ap[b], tcp[b])))


# --- traces recorded from the simulator (tests/data/make_boundary_traces.py) -------------

TRACES = __import__("os").path.join(__import__("os").path.dirname(__file__), "data", "boundary_traces.npz")


def _runs(x):
    """[(value, start, end_exclusive)] of a bool array."""
    edges = np.flatnonzero(np.diff(x.astype(int))) + 1
    bounds = np.concatenate([[0], edges, [len(x)]])
    return [(bool(x[s]), int(s), int(e)) for s, e in zip(bounds[:-1], bounds[1:])]


def sim_truth(grasped, depth, k=10):
    """Physical events: finger contact with gaps shorter than k steps filled (contact
    chatter while carrying) and held runs shorter than k dropped; a grasp is a contact
    onset, a release its end; a press the deepest button tick of each press (where the
    retreat begins)."""
    g = grasped.astype(bool).copy()
    for v, s, e in _runs(g):
        if not v and s > 0 and e < len(g) and e - s < k:
            g[s:e] = True
    for v, s, e in _runs(g):
        if v and e - s < k:
            g[s:e] = False
    grasp = [s for v, s, e in _runs(g) if v and s > 0]
    release = [e for v, s, e in _runs(g) if v and e < len(g)]
    press = [s + int(np.argmax(depth[s:e])) for v, s, e in _runs(depth > 0.005) if v]
    return {GRASP: grasp, RELEASE: release, PRESS: press}


def test_simulator_traces_pick_place_press():
    data = np.load(TRACES)
    cfg = BoundaryConfig()
    n = {GRASP: 0, RELEASE: 0, PRESS: 0}
    for e in data["episodes"]:
        grip, tcp = data[f"grip_{e}"], data[f"tcp_{e}"]
        fired = np.asarray(jax.jit(functools.partial(detect_events, cfg))(grip, tcp))
        truth = sim_truth(data[f"grasped_{e}"], data[f"depth_{e}"])
        match_events(fired[:, :ARRIVE], truth)
        for k in truth:
            n[k] += len(truth[k])
    assert n[GRASP] >= 5 and n[RELEASE] >= 5 and n[PRESS] == len(data["episodes"])


def test_release_step_reports_a_dropped_object():
    """Holding (fingers blocked apart), the object slips out: the fingers shut, then open over
    the goal. No release fires and the step is ``dropped``; a real release leaves it False.
    (The aperture values are those of a BinFill cube that slipped out of the simulated gripper.)"""
    step = jax.jit(functools.partial(boundary_step, CFG))

    def run(ap):
        ap = np.asarray(ap, np.float32)
        tcp = np.tile([[0.0, 0.1, 0.15]], (len(ap), 1)).astype(np.float32)
        s = boundary_init(CFG, MAX_AP, tcp[0])
        s, _ = step(s, np.float32(0.037), tcp[0])
        for _ in range(4):
            s, _ = step(s, np.float32(0.037), tcp[0])
        s = begin_step(s, RELEASE)
        for a, p in zip(ap, tcp):
            s, _ = step(s, a, p)
        return s

    slip = [0.036, 0.030, 0.012, 0.002, 0.0, 0.0, 0.0, 0.0, 0.02, 0.05, 0.067, 0.08, 0.08, 0.08, 0.08]
    s = run(slip)
    assert bool(s.dropped) and not bool(s.done)
    s = run([0.037, 0.05, 0.073, 0.08, 0.08, 0.08, 0.08])
    assert bool(s.done) and not bool(s.dropped)
    s = begin_step(s, RELEASE)
    assert not bool(s.dropped)


def test_gripper_now_from_the_aperture_regime():
    """GRIPPER NOW from proprioception: on the simulator traces the confirmed regime is hold while
    the object is grasped (within the detector's confirmation delay), and the held letter is the last
    completed pick's while no release completed after it."""
    from ledger_jax.planner import Completed, Step
    data = np.load(TRACES)
    cfg = BoundaryConfig()
    step = jax.jit(functools.partial(boundary_step, cfg))
    agree = total = 0
    for e in data["episodes"]:
        grip, tcp, grasped = data[f"grip_{e}"], data[f"tcp_{e}"], data[f"grasped_{e}"].astype(bool)
        s = boundary_init(cfg, grip[0], tcp[0])
        held = []
        for a, p in zip(grip[1:], tcp[1:]):
            s, _ = step(s, a, p)
            held.append(int(s.regime) == HOLD)
        held, truth = np.asarray(held), grasped[1:]
        settled = np.ones_like(truth)               # a few steps after each change the detector may lag
        for k in np.flatnonzero(np.diff(truth.astype(int)) != 0):
            settled[k - 2:k + 8] = False
        agree += int(np.sum(held[settled] == truth[settled]))
        total += int(settled.sum())
    assert total > 500 and agree / total > 0.99, agree / total
    pick = Completed(Step("pick", "B", "pick up the red cube at <> for the first time", "grasp"), 30)
    place = Completed(Step("place", "D", "place the red cube onto the target at <>", "release"), 60)
    press = Completed(Step("press", "E", "press the button at <> to stop", "press"), 90)
    assert gripper_now(HOLD, [pick]) == "B"
    assert gripper_now(HOLD, [pick, press]) == "B"           # a press with the object in hand keeps it
    assert gripper_now(HOLD, [pick, place]) is None          # held, but no completed step names it
    assert gripper_now(HOLD - 1, [pick]) is None and gripper_now(HOLD + 1, [pick]) is None
    assert gripper_now(HOLD, []) is None
