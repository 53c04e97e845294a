"""The pixel tracker on real rendered frames of task scenes (the JAX renderer at 128 x 128, poses from
C MuJoCo kinematics along the tasks' own scripted paths): labels carry no identity, identical
containers swapping are followed, hysteresis in the band between the thresholds, highlights from
pixels, descriptions from mask colour and shape."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import vocab
from envs.tasks import events
from ledger_jax.ledger import pixel_tracker as PT
from ledger_jax.ledger.memory import memory_text
from ledger_jax.ledger.perception import Perception, frame_key, kinematic_poses

RES = 128
CFG = PT.PixelTrackerConfig()
RAISED = 0.12                                  # the containers' height when a demonstration starts


class Clip:
    """One task scene: its perception and tracker, and one jitted program each for a frame's render,
    the tracker's seeding and its step (clips of any length reuse them)."""

    def __init__(self, name):
        self.task = envs.TASKS[name]
        self.scene = self.task.scene
        self.per = Perception.from_scene(self.scene, res=RES)
        self.trk = PT.PixelTracker.from_perception(self.per, CFG, n_tracks=12)
        r = self.per.renderer
        self._render = jax.jit(lambda xp, xq, rgba: r.render(xp, xq, rgba, "front")[::2])
        self.project = jax.jit(lambda p, xp, xq: r.project(p, "front", xp, xq) * (256 / RES) + (256 / RES - 1) / 2)
        self._init = jax.jit(lambda rgb, seg, key: self.trk.init(self.per.from_seg(rgb, seg, frame_key(key, 0)), key))
        self._step = jax.jit(lambda st, rgb, seg, key, t: self.trk.step(st, self.per.from_seg(rgb, seg, frame_key(key, t))))

    def frames(self, ep, pos, active=None):
        """Rendered (rgb [T, H, W, 3], seg [T, H, W]) of the object poses pos [T, nobj, 3], and the poses."""
        quat = np.broadcast_to(np.asarray(ep.obj_quat), pos.shape[:2] + (4,))
        xp, xq = kinematic_poses(self.scene, pos, quat, np.asarray(ep.obj_active if active is None else active))
        out = [self._render(a, b, jnp.asarray(ep.geom_rgba)) for a, b in zip(xp, xq)]
        return np.stack([np.asarray(o[0]) for o in out]), np.stack([np.asarray(o[1]) for o in out]), xp, xq

    def track(self, rgb, seg, key):
        """(final state, per frame after the first: (seen, covered_since, position))."""
        st = self._init(rgb[0], seg[0], key)
        rows = []
        for t in range(1, len(rgb)):
            st = self._step(st, rgb[t], seg[t], key, jnp.int32(t))
            rows.append(jax.device_get((st.seen, st.covered_since, st.position)))
        return jax.device_get(st), tuple(np.stack(x) for x in zip(*rows))


def _episode(task, index, want):
    ep = jax.device_get(task.episode("test", 7, index))
    assert want(ep), "the test episode is no longer of the kind the test needs: pick another index"
    return ep


@pytest.fixture(scope="module")
def swap():
    """VideoUnmaskSwap, 3 containers: they come down over the cubes, then the first pair swaps on the
    task's bowed paths (the cubes ride along, as in the demonstration)."""
    c = Clip("VideoUnmaskSwap")
    task = c.task
    ep = _episode(task, 0, lambda e: int(e.p["n_active"]) == 3 and int(e.p["n_swaps"]) >= 1)
    conts, cubes = np.asarray(task.slots("container")), np.asarray(task.slots("cube"))
    a, b = (int(v) for v in ep.p["pairs"][0])
    p0 = np.asarray(ep.obj_pos, np.float32)
    frames = [p0.copy() for _ in range(3)]
    for k in range(1, 13):                                           # the containers come down
        p = p0.copy()
        p[conts, 2] = RAISED * (1 - float(events.smooth(jnp.float32(k / 12))[0]))
        frames.append(p)
    down = frames[-1].copy()
    frames += [down.copy() for _ in range(4)]
    pa3, pb3 = (jnp.asarray(np.append(down[conts[j], :2], 0.0)) for j in (a, b))
    for t in range(1, 51):                                           # containers a and b exchange places
        qa, _, qb, _, _ = events.swap_paths(jnp.int32(t), 0, 50, pa3, pb3, ep.p["bows"][0], lift=0.005)
        p = down.copy()
        for j, q in ((a, qa), (b, qb)):
            p[conts[j]] = np.asarray(q)
            p[cubes[j], :2] = np.asarray(q)[:2]
            p[cubes[j], 2] = 0.023
        frames.append(p)
    frames += [frames[-1].copy() for _ in range(6)]
    pos = np.stack(frames)
    rgb, seg, xp, xq = c.frames(ep, pos)
    return c, ep, pos, rgb, seg, xp, xq, (a, b)


