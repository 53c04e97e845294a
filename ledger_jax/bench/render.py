"""Renderer throughput: ``python -m ledger_jax.bench render --backend {cpu,mjx} --worlds N --res 256 [--json]``.

Times one jitted render of N worlds producing RGB + segmentation (depth is dropped, so XLA prunes
its output) on task-like scenes: every object slot of the scene placed on the table in a jittered
grid, a different layout per world, the arm at home. Poses come from C MuJoCo forward kinematics on
the host; only the render is timed. Two paths (``--path``, both by default with ``--cull pairs``, in
the same process): ``batch`` is ``Renderer.render_batch`` (work lists sized to the batch,
``--batch-frac``), ``per-world`` a ``jax.vmap`` of ``Renderer.render`` (the only one for ``--cull tiles``).
``--backend cpu`` runs JAX on the CPU; ``mjx`` on the accelerator (errors if there is none).
Prints a human summary per path, and with ``--json`` one JSON object as the last line: the first
path's timing at top level (``path`` names it), the per-world one under ``per_world`` when both ran.
Each path reports ``overflow`` (some world's work lists dropped items: geoms or shadows missing from
its picture; also warned on stderr), ``overflow_tiles_max`` (the most dropped per world), the
camera's per-world capacities ``pair_cap`` and the most items any world asked for (``items_max``,
per-world path) or the batch's items (``batch_items``, batch path).
"""
from __future__ import annotations

import argparse
import difflib
import json
import sys
import time

import numpy as np



def _check_scene_name(name: str) -> None:  # host
    from envs import TASKS
    valid = ["library", "demo", *TASKS]
    if name not in valid:
        close = difflib.get_close_matches(name, valid, n=len(valid), cutoff=0.0)
        raise SystemExit(f"error: --scene {name!r} unknown (valid: {', '.join(close)})")


def _batch_frac(text: str):  # host: argparse type of --batch-frac
    """``F`` -> float, ``KEY=F,KEY=F`` -> dict (keys checked by the Renderer)."""
    try:
        if "=" not in text:
            return float(text)
        return {k.strip(): float(v) for k, v in (item.split("=", 1) for item in text.split(","))}
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a fraction F or KEY=F,KEY=F") from None


def diff_stats(a, b):
    """What two batches of pictures ``(rgb, depth, seg)`` differ by, as scalars (jnp; jit-able):
    pixels whose segmentation differs, and where both see the same id the largest depth and RGB
    differences and the pixels whose RGB differs by more than 8 levels."""
    import jax.numpy as jnp
    (ra, da, sa), (rb, db, sb) = a, b
    same = sa == sb
    rgb = jnp.abs(jnp.asarray(ra, jnp.int32) - jnp.asarray(rb, jnp.int32)).max(axis=-1)
    return {"seg_pixels_differ": jnp.sum(~same), "seg_frac_differ": jnp.mean(~same),
            "depth_max_abs_same_id": jnp.max(jnp.where(same, jnp.abs(da - db), 0.0)),
            "rgb_max_abs_same_id": jnp.max(jnp.where(same, rgb, 0)),
            "rgb_pixels_over_8": jnp.sum(same & (rgb > 8))}


