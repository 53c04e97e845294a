"""Stationary intervals and co-location queries against plain NumPy references."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ledger_jax.ledger import (Intervals, colocated, covered_by, episode_queries, nth_target, placement_counts,
                               stationary_intervals, stream_intervals)

STILL, MIN_LEN, R = 1.5, 3, 4


# --- NumPy references (loops, float64) -------------------------------------------------

def ref_intervals(p, v, still_px, min_len):
    """All intervals of one track as a list of (s, e, mean[2])."""
    out, s = [], None
    T = len(v)
    for t in range(T + 1):
        linked = (t < T and t > 0 and v[t] and v[t - 1]
                  and np.hypot(*(p[t].astype(np.float64) - p[t - 1])) <= still_px)
        if s is not None and not linked:
            if t - s >= min_len:
                out.append((s, t - 1, p[s:t].astype(np.float64).mean(axis=0)))
            s = None
        if t < T and v[t] and not linked:
            s = t
    return out


def ref_placements(rests, near):
    """counts[j][i] by the queries module's definition, from lists of rests per object."""
    N = len(rests)
    c = np.zeros((N, N), int)
    for j in range(N):
        for i in range(N):
            if i == j:
                continue
            for r, (_, ej, mj) in enumerate(rests[j]):
                then = [mi for si, _, mi in rests[i] if si <= ej]      # where i was when r ended
                if r >= 1 and then and np.hypot(*(mj - then[-1])) < near:
                    c[j, i] += 1
    return c


def assert_matches_ref(iv, p, v, R):
    ref = ref_intervals(p, v, STILL, MIN_LEN)
    assert int(iv.count) == len(ref)
    for k in range(R):
        if k < len(ref):
            s, e, m = ref[k]
            assert (int(iv.start[k]), int(iv.end[k])) == (s, e)
            np.testing.assert_allclose(np.asarray(iv.mean[k]), m, atol=2e-3)
        else:
            assert int(iv.start[k]) == -1 and int(iv.end[k]) == -1


# --- track generator --------------------------------------------------------------------

@st.composite
def tracks(draw, max_T=40):
    """Piecewise rests (with sub-threshold jitter) joined by moves, with lost stretches."""
    T = draw(st.integers(1, max_T))
    seed = draw(st.integers(0, 2 ** 31 - 1))
    rng = np.random.default_rng(seed)
    p = np.zeros((T, 2), np.float32)
    cur = rng.uniform(0, 256, 2)
    for t in range(T):
        u = rng.uniform()
        if u < 0.12:
            cur = rng.uniform(0, 256, 2)                      # jump: breaks the link
        elif u < 0.2:
            cur = cur + rng.normal(0, 2.0, 2)                  # drift near the threshold
        p[t] = cur + rng.uniform(-0.5, 0.5, 2) * draw(st.sampled_from([0.0, 1.0]))
    mode = draw(st.sampled_from(["gaps", "never", "always"]))
    v = {"gaps": rng.uniform(size=T) > 0.15, "never": np.zeros(T, bool), "always": np.ones(T, bool)}[mode]
    return p.astype(np.float32), v


_whole = jax.jit(functools.partial(stationary_intervals, still_px=STILL, min_len=MIN_LEN, max_intervals=R))
_stream = jax.jit(functools.partial(stream_intervals, still_px=STILL, min_len=MIN_LEN, max_intervals=R))


def _pad(p, v, T=40):
    """Pad to a fixed length with invalid frames (one compile for all examples)."""
    P = np.zeros((T, 2), np.float32)
    V = np.zeros(T, bool)
    P[:len(v)], V[:len(v)] = p, v
    return P, V


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tracks())
def test_intervals_match_numpy_and_streaming(track):
    p, v = _pad(*track)
    whole, stream = _whole(p, v), _stream(p, v)
    assert_matches_ref(whole, p, v, R)
    for a, b in zip(jax.tree_util.tree_leaves(whole), jax.tree_util.tree_leaves(stream)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))   # bit-identical


