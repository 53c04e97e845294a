"""The tracker's cover re-check: a covered track follows whichever object hides it now (never the arm)."""
import numpy as np

from ledger_jax.ledger.tracker import SimTracker, TrackObs
from test_tracker import CFG, ENT, ENTITY_OBJ, IS_ARM, NOBJ, ARM, ref_track, run

T = 60


def _covered_cube_scene():
    """Cube 1 between container 3 (its own, over it) and container 4 (in front, seen from the
    camera); cube 1 is hidden from step 10; container 3 slides away from step 40 (a swap).
    Returns (xy, frac, occluder) with no occluder set yet."""
    xy = np.zeros((T, NOBJ, 2), np.float32)
    xy[:, 0] = [40.0, 100.0]
    xy[:, 1] = [120.0, 90.0]
    xy[:, 2] = [180.0, 140.0]
    xy[:, 3] = [120.0, 88.0]
    xy[:, 4] = [125.0, 110.0]
    xy[40:, 3] = np.linspace([120.0, 88.0], [60.0, 70.0], T - 40)
    frac = np.ones((T, NOBJ), np.float32)
    frac[10:, 1] = 0.0
    return xy, frac, np.full((T, NOBJ), -1, np.int32)


def _same_as_reference(obs, P, V, C):
    """The NumPy reference (tests/test_tracker.py ``ref_track``, which states the re-check rule) agrees."""
    rP, rV, rC = ref_track(obs, np.array([0, 1, 2, -1]))
    np.testing.assert_array_equal(V, rV)
    np.testing.assert_array_equal(C, rC)
    np.testing.assert_allclose(P, rP)


def test_cover_is_rechecked_front_neighbour_then_own_container():
    """Containers come down together: container 4 (in front, seen from the camera) hides cube 1
    first, then cube 1's own container 3 settles over it and is what the rays hit. The arm passes
    in front later: the cover is kept. Container 3 then slides away with the cube (a swap): the
    track follows container 3, not the front neighbour it first saw."""
    xy, frac, occ = _covered_cube_scene()
    occ[10:14, 1] = ENT(4)            # the front neighbour first
    occ[14:, 1] = ENT(3)              # then its own container
    occ[25:30, 1] = ARM[0]            # the arm in front: keep the cover
    obs = TrackObs(xy=xy, frac=frac, occluder=occ, appear=np.zeros((T, NOBJ, 2), bool))
    tr = SimTracker(CFG, ENTITY_OBJ, IS_ARM, n_tracks=4)
    _, (P, V, C) = run(tr, obs, np.array([0, 1, 2, -1]))
    P, V, C = np.asarray(P), np.asarray(V), np.asarray(C)
    _same_as_reference(obs, P, V, C)
    np.testing.assert_allclose(P[12, 1], [125.0, 110.0])     # follows the first occluder at first
    np.testing.assert_allclose(P[20, 1], [120.0, 88.0])      # re-checked: its own container
    np.testing.assert_allclose(P[27, 1], [120.0, 88.0])      # the arm does not take the cover
    np.testing.assert_allclose(P[-1, 1], [60.0, 70.0])       # follows its own container's swap
    assert (C[10:, 1] == 10).all() and V[10:, 1].all()       # covered since the first occlusion


def test_cover_is_the_object_over_it_not_the_taller_neighbour_in_front():
    """Seen from the camera, container 4 in front hides cube 1 (it is the occluder throughout), but
    the object directly over cube 1 (``cover``) is its own container 3, which then swaps away:
    the track follows container 3. Without ``cover`` it would follow the occluder."""
    xy, frac, occ = _covered_cube_scene()
    occ[10:, 1] = ENT(4)
    cover = np.full((T, NOBJ), -1, np.int32)
    cover[12:, 1] = ENT(3)            # its own container reaches it two steps later
    cover[30:33, 1] = ARM[1]          # the arm between it and the camera: ignored
    tr = SimTracker(CFG, ENTITY_OBJ, IS_ARM, n_tracks=4)
    base = dict(xy=xy, frac=frac, occluder=occ, appear=np.zeros((T, NOBJ, 2), bool))
    _, (P, V, C) = run(tr, TrackObs(**base, cover=cover), np.array([0, 1, 2, -1]))
    _same_as_reference(TrackObs(**base, cover=cover), *map(np.asarray, (P, V, C)))
    P, C = np.asarray(P), np.asarray(C)
    np.testing.assert_allclose(P[10, 1], [125.0, 110.0])     # nothing over it yet: the occluder
    np.testing.assert_allclose(P[20, 1], [120.0, 88.0])
    np.testing.assert_allclose(P[31, 1], [120.0, 88.0])
    np.testing.assert_allclose(P[-1, 1], [60.0, 70.0])
    assert (C[10:, 1] == 10).all()
    _, (P0, V0, C0) = run(tr, TrackObs(**base), np.array([0, 1, 2, -1]))
    _same_as_reference(TrackObs(**base), *map(np.asarray, (P0, V0, C0)))
    np.testing.assert_allclose(np.asarray(P0)[-1, 1], [125.0, 110.0])