def _memory(c, st):
    return c.trk.memory(st, c.trk.descriptions(st))


def test_labels_carry_no_identity(swap):
    """The MEMORY JSON of the clip is the same whatever labels the masks get each frame."""
    c, ep, pos, rgb, seg, *_ = swap
    k0, k1 = jax.random.PRNGKey(0), jax.random.PRNGKey(1)
    f0 = c.per.from_seg(rgb[20], seg[20], frame_key(k0, 20))
    f1 = c.per.from_seg(rgb[20], seg[20], frame_key(k1, 20))
    f2 = c.per.from_seg(rgb[21], seg[21], frame_key(k0, 21))
    assert not np.array_equal(np.asarray(f0.inst), np.asarray(f1.inst))      # relabelled per key ...
    assert not np.array_equal(np.asarray(f0.robot), np.asarray(f2.robot)) or \
        not np.array_equal(np.asarray(f0.inst), np.asarray(f2.inst))         # ... and per frame
    # the same pixels group together under any labelling, and "robot" marks the robot's pixels
    robot = np.asarray(f0.robot)[np.maximum(np.asarray(f0.inst), 0)] & (np.asarray(f0.inst) >= 0)
    assert np.array_equal(robot, np.isin(seg[20], c.scene.robot_entities))
    m0 = json.dumps(_memory(c, c.track(rgb, seg, k0)[0]), sort_keys=True)
    m1 = json.dumps(_memory(c, c.track(rgb, seg, k1)[0]), sort_keys=True)
    assert m0 == m1
    assert json.loads(memory_text(json.loads(m0))) == json.loads(m0)


def test_identical_containers_swap_followed(swap):
    """Each cube's track ends where the container over it is now: against the true positions, after two
    identical containers exchanged places on crossing paths."""
    c, ep, pos, rgb, seg, xp, xq, (a, b) = swap
    st, (seen, cov, position) = c.track(rgb, seg, jax.random.PRNGKey(0))
    task = c.task
    conts, cubes = np.asarray(task.slots("container")), np.asarray(task.slots("cube"))
    desc = c.trk.descriptions(st)
    n_cont = sum(d.startswith("container") for d in desc)
    assert n_cont == 3 and len(desc) == 6, desc                 # 3 cubes + 3 containers seeded, all named
    true_end = np.asarray(c.project(jnp.asarray(pos[-1, conts] + np.array([0, 0, 0.045])), xp[-1], xq[-1]))
    true_start = np.asarray(c.project(jnp.asarray(pos[0, cubes]), xp[0], xq[0]))
    assert np.linalg.norm(true_end[a] - true_end[b]) > 3 * CFG.near_px      # the swap moved them far apart
    for j in range(3):
        colour = vocab.COLORS[int(ep.obj_color[cubes[j]])]
        k = [i for i, d in enumerate(desc) if d.startswith(f"{colour} cube")]
        assert len(k) == 1, (colour, desc)
        k = k[0]
        assert np.linalg.norm(position[0, k] - true_start[j]) < 4.0          # seeded on the cube itself
        assert cov[-1, k] >= 0                                               # covered since the containers came down
        d_own = np.linalg.norm(st.position[k] - true_end[j])
        d_other = min(np.linalg.norm(st.position[k] - true_end[i]) for i in range(3) if i != j)
        assert d_own < CFG.near_px and d_own < d_other, (j, st.position[k], true_end)


