"""``python -m ledger_jax.bench ledger [--episodes E --frames T --objects N] [--json]``

Interval extraction plus the co-location queries (placement counts for every object
pair, current covers, first and last target of every object) for E episodes x T frames
x N objects, jitted on the default JAX device (``--backend cpu|gpu`` to pick one),
against the plain NumPy reference loop (per-frame Python, as in the tests) in the same
run. Wall time and process CPU time (all threads) are both reported: on a shared,
loaded CPU the wall-time ratio understates the jitted code. The loop is too slow for the full batch here, so it is timed on ``--ref-episodes``
episodes and scaled linearly (reported as ``numpy_loop_scaled_from``). A vectorised
NumPy version of the same algorithm (whole arrays, no Python loop over frames) is timed
the same way as a second, stronger baseline.

Inputs are synthetic tracks: rests at random places joined by moves, sub-pixel jitter,
lost stretches (generated on the device, not timed).
"""
from __future__ import annotations

import argparse
import functools
import json
import platform
import sys
import time

import numpy as np

STILL_PX, MIN_LEN, R, NEAR_PX = 1.0, 5, 16, 12.8


def _parse(argv):
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.bench ledger", description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=4096)
    ap.add_argument("--frames", type=int, default=1500)
    ap.add_argument("--objects", type=int, default=16)
    ap.add_argument("--max-intervals", type=int, default=R)
    ap.add_argument("--ref-episodes", type=int, default=4, help="episodes the NumPy loop runs on (scaled)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--backend", choices=("default", "cpu", "gpu"), default="default")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object last")
    a = ap.parse_args(argv)
    for f in ("episodes", "frames", "objects", "max_intervals", "ref_episodes", "repeats"):
        if getattr(a, f) < 1:
            ap.error(f"--{f.replace('_', '-')}: must be >= 1, got {getattr(a, f)}")
    a.ref_episodes = min(a.ref_episodes, a.episodes)
    return a


def make_tracks(key, E, T, N):
    """Device-side synthetic tracks: positions float[E, N, T, 2], valid bool[E, N, T]."""
    import jax
    import jax.numpy as jnp
    k1, k2, k3, k4 = jax.random.split(key, 4)
    jump = jax.random.uniform(k1, (E, N, T)) < 0.02                   # a new place about every 50 frames
    seg = jnp.cumsum(jump, axis=-1)
    places = jax.random.uniform(k2, (E, N, 64, 2), minval=8.0, maxval=248.0)
    pos = jnp.take_along_axis(places, jnp.minimum(seg, 63)[..., None], axis=2)
    pos = pos + jax.random.uniform(k3, pos.shape, minval=-0.3, maxval=0.3)
    valid = jax.random.uniform(k4, (E, N, T)) > 0.03
    return pos.astype(jnp.float32), valid


