"""Capacity sizing of the renderer (host, static): candidates per tile (``cull="tiles"``), work items
per world and camera (``cull="pairs"``), and the batch lists' share of them (``render_batch``).
"""
from __future__ import annotations

import difflib
from typing import Any, Dict, Optional

import numpy as np


DEFAULT_K_CULL = {"box": 8, "capsule": 6, "cylinder": 4, "sphere": 4, "ellipsoid": 4}


def k_per_type(k_cull) -> Dict[str, int]:
    """Candidate capacity per culled geom type from None (defaults), an int (all types) or a dict."""
    if k_cull is None:
        return dict(DEFAULT_K_CULL)
    if isinstance(k_cull, (int, np.integer)):
        return {t: int(k_cull) for t in DEFAULT_K_CULL}
    bad = [t for t in k_cull if t not in DEFAULT_K_CULL]
    if bad:
        close = difflib.get_close_matches(bad[0], list(DEFAULT_K_CULL), n=len(DEFAULT_K_CULL), cutoff=0.0)
        raise ValueError(f"k_cull: unknown geom type {bad[0]!r} (valid: {', '.join(close)})")
    return {**DEFAULT_K_CULL, **{t: int(v) for t, v in k_cull.items()}}


# Work items (tile, geom) per world for cull="pairs" at tile 8 (scaled by (8 / tile)**2; sized at
# 256x256), per camera kind. Shadow work is keyed ``shadow_<type>``. Measured (CPU) on the 16 task
# scenes at 256x256, test episodes 38 and 0, at reset and with the arm reaching (gripper pointing
# down): the TCP at each on-table object's origin and 5 / 15 cm above it, and towards the front camera
# at x 0.165 m and 0.2 m (reached to within 1 cm), 12 cm up; 840 worlds. Most items any world needed,
# tile 8 / 16:
# * DEFAULT_PAIR_CAP, cameras fixed in the world (the front camera): boxes 1,214 / 481 (VideoUnmask,
#   whose 95 boxes get PAIRS_PER_GEOM), the arm's capsules 1,603 / 440 (reaching towards the camera,
#   x ~0.19 m; 1,300 at x 0.165 m: hence 2,048, not 1,024), cylinders 417 / 158 (PatternLock), shadow
#   boxes 1,667 / 1,030 (VideoUnmask), shadow capsules 719 / 300, shadow cylinders 451 / 275.
# * MOVING_PAIR_CAP, cameras on a moving body (the wrist camera on the hand, looking down past the
#   fingers at what the arm reaches for): near geoms fill its view. Boxes 2,504 / 796 (VideoUnmask's
#   containers), capsules 660 / 187 (RouteStick's stick), cylinders 1,294 / 417 (PatternLock), shadow
#   boxes 1,835 / 980 (VideoUnmask), shadow capsules 2,528 / 665 (the arm between the light and what
#   the camera sees), shadow cylinders 650 / 292. Its capacities also cover the larger counts an
#   earlier, wider sample reported (random and IK poses all over the table, tile 8: boxes 4,309,
#   cylinders 2,096, shadow boxes 2,302, shadow capsules 2,968; not re-run).
# No task scene has culled spheres or ellipsoids. Every scene gets at least PAIRS_PER_GEOM items per
# geom of a type (tile 8; scaled by 8 / tile): VideoUnmask's hard episodes (15 containers, 95 boxes)
# get 3,040 box items on the front camera; 32 leaves the object-library scene's 37 boxes at the
# default. A list that still overflows drops its last items and counts them (``render_debug`` /
# ``render_batch_debug``: dropped, info["overflow"]; the bench's JSON).
PAIRS_PER_GEOM = 32
DEFAULT_PAIR_CAP = {"box": 1280, "capsule": 2048, "cylinder": 1536, "sphere": 256, "ellipsoid": 128,
                    "shadow_box": 1536, "shadow_capsule": 1536, "shadow_cylinder": 1536, "shadow_sphere": 384,
                    "shadow_ellipsoid": 128}
MOVING_PAIR_CAP = {"box": 6144, "capsule": 1536, "cylinder": 3072, "sphere": 256, "ellipsoid": 128,
                   "shadow_box": 3072, "shadow_capsule": 4096, "shadow_cylinder": 1536, "shadow_sphere": 384,
                   "shadow_ellipsoid": 128}


