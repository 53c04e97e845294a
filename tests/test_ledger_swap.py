"""The paper appendix's scenario in the simulator: three cubes covered by containers, two
container swaps in the VideoUnmaskSwap demonstration (observations recorded with the real
renderer by tests/data/make_swap_scenario.py). The ledger must show each covered cube's
position at its cover and the rests exchanged by every swap."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ledger_jax.ledger import colocated
from ledger_jax.ledger.memory import memory_text
from ledger_jax.ledger.tracker import SimTracker, TrackerConfig, TrackObs, enumerate_tracks
from datafiles import data_file

CFG = TrackerConfig()


def _run(d, e, tr):
    obs = TrackObs(xy=d[f"xy_{e}"], frac=d[f"frac_{e}"], occluder=d[f"occluder_{e}"], appear=d[f"appear_{e}"])
    track_obj = enumerate_tracks(d[f"cand_{e}"], obs.frac[0], 4, CFG.found_above)
    scan = jax.jit(lambda s, o: jax.lax.scan(lambda s, x: (tr.step(s, x), None), s, o)[0])
    final = scan(tr.init(track_obj, jax.random.PRNGKey(0)), jax.tree.map(jnp.asarray, obs))
    return obs, np.asarray(track_obj), final


@pytest.fixture(scope="module")
def scenario():
    d = np.load(data_file("swap_scenario.npz"))  # recorded by tests/data/make_swap_scenario.py
    tr = SimTracker(CFG, d["entity_obj"], d["entity_is_arm"], n_tracks=4)
    return d, tr, {int(e): _run(d, int(e), tr) for e in d["episodes"]}


def near(p, q):
    return bool(colocated(np.asarray(p), np.asarray(q), CFG.near_px))


def test_covers_and_swaps_in_the_ledger(scenario):
    d, tr, runs = scenario
    assert len(runs) == 2
    for e, (obs, track_obj, final) in runs.items():
        mem = tr.memory(final, [str(x) for x in d[f"desc_{e}"]])
        assert json.loads(memory_text(mem)) == mem
        cubes, conts, swaps = d[f"cube_{e}"], d[f"cont_{e}"], d[f"swaps_{e}"]
        assert list(track_obj[:3]) == list(cubes) and len(swaps) == 2
        low = int(d[f"low_{e}"])
        xy = obs.xy
        # which container covers each cube: the one co-located with it once the containers are down
        cover = {int(c): int(min(conts, key=lambda k: np.linalg.norm(xy[low + 2, k] - xy[0, c]))) for c in cubes}
        assert sorted(cover.values()) == sorted(conts.tolist())
        # the places of the containers after each stage (down, after swap 1, after swap 2)
        stage_t = [int(swaps[0, 0]) - 2, int(swaps[1, 0]) - 1, xy.shape[0] - 1]
        before = {}
        for i, c in enumerate(cubes):
            o = mem["objects"][i]
            k = cover[int(c)]
            assert o["covered_since"] is not None and 15 < o["covered_since"] <= low + 1
            assert o["visible"] is True
            # a covered object's position is where its cover sits now
            np.testing.assert_allclose(o["position"], np.round(xy[-1, k], 1), atol=0.051)
            rests = o["rests"]
            assert near(rests[0]["position"], xy[0, c])                       # on the table, seen
            expected = [xy[stage_t[0], k]]
            for s, (_, a, b) in enumerate(swaps):
                if k in (a, b):
                    expected.append(xy[stage_t[s + 1], k])
            got = rests[1:]
            assert len(got) == len(expected), (e, o["id"], rests)
            for r, p in zip(got, expected):
                assert near(r["position"], p), (e, o["id"], r, p)
            before[k] = rests
        # every swap exchanges the rests of the two cubes it moves
        for s, (t, a, b) in enumerate(swaps):
            ra = [r for r in before[a] if r["t"][0] > t][0]                     # a's first rest after the swap
            rb_prev = [r for r in before[b] if r["t"][0] <= t][-1]              # b's rest before it
            rb = [r for r in before[b] if r["t"][0] > t][0]
            ra_prev = [r for r in before[a] if r["t"][0] <= t][-1]
            assert near(ra["position"], rb_prev["position"]) and near(rb["position"], ra_prev["position"])


def test_memory_from_the_batched_view_matches_the_single_episode_view(scenario):
    """The harness computes every episode's rests and events in one ``view_batch`` call; each row
    gives the same MEMORY as the per-episode path (real swap episodes with covers and rests)."""
    d, tr, runs = scenario
    finals = [runs[e][2] for e in sorted(runs)]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *finals)
    view = jax.device_get(tr.view_batch(batch))
    for i, e in enumerate(sorted(runs)):
        desc = [str(x) for x in d[f"desc_{e}"]]
        mine = tr.memory(finals[i], desc, view=jax.tree.map(lambda x: x[i], view))
        ref = tr.memory(finals[i], desc)
        assert json.dumps(mine, sort_keys=True) == json.dumps(ref, sort_keys=True)
        assert any(o.get("rests") for o in ref["objects"])        # the comparison covers real intervals