def ledger_work(positions, valid, max_intervals):
    """Intervals + queries over all episodes: one jitted unit of work."""
    import jax
    import jax.numpy as jnp
    from ledger_jax.ledger import intervals as I
    from ledger_jax.ledger import queries as Q
    iv = I.stationary_intervals(positions, valid, still_px=STILL_PX, min_len=MIN_LEN, max_intervals=max_intervals)

    def per_episode(iv_e, pos_now, cov):
        counts, tgt = Q.episode_queries(iv_e, iv_e.count > 0, NEAR_PX, ns=(0, -1))
        return counts, Q.covered_by(cov, pos_now, NEAR_PX), tgt

    pos_now = positions[..., -1, :]
    cov = jnp.where(valid[..., -1], -1, 0).astype(jnp.int32)
    args = (iv, pos_now, cov)
    E = pos_now.shape[0]
    if jax.default_backend() == "cpu" and E % 16 == 0:      # cache-sized chunks on CPU
        chunked = jax.tree_util.tree_map(lambda a: a.reshape((E // 16, 16) + a.shape[1:]), args)
        out = jax.lax.map(lambda x: jax.vmap(per_episode)(*x), chunked)
        out = jax.tree_util.tree_map(lambda a: a.reshape((E,) + a.shape[2:]), out)
    else:
        out = jax.vmap(per_episode)(*args)
    return (iv,) + tuple(out)


# --- NumPy baselines --------------------------------------------------------------------

def numpy_loop(positions, valid, max_intervals):
    """Reference loop: per track, per frame (the tests' reference), then the queries in loops."""
    E, N, T, _ = positions.shape
    out = []
    for e in range(E):
        rests = []
        for i in range(N):
            p, v, rs, s = positions[e, i], valid[e, i], [], None
            for t in range(T + 1):
                linked = (0 < t < T and v[t] and v[t - 1] and np.hypot(*(p[t] - p[t - 1])) <= STILL_PX)
                if s is not None and not linked:
                    if t - s >= MIN_LEN:
                        rs.append((s, t - 1, p[s:t].mean(axis=0)))
                    s = None
                if t < T and v[t] and not linked:
                    s = t
            rests.append(rs[:max_intervals])
        def where_then(i, ej):                   # i's latest rest that began by ej
            before = [mi for si, _, mi in rests[i] if si <= ej]
            return before[-1] if before else None

        counts = np.zeros((N, N), int)
        tg = np.full((N, 2), -1)
        for j in range(N):
            hits = []
            for r, (_, ej, mj) in enumerate(rests[j]):
                best, bd = -1, np.inf
                for i in range(N):
                    w = where_then(i, ej) if i != j else None
                    if w is None:
                        continue
                    d = np.hypot(*(mj - w))
                    if d < NEAR_PX:
                        counts[j, i] += r >= 1
                        if d < bd:
                            best, bd = i, d
                if best >= 0:
                    hits.append(best)
            if hits:
                tg[j] = hits[0], hits[-1]
        out.append((rests, counts, tg))
    return out


def numpy_vectorised(positions, valid, max_intervals):
    """The device algorithm in whole-array NumPy (intervals only; queries are tiny)."""
    E, N, T, _ = positions.shape
    t = np.arange(T)
    step = np.sum(np.square(np.diff(positions, axis=2)), -1)
    linked = np.concatenate([np.zeros((E, N, 1), bool), valid[..., 1:] & valid[..., :-1] & (step <= STILL_PX ** 2)], -1)
    is_start = valid & ~linked
    is_end = valid & ~np.concatenate([linked[..., 1:], np.zeros((E, N, 1), bool)], -1)
    run_start = np.maximum.accumulate(np.where(is_start, t, -1), axis=-1)
    q_end = is_end & (t - run_start + 1 >= MIN_LEN)
    P = np.cumsum(np.where(valid[..., None], positions, 0.0), axis=2)
    ee, nn, tt = np.nonzero(q_end)
    rank = np.cumsum(q_end, -1)[ee, nn, tt] - 1
    keep = rank < max_intervals
    ee, nn, tt, rank = ee[keep], nn[keep], tt[keep], rank[keep]
    ss = run_start[ee, nn, tt]
    prev = np.where(ss[:, None] > 0, P[ee, nn, np.maximum(ss - 1, 0)], 0.0)
    mean = (P[ee, nn, tt] - prev) / (tt - ss + 1)[:, None]
    start = np.full((E, N, max_intervals), -1)
    start[ee, nn, rank] = ss
    m = np.zeros((E, N, max_intervals, 2))
    m[ee, nn, rank] = mean
    return start, m


def _time(fn, repeats):
    """(median wall s, min wall s, median process CPU s over all threads)."""
    ts, cs = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return float(np.median(ts)), float(np.min(ts)), float(np.median(cs))


def main(argv=None) -> int:
    a = _parse(list(sys.argv[1:] if argv is None else argv))
    import jax
    if a.backend != "default":
        try:
            jax.config.update("jax_default_device", jax.devices(a.backend)[0])
        except RuntimeError as err:
            print(f"error: --backend {a.backend}: no such JAX backend here ({err})", file=sys.stderr)
            return 2
    dev = jax.devices(a.backend)[0] if a.backend != "default" else jax.devices()[0]
    work = jax.jit(functools.partial(ledger_work, max_intervals=a.max_intervals))
    positions, valid = jax.jit(make_tracks, static_argnums=(1, 2, 3))(jax.random.PRNGKey(a.seed), a.episodes,
                                                                        a.frames, a.objects)
    jax.block_until_ready(positions)
    t0 = time.perf_counter()
    out = jax.block_until_ready(work(positions, valid))
    compile_s = time.perf_counter() - t0
    jax_med, jax_min, jax_cpu = _time(lambda: jax.block_until_ready(work(positions, valid)), a.repeats)

    E_ref = a.ref_episodes
    p_ref = np.asarray(positions[:E_ref], np.float64)
    v_ref = np.asarray(valid[:E_ref])
    c0, t0 = time.process_time(), time.perf_counter()
    ref = numpy_loop(p_ref, v_ref, a.max_intervals)
    loop_ref_s, loop_ref_cpu = time.perf_counter() - t0, time.process_time() - c0
    loop_s = loop_ref_s * a.episodes / E_ref
    E_vec = min(a.episodes, max(E_ref, 64))
    p_vec = np.asarray(positions[:E_vec])
    v_vec = np.asarray(valid[:E_vec])
    vec_med, _, _ = _time(lambda: numpy_vectorised(p_vec, v_vec, a.max_intervals), 2)
    vec_s = vec_med * a.episodes / E_vec

    # the jitted result agrees with the loop on the reference episodes
    iv, counts, _, tgt = jax.device_get(out)
    agree = True
    for e, (rests, c, tg) in enumerate(ref):
        for i, rs in enumerate(rests):
            got = [int(s) for s in iv.start[e, i] if s >= 0]
            agree &= got == [s for s, _, _ in rs]
        agree &= bool(np.array_equal(counts[e], c)) and bool(np.array_equal(tgt[e], tg))

    frames = a.episodes * a.objects * a.frames
    res = {
        "benchmark": "ledger", "device": str(dev), "platform": dev.platform,
        "device_kind": getattr(dev, "device_kind", ""), "host": platform.node(),
        "episodes": a.episodes, "frames": a.frames, "objects": a.objects, "max_intervals": a.max_intervals,
        "track_frames": frames, "jax_s": jax_med, "jax_min_s": jax_min, "jax_compile_s": compile_s,
        "jax_track_frames_per_s": frames / jax_med,
        "jax_process_cpu_s": jax_cpu, "numpy_loop_process_cpu_s": loop_ref_cpu * a.episodes / E_ref,
        "speedup_vs_numpy_loop_cpu_time": loop_ref_cpu * a.episodes / E_ref / jax_cpu,
        "numpy_loop_s": loop_s, "numpy_loop_scaled_from": {"episodes": E_ref, "seconds": loop_ref_s},
        "numpy_vectorised_s": vec_s, "numpy_vectorised_scaled_from": {"episodes": E_vec, "seconds": vec_med},
        "speedup_vs_numpy_loop": loop_s / jax_med, "speedup_vs_numpy_vectorised": vec_s / jax_med,
        "agrees_with_numpy_loop": bool(agree), "jax_version": jax.__version__,
    }
    if not a.json:
        print(f"ledger: {a.episodes} episodes x {a.frames} frames x {a.objects} objects on {dev}")
        print(f"  jitted intervals + queries: {jax_med * 1e3:.1f} ms (min {jax_min * 1e3:.1f}, "
              f"compile {compile_s:.1f} s)")
        print(f"  NumPy loop: {loop_s:.1f} s (scaled from {E_ref} episodes, {loop_ref_s:.2f} s) -> "
              f"{loop_s / jax_med:.0f}x wall, {res['speedup_vs_numpy_loop_cpu_time']:.0f}x process CPU time")
        print(f"  NumPy vectorised: {vec_s:.2f} s (scaled from {E_vec} episodes) -> {vec_s / jax_med:.1f}x")
        print(f"  agrees with the NumPy loop on {E_ref} episodes: {agree}")
    print(json.dumps(res))
    return 0 if agree else 1