def test_edge_cases():
    """Padded to the shared compiled shape (T=40, still 1.5, min_len 3, R=4) where possible."""
    # never visible
    iv = _whole(*_pad(np.zeros((5, 2), np.float32), np.zeros(5, bool)))
    assert int(iv.count) == 0 and np.all(np.asarray(iv.start) == -1)
    # one frame, a literal T = 1 track
    one = functools.partial(stationary_intervals, still_px=1.0, max_intervals=2)
    iv = one(np.array([[3.0, 4.0]]), np.ones(1, bool), min_len=1)
    assert (int(iv.count), int(iv.start[0]), int(iv.end[0])) == (1, 0, 0)
    np.testing.assert_allclose(np.asarray(iv.mean[0]), [3.0, 4.0], atol=1e-3)
    assert int(_whole(*_pad(np.array([[3.0, 4.0]], np.float32), np.ones(1, bool))).count) == 0
    # still all episode (long)
    p = np.tile([[120.25, 93.5]], (1500, 1)).astype(np.float32)
    iv = stationary_intervals(p, np.ones(1500, bool), still_px=1.0, min_len=5, max_intervals=3)
    assert (int(iv.count), int(iv.start[0]), int(iv.end[0])) == (1, 0, 1499)
    np.testing.assert_allclose(np.asarray(iv.mean[0]), [120.25, 93.5], atol=1e-3)
    # overflow: count exceeds capacity, first R kept in order of start
    p = np.repeat(np.arange(6, dtype=np.float32) * 10, 3)[:, None].repeat(2, 1)
    iv = _whole(*_pad(p, np.ones(18, bool)))
    assert int(iv.count) == 6 and list(np.asarray(iv.start)) == [0, 3, 6, 9]
    # exactly still_px apart links; just over does not
    p = np.array([[0, 0], [1.5, 0], [3.0, 0], [4.51, 0], [4.51, 0], [4.51, 0]], np.float32)
    iv = _whole(*_pad(p, np.ones(6, bool)))
    assert list(np.asarray(iv.end)) == [2, 5, -1, -1]


def test_batched_leading_axes_match_per_track():
    rng = np.random.default_rng(0)
    p = np.round(rng.uniform(0, 4, (2, 3, 40, 2)) / 2) * 2          # coarse values: many rests
    v = rng.uniform(size=(2, 3, 40)) > 0.1
    iv = _whole(p.astype(np.float32), v)
    assert iv.start.shape == (2, 3, R) and iv.mean.shape == (2, 3, R, 2) and iv.count.shape == (2, 3)
    for a in range(2):
        for b in range(3):
            sub = jax.tree_util.tree_map(lambda x: x[a, b], iv)
            assert_matches_ref(sub, p[a, b].astype(np.float32), v[a, b], R)


def test_bad_input_names_field():
    with pytest.raises(ValueError, match="valid"):
        stationary_intervals(np.zeros((4, 2)), np.zeros(5, bool), still_px=1, min_len=1, max_intervals=1)
    with pytest.raises(ValueError, match="positions"):
        stationary_intervals(np.zeros((4, 3)), np.zeros(4, bool), still_px=1, min_len=1, max_intervals=1)
    with pytest.raises(ValueError, match="min_len"):
        stationary_intervals(np.zeros((4, 2)), np.zeros(4, bool), still_px=1, min_len=0, max_intervals=1)


def test_colocated_is_strict():
    assert bool(colocated([0.0, 0.0], [3.0, 4.0], 5.0001))
    assert not bool(colocated([0.0, 0.0], [3.0, 4.0], 5.0))
    np.testing.assert_array_equal(np.asarray(colocated(np.zeros((3, 2)), np.array([[1, 0], [0, 2], [0, 3]]), 2.5)),
                                  [True, True, False])


def _ivs(rests, R=4):
    N = len(rests)
    s = -np.ones((N, R), np.int32)
    e = -np.ones((N, R), np.int32)
    m = np.zeros((N, R, 2), np.float32)
    for j, rs in enumerate(rests):
        for k, (a, b, mu) in enumerate(rs):
            s[j, k], e[j, k], m[j, k] = a, b, mu
    return Intervals(start=jnp.asarray(s), end=jnp.asarray(e), mean=jnp.asarray(m),
                     count=jnp.asarray([len(r) for r in rests], jnp.int32))


_counts = jax.jit(placement_counts)


def test_placements_place_order_scenario():
    """A cube (0) placed on target 1, then target 3, then target 1 again; target 2 never."""
    t1, t2, t3 = (50.0, 50.0), (100.0, 50.0), (150.0, 50.0)
    cube = [(0, 9, (20.0, 80.0)), (20, 29, (51.0, 49.0)), (40, 49, (149.0, 52.0)), (60, 99, (52.0, 50.0))]
    rests = [cube, [(0, 99, t1)], [(0, 99, t2)], [(0, 99, t3)]]
    iv = _ivs(rests)
    counts = np.asarray(_counts(iv, 5.0))
    np.testing.assert_array_equal(counts, ref_placements([[(a, b, np.array(m)) for a, b, m in r] for r in rests], 5.0))
    assert counts[0, 1] == 2 and counts[0, 3] == 1 and counts[0, 2] == 0
    cand = jnp.array([False, True, True, True])
    nth = jax.jit(jax.vmap(nth_target, in_axes=(None, None, None, None, 0)))
    got = nth(iv, 0, cand, 5.0, jnp.array([0, 1, 2, 3, -1, -2, -4]))
    assert np.asarray(got).tolist() == [1, 3, 1, -1, 1, 3, -1]