def picture_diff(rend_a, rend_b, camera, xpos, xquat, rgba):
    """``diff_stats`` of two renderers' ``render_batch`` pictures of the same worlds, reduced on the
    device (only scalars come back)."""
    import jax

    def diff(p, q, c):
        return diff_stats(*(r.render_batch(p, q, c, camera)[:3] for r in (rend_a, rend_b)))
    out = jax.device_get(jax.jit(diff)(xpos, xquat, rgba))
    return {k: (float(v) if np.asarray(v).dtype.kind == "f" else int(v)) for k, v in out.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.bench render", description=__doc__.split("\n")[0])
    ap.add_argument("--backend", choices=("cpu", "mjx"), default="cpu")
    ap.add_argument("--worlds", type=int, default=8)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--scene", default="library", help="library | demo | a task name from envs.TASKS; several, "
                    "comma-separated, are benched one after another in this process (a JSON line each)")
    ap.add_argument("--camera", default="front")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--tile", type=int, default=None, help="pixel tile side (default: the renderer's, 8)")
    ap.add_argument("--k-cull", type=int, default=None, help="candidates per tile for every geom type "
                    "(default: the renderer's per-type capacities)")
    ap.add_argument("--k-shadow", type=int, default=4)
    ap.add_argument("--tile-chunk", type=int, default=64)
    ap.add_argument("--no-shadows", action="store_true")
    ap.add_argument("--cull", choices=("tiles", "pairs"), default="pairs",
                    help="tiles: fixed candidates per tile; pairs: compacted (tile, geom) work lists")
    ap.add_argument("--path", choices=("both", "batch", "per-world"), default=None,
                    help="batch: Renderer.render_batch; per-world: jax.vmap(Renderer.render); both (the default "
                    "with --cull pairs; --cull tiles has only per-world)")
    ap.add_argument("--batch-frac", type=_batch_frac, default=None, metavar="F|KEY=F,...",
                    help="render_batch's work lists: this fraction of the per-world pair capacities per world, "
                    "for every type (F) or for some (e.g. capsule=0.1,shadow_capsule=0.6; keys as pair_cap); "
                    "default: the renderer's DEFAULT_BATCH_FRAC")
    ap.add_argument("--impl", choices=("xla", "fused", "both"), default="xla",
                    help="xla: the renderer's XLA program; fused: one Pallas kernel per image tile "
                    "(envs.render.fused; batch path only, needs --cull pairs and a power-of-two --tile); "
                    "both: the fused kernel timed first, then the XLA batch path in the same process, and "
                    "their pictures compared (fused_vs_xla, picture_diff)")
    ap.add_argument("--num-warps", type=int, default=4, help="--impl fused on a GPU: warps per tile program")
    ap.add_argument("--profile", default=None, metavar="DIR",
                    help="trace 3 calls with jax.profiler into DIR and summarise the device kernels")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    if args.path is None:
        args.path = "both" if args.cull == "pairs" else "per-world"
    if args.impl in ("fused", "both"):
        if args.path == "per-world":
            raise SystemExit("error: --impl fused has only the batch path (one kernel over the batch)")
        args.path = "batch"
    if args.cull != "pairs" and args.path != "per-world":
        raise SystemExit(f"error: --path {args.path} needs --cull pairs (render_batch); "
                         "--cull tiles has only per-world")

    import jax
    from envs.physics import enable_compilation_cache

    enable_compilation_cache()

    if args.backend == "cpu":
        device = jax.devices("cpu")[0]
    else:
        accel = [dev for dev in jax.devices() if dev.platform != "cpu"]
        if not accel:
            raise SystemExit("error: --backend mjx needs an accelerator; jax sees only "
                             f"{[str(dev) for dev in jax.devices()]}")
        device = accel[0]
    names = [n for n in args.scene.split(",") if n]
    if not names:
        raise SystemExit("error: --scene: no scene named")
    for name in names:   # every name checked before the first is benched
        _check_scene_name(name)
    for scene_name in names:   # one process, scene after scene (each its own compile and timing)
        result = _one_scene(args, scene_name, device)
        if args.json:
            print(json.dumps(result))
    return 0


def _one_scene(args, scene_name, device):  # host: build, time and compare one scene -> the JSON row
    import jax
    import jax.numpy as jnp
    from envs.render import RenderConfig, Renderer
    from envs.render.batch import BATCH_PATHS

    from envs.render.scenes import scene_by_name, world_poses
    scene = scene_by_name(scene_name)
    try:
        tile = {} if args.tile is None else {"tile": args.tile}
        def make(impl):
            return Renderer(scene, RenderConfig(args.res, args.res, **tile, k_cull=args.k_cull, k_shadow=args.k_shadow,
                                                tile_chunk=args.tile_chunk, shadows=not args.no_shadows,
                                                cull=args.cull, batch_frac=args.batch_frac,
                                                impl=impl, num_warps=args.num_warps))
        rend = make("fused" if args.impl == "both" else args.impl)
        rend_xla = make("xla") if args.impl == "both" else None
        rend.camera(args.camera)  # validates the name
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    xpos, xquat = world_poses(scene, args.worlds)
    rgba = np.broadcast_to(np.asarray(scene.geom_rgba, np.float32), (args.worlds,) + scene.geom_rgba.shape)
    xpos, xquat, rgba = (jax.device_put(np.ascontiguousarray(a), device) for a in (xpos, xquat, rgba))

    def per_world(p, q, c):
        def one(p, q, c):
            rgb, _, seg, dropped, info = rend.render_debug(p, q, c, args.camera)
            return rgb, seg, dropped, info
        rgb, seg, dropped, info = jax.vmap(one)(p, q, c)
        return rgb, seg, dropped, jax.tree.map(jnp.max, info)   # per key: the most any world asked for

    def batch(p, q, c, rend=rend):
        rgb, _, seg, dropped, info = rend.render_batch_debug(p, q, c, args.camera)
        return rgb, seg, dropped, info

    def timed(name, fn, rend=rend):  # host: compile, then args.iters timed calls (inputs live on `device`)
        fn = jax.jit(fn)
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(xpos, xquat, rgba))
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.iters):
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn(xpos, xquat, rgba))
            times.append(time.perf_counter() - t0)
        best = min(times)
        fps = args.worlds / best
        dropped = int(np.max(np.asarray(out[2])))
        # overflow: some world dropped work items (pairs; geoms or shadows missing from its picture)
        # or overflowed a tile's candidates (tiles); overflow_tiles_max keeps its old name for both
        res = {"path": name, "first_call_s": round(compile_s, 3), "step_s_best": round(best, 6),
               "step_s_median": round(float(np.median(times)), 6), "frames_per_s": round(fps, 1),
               "pixels_per_s": round(fps * args.res * args.res, 1),
               "overflow_tiles_max": dropped, "overflow": dropped > 0}
        info = jax.device_get(out[3])
        culled = [k for k in info if k not in ("path", "overflow")]   # the scene's culled types, shadow_ keys
        if args.cull == "pairs":
            res["pair_cap"] = {k: rend.pair_caps(args.camera)[k] for k in culled}
        if name == "batch":
            caps = rend.batch_caps(args.worlds, args.camera)
            res.update(batch_path_taken=BATCH_PATHS[int(info["path"])],
                       batch_frac={k: rend.batch_frac[k] for k in culled},
                       batch_cap={k: caps[k] for k in culled},
                       batch_items={k: int(np.max(info[k])) for k in culled})   # -1: not counted (per-world
            # path); fused: the most any world asked for (its lists are per world)
        elif args.cull == "pairs":
            res["items_max"] = {k: int(info[k]) for k in culled}       # per world, over the batch
        if dropped:
            print(f"warning: render {name}: work lists dropped up to {dropped} items per world "
                  f"(pair_cap {res.get('pair_cap')}, items {res.get('items_max', res.get('batch_items'))})",
                  file=sys.stderr)
        print(f"render[{args.backend}:{getattr(device, 'device_kind', device.platform)}] {name} {scene_name}/"
              f"{args.camera} {args.worlds} worlds {args.res}x{args.res}: {fps:,.0f} frames/s, "
              f"{fps * args.res ** 2 / 1e9:.3f} Gpx/s (first call {compile_s:.1f}s, best step {best * 1e3:.2f} ms)"
              + (f", lists: {res['batch_path_taken']}" if name == "batch" else ""))
        return fn, res

    runs = []
    if args.path in ("both", "batch"):
        runs.append(timed("batch", batch))
    if rend_xla is not None:   # --impl both: the XLA batch path on the same inputs, then the pictures compared
        runs.append(timed("batch", lambda p, q, c: batch(p, q, c, rend_xla), rend_xla))
    if args.path in ("both", "per-world"):
        runs.append(timed("per_world", per_world))
    fn, first = runs[0]
    profile = None
    if args.profile:
        from ledger_jax.bench.profiling import profile_calls
        profile = profile_calls(lambda: fn(xpos, xquat, rgba), args.profile, calls=3)
    result = {
        "bench": "render", "backend": args.backend, "device": str(device),
        "device_kind": getattr(device, "device_kind", device.platform), "scene": scene_name,
        "camera": args.camera, "worlds": args.worlds, "res": args.res, "ngeom_drawn": int(len(rend.geom_ids)),
        "shadows": not args.no_shadows, "tile": rend.tile, "k_cull": args.k_cull, "k_shadow": args.k_shadow,
        "tile_chunk": args.tile_chunk, "cull": args.cull, "impl": args.impl,
        **({"num_warps": args.num_warps} if args.impl in ("fused", "both") else {}), **first,
    }
    if rend_xla is not None:
        other = runs[1][1]
        result["xla"] = {k: v for k, v in other.items() if k != "path"}
        result["fused_vs_xla"] = round(first["frames_per_s"] / other["frames_per_s"], 3)
        result["picture_diff"] = picture_diff(rend, rend_xla, args.camera, xpos, xquat, rgba)
    elif len(runs) == 2:
        other = runs[1][1]
        result["per_world"] = {k: v for k, v in other.items() if k != "path"}
        result["batch_vs_per_world"] = round(first["frames_per_s"] / other["frames_per_s"], 3)
    if profile is not None:
        result["profile"] = profile
    return result