def pair_caps(cap, tile: int, counts: Optional[Dict[str, int]] = None,
               base: Dict[str, int] = DEFAULT_PAIR_CAP) -> Dict[str, int]:
    """Per culled type (and ``shadow_<type>``) the work-item capacity of ``cull="pairs"``: the
    camera's defaults ``base`` (``DEFAULT_PAIR_CAP`` or ``MOVING_PAIR_CAP``), raised to
    ``PAIRS_PER_GEOM`` items per geom of the type for scenes with many of them (``counts``: culled
    geoms per type), both scaled to the tile size; ``cap``: one int for all, or a dict overriding some."""
    # a geom of s pixels overlaps ~(s / tile + 1)^2 tiles: the defaults (sized on large scene totals)
    # scale with the tile area, the per-geom allowance (small geoms, ~ one tile wide) with its side
    scale = (8.0 / tile) ** 2
    counts = counts or {}
    out = {t: max(16, int(np.ceil(v * scale)),
                  int(np.ceil(PAIRS_PER_GEOM * counts.get(t.removeprefix("shadow_"), 0) * 8.0 / tile)))
           for t, v in base.items()}
    out = override(out, cap, "pair_cap", int)
    for t, v in out.items():
        if v <= 0:
            raise ValueError(f"pair_cap[{t!r}]={v}: must be a positive integer")
    return out


def override(base: Dict[str, Any], value, field: str, cast) -> Dict[str, Any]:
    """``base`` with ``value`` applied: None keeps it, a number replaces every entry, a dict some
    (its keys checked against ``base``'s; ``field`` names the argument in the error)."""
    if isinstance(value, (int, float, np.integer, np.floating)):
        return {k: cast(value) for k in base}
    if value is None:
        return dict(base)
    bad = [k for k in value if k not in base]
    if bad:
        close = difflib.get_close_matches(bad[0], list(base), n=len(base), cutoff=0.0)
        raise ValueError(f"{field}: unknown key {bad[0]!r} (valid: {', '.join(close)})")
    return {**base, **{k: cast(v) for k, v in value.items()}}


# Fraction of the per-world capacity that ``render_batch`` reserves per world in its batch work lists
# (``Renderer.batch_caps``); a batch that needs more falls back to the per-world lists. Sized on the
# most any task scene (and the bench's object library) uses on average per world, front camera, tile 8
# and 16, arm at home or reaching 0.12-0.4 m over the table, with ~20% headroom: boxes 0.44 (library),
# capsules 0.49 (arm reaching; 0.02 at home), cylinders 0.18 (PatternLock), shadow boxes 0.62, shadow
# capsules 0.65 (tile 16: 0.96, which falls back), shadow cylinders 0.32. No scene has culled spheres
# or ellipsoids. Those were measured with the earlier capacities (capsules 1,024) and culling (the
# screen rectangle alone, bounding spheres across the light), which kept a superset of today's items
# (but for the 10 um rounding margin), so no more items are needed now. The capsule fraction was 0.6
# of 1,024: 0.3 of 2,048 keeps the front camera's batch lists the same size. Cameras on a moving body
# take the same fractions of their larger capacities (not measured there; the fallback covers it).
DEFAULT_BATCH_FRAC = {"box": 0.55, "capsule": 0.3, "cylinder": 0.25, "sphere": 0.5, "ellipsoid": 0.5,
                      "shadow_box": 0.75, "shadow_capsule": 0.8, "shadow_cylinder": 0.4, "shadow_sphere": 0.5,
                      "shadow_ellipsoid": 0.5}


def batch_fracs(frac) -> Dict[str, float]:
    """Per key of ``pair_cap`` the ``render_batch`` fraction: None (defaults), one float for all or a
    dict overriding some."""
    out = override(DEFAULT_BATCH_FRAC, frac, "batch_frac", float)
    for k, v in out.items():
        if not v > 0:
            raise ValueError(f"batch_frac[{k!r}]={v}: must be a positive fraction of pair_cap (at most 1 is useful)")
    return out