def test_targets_swapped_later_keep_their_place():
    """Targets 1 and 2 swap places at t=50: a rest before the swap is on target 1's old
    place, a rest after it on the same image spot belongs to target 2."""
    p1, p2 = (50.0, 50.0), (100.0, 50.0)
    cube = [(0, 9, (20.0, 80.0)), (20, 29, (51.0, 50.0)), (60, 69, (51.0, 50.0))]
    rests = [cube, [(0, 40, p1), (55, 99, p2)], [(0, 40, p2), (55, 99, p1)]]
    iv = _ivs(rests)
    counts = np.asarray(_counts(iv, 5.0))
    assert counts[0, 1] == 1 and counts[0, 2] == 1
    np.testing.assert_array_equal(counts, ref_placements([[(a, b, np.array(m)) for a, b, m in r] for r in rests], 5.0))
    nth = jax.jit(jax.vmap(nth_target, in_axes=(None, None, None, None, 0)))
    assert np.asarray(nth(iv, 0, jnp.array([False, True, True]), 5.0, jnp.array([0, 1, -1]))).tolist() == [1, 2, 2]


_episode = jax.jit(functools.partial(episode_queries, ns=(0, 1, -1)))
_nth_all = jax.jit(jax.vmap(jax.vmap(nth_target, in_axes=(None, 0, None, None, None)),
                            in_axes=(None, None, None, None, 0)))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2 ** 31 - 1))
def test_placement_counts_random(seed):
    rng = np.random.default_rng(seed)
    rests = []
    for _ in range(4):
        k = rng.integers(0, 5)
        starts = np.sort(rng.choice(100, k, replace=False))
        rests.append([(int(s), int(s) + 3, rng.integers(0, 4, 2) * 6.0) for s in starts])
    iv = _ivs(rests, R=4)
    got = np.asarray(_counts(iv, 7.0))
    np.testing.assert_array_equal(got, ref_placements([[(a, b, np.array(m)) for a, b, m in r] for r in rests], 7.0))
    cand = jnp.asarray(rng.uniform(size=4) > 0.3)
    counts, tgt = _episode(iv, cand, 7.0)                    # the shared all-pairs form agrees
    np.testing.assert_array_equal(np.asarray(counts), got)
    want = np.asarray(_nth_all(iv, jnp.arange(4), cand, 7.0, jnp.array([0, 1, -1]))).T
    np.testing.assert_array_equal(np.asarray(tgt), want)


def test_covered_by():
    pos = np.array([[10, 10], [11, 10], [80, 80], [10, 12]], np.float32)
    cov = np.array([5, -1, 7, -1])
    got = np.asarray(jax.jit(covered_by)(cov, pos, 4.0))
    want = np.zeros((4, 4), bool)
    want[0, 1] = want[0, 3] = True         # 0 covered, 1 and 3 sit on it; 2 covered but nothing there
    np.testing.assert_array_equal(got, want)


def test_many_tracks_chunked_path_matches():
    """More tracks than one CPU chunk (the lax.map path) gives the same as per-track calls."""
    from ledger_jax.ledger.intervals import CPU_CHUNK
    rng = np.random.default_rng(5)
    M = CPU_CHUNK * 2 + 3
    p = (np.round(rng.uniform(0, 3, (M, 40, 2))) * 2).astype(np.float32)
    v = rng.uniform(size=(M, 40)) > 0.1
    iv = _whole(p, v)
    for m in (0, CPU_CHUNK - 1, CPU_CHUNK, M - 1):
        assert_matches_ref(jax.tree_util.tree_map(lambda a: a[m], iv), p[m], v[m], R)


def test_long_min_len_path():
    """min_len beyond the shifted-AND range takes the prefix-count path; same answers."""
    from ledger_jax.ledger.intervals import SHIFT_MAX
    ml = SHIFT_MAX + 4
    rng = np.random.default_rng(2)
    p = np.zeros((3, 80, 2), np.float32)
    p[:, 30:] = 40.0
    p[1, 55:] = 90.0
    v = np.ones((3, 80), bool)
    v[2, 10] = False
    p += rng.uniform(-0.3, 0.3, p.shape).astype(np.float32)
    iv = stationary_intervals(p, v, still_px=STILL, min_len=ml, max_intervals=R)
    for m in range(3):
        ref = ref_intervals(p[m], v[m], STILL, ml)
        assert int(iv.count[m]) == len(ref) and len(ref) >= 1
        assert [int(x) for x in iv.start[m][:len(ref)]] == [s for s, _, _ in ref]
        assert [int(x) for x in iv.end[m][:len(ref)]] == [e for _, e, _ in ref]
