"""SimTracker on scripted observation sequences: gate, covers, swaps, events, faults."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ledger_jax.ledger import stationary_intervals
from ledger_jax.ledger.tracker import (APPEARANCE_KINDS, FaultModel, HostGate, SegmentationTracker, SimTracker,
                                       TrackerConfig, TrackObs, describe, enumerate_tracks, masks_to_obs,
                                       tracker_view)

# entities: 0 background, 1-2 arm links, 3..7 object slots 0..4 (cubes 0-2, containers 3-4)
NOBJ, ARM = 5, (1, 2)
ENTITY_OBJ = np.array([-1, -1, -1, 0, 1, 2, 3, 4], np.int32)
IS_ARM = np.isin(np.arange(8), ARM)
ENT = lambda slot: 3 + slot
CFG = TrackerConfig(still_px=1.0, min_len=3, max_rests=6, max_events=3, near_px=12.0)
T = 90


def scenario():
    """Per-step scene truth: xy [T, nobj, 2], frac, occluder, appear; and the expected track facts.

    cube 0 hidden by the arm at 10-14; container 3 comes down over cube 1 at 20, slides to
    (200, 60) during 30-45 and is lifted off at 70 (cube 1 seen again, still at its place);
    cube 2 highlighted during 5-15 and recoloured from 50 on."""
    xy = np.zeros((T, NOBJ, 2), np.float32)
    xy[:, 0] = [40.0, 100.0]
    xy[:, 1] = [120.0, 90.0]
    xy[:, 2] = [180.0, 140.0]
    xy[:, 4] = [-50.0, -50.0]
    c3 = np.tile([[120.0, 60.0]], (T, 1))
    c3[18:20] = [120.0, 80.0]
    c3[20:30] = [120.0, 88.0]
    c3[30:46] = np.linspace([120.0, 88.0], [200.0, 60.0], 16)
    c3[46:70] = [200.0, 60.0]
    c3[70:] = [200.0, 20.0]
    xy[:, 3] = c3
    frac = np.ones((T, NOBJ), np.float32)
    frac[:, 4] = 0.0
    frac[:18, 3] = 0.0
    occ = np.full((T, NOBJ), -1, np.int32)
    frac[10:15, 0] = 0.05
    occ[10:15, 0] = ARM[1]
    frac[20:70, 1] = 0.0
    occ[20:70, 1] = ENT(3)
    appear = np.zeros((T, NOBJ, len(APPEARANCE_KINDS)), bool)
    appear[5:16, 2, 0] = True
    appear[50:, 2, 1] = True
    return TrackObs(xy=xy, frac=frac, occluder=occ, appear=appear)


def ref_track(obs, track_obj, cfg=CFG):
    """NumPy reference of the tracker rules (faults off): position, valid, covered_since per step.

    Hysteresis: a followed object is lost below ``lost_below``; a lost or covered one is found again
    at ``found_above``. A track lost because another object (not the arm) hides it is covered from
    then on and follows the object over it (``cover`` when that is an object, else the occluder).
    Re-check: a covered track follows whichever object is over it now, never the arm, keeping its
    covered_since (tests/test_tracker_cover.py)."""
    over_all = obs.occluder if getattr(obs, "cover", None) is None else obs.cover
    N = len(track_obj)
    follow = -np.ones(N, int)
    cov = -np.ones(N, int)
    lost = np.zeros(N, bool)
    pos = np.zeros((N, 2), np.float32)
    P, V, C = [], [], []
    for t in range(obs.xy.shape[0]):
        valid = np.zeros(N, bool)
        for i, o in enumerate(track_obj):
            if o < 0:
                continue
            th = cfg.found_above if (lost[i] or follow[i] >= 0) else cfg.lost_below
            e_over = over_all[t, o]
            over = ENTITY_OBJ[e_over] if e_over >= 0 else -1
            over_ok = over >= 0 and over != o
            if obs.frac[t, o] >= th:
                follow[i], cov[i] = -1, -1
            elif follow[i] < 0:
                e = obs.occluder[t, o]
                if e >= 0 and not IS_ARM[e] and ENTITY_OBJ[e] >= 0:
                    follow[i], cov[i] = (over if over_ok else ENTITY_OBJ[e]), t
            elif over_ok and over != follow[i]:
                follow[i] = over
            valid[i] = obs.frac[t, o] >= th or follow[i] >= 0
            lost[i] = not valid[i]
            if valid[i]:
                pos[i] = obs.xy[t, follow[i] if follow[i] >= 0 else o]
        P.append(pos.copy())
        V.append(valid)
        C.append(cov.copy())
    return np.array(P), np.array(V), np.array(C)


_RUNNERS = {}


def run(tracker, obs, track_obj, key=0):
    """Scan the tracker over a sequence; one compile per (config, gate)."""
    k = (tracker.cfg, id(tracker.gate) if tracker.gate is not None else None)
    if k not in _RUNNERS:
        def go(track_obj, key, xs):
            def body(s, o):
                s = tracker.step(s, o)
                return s, (s.position, s.visible, s.covered_since)
            return jax.lax.scan(body, tracker.init(track_obj, key), xs)
        _RUNNERS[k] = jax.jit(go)
    return _RUNNERS[k](jnp.asarray(track_obj, jnp.int32), jax.random.PRNGKey(key),
                       jax.tree_util.tree_map(jnp.asarray, obs))


def test_enumeration_first_frame():
    obs = scenario()
    track_obj = np.asarray(enumerate_tracks(np.array([1, 1, 1, 0, 0], bool), obs.frac[0], 4, CFG.found_above))
    np.testing.assert_array_equal(track_obj, [0, 1, 2, -1])        # containers are not candidates
    track_obj = np.asarray(enumerate_tracks(np.ones(5, bool), obs.frac[0], 4, CFG.found_above))
    np.testing.assert_array_equal(track_obj, [0, 1, 2, -1])        # container 3 is not in view at t=0
    assert describe("red", "cube") == "red cube (small red cube)"
    assert SimTracker.letters(3) == ["A", "B", "C"]


def test_gate_covers_and_swap_follow_the_cover():
    obs = scenario()
    track_obj = np.array([0, 1, 2, -1])
    tr = SimTracker(CFG, ENTITY_OBJ, IS_ARM, n_tracks=4)
    final, (P, V, C) = run(tr, obs, track_obj)
    rP, rV, rC = ref_track(obs, track_obj)
    np.testing.assert_array_equal(np.asarray(V), rV)
    np.testing.assert_array_equal(np.asarray(C), rC)
    np.testing.assert_allclose(np.asarray(P), rP)
    V, C, P = np.asarray(V), np.asarray(C), np.asarray(P)
    assert not V[10:15, 0].any() and V[15:, 0].all() and (C[:, 0] == -1).all()   # arm: wait, no cover
    assert (C[20:70, 1] == 20).all() and (C[70:, 1] == -1).all()                # covered at 20, lifted at 70
    np.testing.assert_allclose(P[60, 1], [200.0, 60.0])                        # follows the cover's swap
    np.testing.assert_allclose(P[80, 1], [120.0, 90.0])                        # its own place once seen
    # rests of cube 1 equal the intervals of its reference track
    rests, events = jax.device_get(tracker_view(CFG, final))
    iv = stationary_intervals(rP[:, 1], rV[:, 1], still_px=CFG.still_px, min_len=CFG.min_len,
                              max_intervals=CFG.max_rests)
    np.testing.assert_array_equal(rests.start[1], np.asarray(iv.start))
    np.testing.assert_array_equal(rests.end[1], np.asarray(iv.end))
    np.testing.assert_allclose(rests.mean[1], np.asarray(iv.mean), atol=1e-3)
    # memory: cube B rests at home, under the cover at (120, 88), at the swapped place, home again
    mem = tr.memory(final, [describe("red", "cube"), describe("green", "cube"), describe("blue", "cube")])
    b = mem["objects"][1]
    assert b["id"] == "B" and b["covered_since"] is None and b["visible"] is True
    assert [r["position"] for r in b["rests"]] == [[120.0, 90.0], [120.0, 88.0], [200.0, 60.0], [120.0, 90.0]]
    assert [r["t"] for r in b["rests"]] == [[1, 20], [21, 31], [46, 70], [71, 90]]
    c = mem["objects"][2]
    assert c["events"] == [{"t": [6, 16], "kind": "highlighted"}, {"t": [51, 90], "kind": "recoloured"}]
    assert "events" not in mem["objects"][0]


def test_memory_while_covered():
    obs = scenario()
    obs.frac[70:, 1], obs.occluder[70:, 1] = 0.0, ENT(3)      # never lifted
    obs.xy[70:, 3] = [200.0, 60.0]
    tr = SimTracker(CFG, ENTITY_OBJ, IS_ARM, n_tracks=4)
    final, _ = run(tr, obs, np.array([0, 1, 2, -1]))
    b = tr.memory(final, ["a", "b", "c"])["objects"][1]
    assert b["covered_since"] == 21 and b["position"] == [200.0, 60.0] and b["visible"] is True


def _neighbour_scenario():
    """Another episode for the batch: cube 0 covered by container 4 at 30-60, cube 2 dipping into
    the hysteresis band (0.25) and below it (0.1, the arm in front) and back."""
    obs = scenario()
    obs.xy[:, 4] = [45.0, 95.0]
    obs.frac[:, 4] = 1.0
    obs.frac[30:60, 0], obs.occluder[30:60, 0] = 0.0, ENT(4)
    obs.frac[40:45, 2] = 0.25
    obs.frac[45:50, 2], obs.occluder[45:50, 2] = 0.1, ARM[0]
    obs.frac[50:55, 2] = 0.25
    return obs


def test_batched_episodes_match_single():
    """Episodes of one batch (different scenes, different tracks) match, step by step, the same
    episodes tracked alone and the NumPy reference."""
    obs = [scenario(), _neighbour_scenario()]
    tr = SimTracker(CFG, ENTITY_OBJ, IS_ARM, n_tracks=4)
    track_obj = np.array([[0, 1, 2, -1], [2, 0, -1, -1]])
    states = jax.vmap(tr.init)(jnp.asarray(track_obj), jax.random.split(jax.random.PRNGKey(0), 2))
    xs = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(x) for x in a], 1), *obs)

    def body(s, o):
        s = jax.vmap(tr.step)(s, o)
        return s, (s.position, s.visible, s.covered_since)
    final, (BP, BV, BC) = jax.lax.scan(body, states, xs)
    for b in range(2):
        _, (P, V, C) = run(tr, obs[b], track_obj[b])
        np.testing.assert_allclose(np.asarray(final.position[b]), np.asarray(P[-1]))
        np.testing.assert_array_equal(np.asarray(BP)[:, b], np.asarray(P))          # every step
        np.testing.assert_array_equal(np.asarray(BV)[:, b], np.asarray(V))
        np.testing.assert_array_equal(np.asarray(BC)[:, b], np.asarray(C))
        rP, rV, rC = ref_track(obs[b], track_obj[b])
        np.testing.assert_array_equal(np.asarray(V), rV)
        np.testing.assert_array_equal(np.asarray(C), rC)
        np.testing.assert_allclose(np.asarray(P), rP)
    assert (np.asarray(BC)[30:60, 1, 1] == 30).all()          # the neighbour's cover is its own


def test_hysteresis_band_between_lost_and_found():
    """lost_below 0.15 / found_above 0.35. A followed cube dipping to 0.25 stays tracked; at 0.1
    (the arm in front) it is lost; back at 0.25, inside the band, it stays lost; at 0.4 it is found.
    A covered cube showing 0.25 of itself stays covered (follows its cover) until 0.4."""
    obs = scenario()
    obs.frac[:, 0] = 1.0
    obs.occluder[:, 0] = -1
    band = {20: 0.25, 21: 0.25, 22: 0.1, 23: 0.1, 24: 0.25, 25: 0.25, 26: 0.34, 27: 0.4, 28: 0.25, 29: 0.16}
    for t, f in band.items():
        obs.frac[t, 0] = f
    obs.occluder[22:27, 0] = ARM[0]
    obs.frac[60:62, 1] = 0.25                  # cube 1, covered since 20: a quarter of it shows
    obs.frac[62:64, 1] = 0.4                   # more than found_above: seen again, the cover is released
    obs.frac[64:70, 1] = 0.0                   # (container 3 still the occluder)
    tr = SimTracker(CFG, ENTITY_OBJ, IS_ARM, n_tracks=4)
    _, (P, V, C) = run(tr, obs, np.array([0, 1, 2, -1]))
    P, V, C = np.asarray(P), np.asarray(V), np.asarray(C)
    rP, rV, rC = ref_track(obs, np.array([0, 1, 2, -1]))
    np.testing.assert_array_equal(V, rV)
    np.testing.assert_array_equal(C, rC)
    np.testing.assert_allclose(P, rP)
    assert V[20:22, 0].all()                   # in the band while followed: kept
    assert not V[22:27, 0].any()               # lost at 0.1; 0.25 and 0.34 do not find it again
    assert V[27:30, 0].all()                   # found at 0.4; 0.25 and 0.16 keep it
    assert (C[60:62, 1] == 20).all() and V[60:62, 1].all()
    np.testing.assert_allclose(P[61, 1], obs.xy[61, 3])          # still where its cover is
    assert (C[62:64, 1] == -1).all()
    np.testing.assert_allclose(P[63, 1], obs.xy[63, 1])          # its own position once found
    assert (C[64:70, 1] == 64).all() and V[64:70, 1].all()       # hidden by container 3 again: a new cover


def test_faults():
    obs = scenario()
    track_obj = np.array([0, 1, 2, -1])
    base = SimTracker(CFG, ENTITY_OBJ, IS_ARM, 4)
    _, (P0, V0, _) = run(base, obs, track_obj)
    faulty = FaultModel(noise_px=2.0, drop_rate=0.3)
    noisy = SimTracker(TrackerConfig(**{**CFG.__dict__, "faults": faulty}), ENTITY_OBJ, IS_ARM, 4)
    _, (P1, V1, _) = run(noisy, obs, track_obj)
    dropped = ~np.asarray(V1)[:, 2]                                     # cube 2 is always in view
    assert 0.15 < dropped.mean() < 0.45
    fresh = np.asarray(V1) & np.asarray(V0)
    fresh[1:] &= np.asarray(V1)[:-1]                                    # not a position held over a drop
    d = (np.asarray(P1) - np.asarray(P0))[fresh]
    assert 1.6 < d.std() < 2.4 and abs(d.mean()) < 0.4
    sw = SimTracker(TrackerConfig(**{**CFG.__dict__, "faults": FaultModel(swap_rate=1.0)}), ENTITY_OBJ, IS_ARM, 4)
    final, (P3, _, _) = run(sw, obs, track_obj)
    assert sorted(np.asarray(final.obj).tolist()) == [-1, 0, 1, 2]     # a permutation of the identities
    assert not np.allclose(np.asarray(P3)[:10], np.asarray(P0)[:10])
    with pytest.raises(ValueError, match="drop_rate"):
        FaultModel(drop_rate=2.0)


def test_host_gate_llm_answers():
    """An 'LLM' that says every occlusion is the arm: covers are never recorded."""
    asked = []

    def ask(ep, track, t, occ):
        asked.append((ep, track, t, occ))
        return "It is hidden by the robot arm."

    tr = SimTracker(CFG, ENTITY_OBJ, IS_ARM, 4, gate=HostGate(ask))
    _, (_, V, C) = run(tr, scenario(), np.array([0, 1, 2, -1]))
    assert (np.asarray(C) == -1).all() and not np.asarray(V)[20:70, 1].any() and np.asarray(V)[70:, 1].all()
    assert (0, 1, 20, ENT(3)) in asked and (0, 0, 10, ARM[1]) in asked
    assert all(tk in (0, 1) for _, tk, _, _ in asked)                  # only lost tracks are asked


def test_segmentation_adapter():
    class Fake:
        def start(self, frame, prompts):
            return len(prompts)

        def step(self, frame):
            m = np.zeros((2, 8, 8), bool)
            m[0, 2:4, 4:8] = True
            return m

    f = Fake()
    assert isinstance(f, SegmentationTracker)
    obs = masks_to_obs(f.step(None), ref_area=np.array([8, 8]))
    np.testing.assert_allclose(np.asarray(obs.xy[0]), [5.5, 2.5])
    np.testing.assert_allclose(np.asarray(obs.frac), [1.0, 0.0])


def test_appearance_flags_from_colours():
    from types import SimpleNamespace
    from ledger_jax.ledger.tracker import appearance_flags
    # 3 objects: geoms 0-1 (object 0 with a hidden patch geom 1), 2 (object 1), 3 (object 2), 4 table
    scene = SimpleNamespace(obj_geoms=(np.array([0, 1]), np.array([2]), np.array([3])),
                            mj_model=SimpleNamespace(ngeom=5))
    ref = np.array([[1, 0, 0, 1], [1, 1, 1, 0], [0, 1, 0, 1], [0, 0, 1, 1], [.5, .5, .5, 1]], np.float32)
    now = ref.copy()
    now[1, 3] = 1.0                       # object 0's patch appears
    now[3, :3] = [1, 1, 0]                # object 2 recoloured
    now[4, :3] = 0                        # the table changes: nobody's business
    xy = np.array([[10, 10], [50, 50], [90, 90]], np.float32)
    f = np.asarray(appearance_flags(scene, xy, now, ref, np.array([[51.0, 49.0]]), np.array([True])))
    np.testing.assert_array_equal(f, [[True, False], [True, False], [False, True]])
    np.testing.assert_array_equal(np.asarray(appearance_flags(scene, xy, ref, ref)), np.zeros((3, 2), bool))


def test_moving_events_tell_a_pick_from_an_occlusion():
    """Cube 0 is hidden by the arm at 10-30 and comes back where it was: its rest breaks but it is
    never seen moving. Cube 2 is lifted and carried in view at 40-55 (2 px per step) and set down
    where it was: a "moving" event over the carry. Cube 1 follows a cover through a swap (not
    seen itself): no "moving" event either."""
    obs = scenario()
    obs.frac[10:15, 0] = 1.0                      # the scenario's blip replaced by a longer one
    obs.frac[10:31, 0], obs.occluder[10:31, 0] = 0.05, ARM[0]
    obs.appear[:] = False
    up = np.concatenate([np.linspace(0.0, 14.0, 8), np.linspace(14.0, 0.0, 8)])[:, None] * np.array([[0.0, -1.0]])
    obs.xy[40:56, 2] = obs.xy[40:56, 2] + up
    tr = SimTracker(CFG, ENTITY_OBJ, IS_ARM, n_tracks=4)
    final, _ = run(tr, obs, np.array([0, 1, 2, -1]))
    mem = tr.memory(final, ["a", "b", "c"])
    a, b, c = mem["objects"][:3]
    assert [r["t"] for r in a["rests"]] == [[1, 10], [32, 90]] and "events" not in a
    assert "events" not in b
    moving = [e["t"] for e in c["events"] if e["kind"] == "moving"]
    assert moving and moving[0][0] == 42 and moving[-1][1] <= 57     # steps 41..55, 1-based ticks
    # the planner's reading: only cube C (seen moving) was handled in the gap
    from ledger_jax.planner import evidence as ev
    objs = [ev.parse_object(o) for o in mem["objects"][:3]]
    assert ev.records_motion(objs)
    assert ev.first_move(objs[0], 12.0, motion_known=True) is None
    assert ev.first_move(objs[0], 12.0, motion_known=False) == 10            # the old reading: a move
    assert ev.first_move(objs[2], 12.0, motion_known=True) is not None