@pytest.fixture(scope="module")
def band(swap):
    """One container over its cube at heights where the cube's visible fraction (measured on the
    segmentation) is above found_above, in the band between the thresholds, and below lost_below."""
    c, ep, pos, *_ = swap
    task = c.task
    conts, cubes = np.asarray(task.slots("container")), np.asarray(task.slots("cube"))
    p0 = pos[0].copy()
    hs = np.linspace(0.0, RAISED, 25)
    grid = np.repeat(p0[None], len(hs), 0)
    grid[:, conts[0], 2] = hs
    _, seg, *_ = c.frames(ep, grid)
    ent = int(c.scene.obj_entity[cubes[0]])
    area = (seg == ent).sum((1, 2))
    frac = area / area[-1]
    pick = lambda lo, hi: float(hs[np.flatnonzero((frac > lo) & (frac < hi))[0]])  # noqa: E731
    h_hi, h_band, h_lo = pick(0.5, 0.85), pick(CFG.lost_below + 0.05, CFG.found_above - 0.05), pick(-1, 0.05)
    plan = [RAISED] * 3 + [h_hi] + [h_band] * 4 + [h_lo] * 3 + [h_band] * 4 + [h_hi] * 2
    clip = np.repeat(p0[None], len(plan), 0)
    clip[:, conts[0], 2] = plan
    rgb, seg, *_ = c.frames(ep, clip)
    return c, ep, rgb, seg, plan, (h_hi, h_band, h_lo)


def test_hysteresis_in_the_band(band):
    c, ep, rgb, seg, plan, (h_hi, h_band, h_lo) = band
    st, (seen, cov, _) = c.track(rgb, seg, jax.random.PRNGKey(0))
    cube0 = np.asarray(c.task.slots("cube"))[0]
    colour = vocab.COLORS[int(ep.obj_color[cube0])]
    k = [i for i, d in enumerate(c.trk.descriptions(st)) if d.startswith(f"{colour} cube")][0]
    s = seen[:, k]                       # row t-1 is frame t
    h = np.asarray(plan[1:])
    first_band, hidden, second_band, found = (np.flatnonzero(h == x) for x in (h_band, h_lo, h_band, h_hi))
    first_band, second_band = first_band[first_band < hidden[0]], second_band[second_band > hidden[-1]]
    found = found[found > hidden[-1]]
    assert s[first_band].all()                      # seen, then in the band: still seen (above lost_below)
    assert not s[hidden].any() and (cov[hidden, k] >= 0).all()   # below lost_below: hidden by the container
    assert not s[second_band].any()                 # hidden, then in the band: not found (below found_above)
    assert (cov[second_band, k] >= 0).all()
    assert s[found].all() and (cov[found, k] == -1).all()        # above found_above: found, cover cleared


def test_highlight_from_pixels_and_descriptions():
    """PickHighlight: a white patch laid under one cube for a few frames is that cube's "highlighted"
    event, no other's; every object is named from its mask (cube colours, the button)."""
    c = Clip("PickHighlight")
    task = c.task
    ep = _episode(task, 0, lambda e: int(e.p["n_highlight"]) == 1)
    cubes, pats = np.asarray(task.slots("cube")), np.asarray(task.slots("target"))
    lit = int(np.flatnonzero(np.asarray(ep.p["highlight"]))[0])
    p0 = np.asarray(ep.obj_pos, np.float32)
    show = p0.copy()
    show[pats[lit]] = [p0[cubes[lit], 0], p0[cubes[lit], 1], 0.0]
    plan = [p0] * 4 + [show] * 6 + [p0] * 4
    active = np.asarray(ep.obj_active).copy()
    active[pats[lit]] = True                         # the patch's mocap disc (parked when not shown)
    rgb, seg, *_ = c.frames(ep, np.stack(plan), active)
    st, _ = c.track(rgb, seg, jax.random.PRNGKey(0))
    desc = c.trk.descriptions(st)
    mem = c.trk.memory(st, desc)
    active = [int(i) for i in cubes if bool(ep.obj_active[i])]
    want = sorted([f"{vocab.COLORS[int(ep.obj_color[i])]} cube (small {vocab.COLORS[int(ep.obj_color[i])]} cube)"
                   for i in active] + ["button (red button)"])
    assert sorted(desc) == want
    lit_desc = f"{vocab.COLORS[int(ep.obj_color[cubes[lit]])]} cube"
    for o in mem["objects"]:
        hl = [e["t"] for e in o.get("events", []) if e["kind"] == "highlighted"]
        if o["description"].startswith(lit_desc):
            assert hl and hl[0][0] >= 5 and hl[-1][1] <= 11, hl      # frames 5..10 (ticks 1-based)
        else:
            assert not hl, (o["description"], hl)
