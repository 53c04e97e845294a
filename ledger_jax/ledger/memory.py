"""# host: the MEMORY JSON the planner reads, in the paper appendix's shape and layout.

``{"objects": [{"id", "description", "position": [x, y], "visible", "covered_since",
"rests": [{"t": [start, end], "position": [x, y]}], "events" (only when any)}],
"near_px", "demonstration"}``

Conventions: ticks are 1-based (frame index + 1, inclusive ends); positions are image
[x, y] rounded to 0.1 px; ``covered_since`` is a tick or null; ``demonstration`` is the
transcript string, or null when the episode has no demonstration. Appearance events are
``{"t": [start, end], "kind": kind}`` (an extension of the paper's record).

:func:`memory_dict` builds the object from one episode's arrays (numpy or device arrays
of a single episode); :func:`memory_text` lays it out like the appendix (one key group
per line, rests aligned); ``json.loads(memory_text(d)) == d``.
"""
from __future__ import annotations

import json
from typing import Mapping, Optional, Sequence

import numpy as np


def _r1(v) -> float:
    return round(float(v) + 0.0, 1)


def _xy(p) -> list:
    return [_r1(p[0]), _r1(p[1])]


def memory_dict(*, ids: Sequence[str], descriptions: Sequence[str], position, visible, covered_since,
                rest_start, rest_end, rest_mean, near_px: float, demonstration: Optional[str] = None,
                events: Optional[Sequence[Sequence[Mapping]]] = None) -> dict:
    """The ledger of one episode.

    position float[N, 2], visible bool[N], covered_since int[N] (0-based frame, -1 = not
    covered); rest_start/rest_end int[N, R] (0-based, -1 = unused slot), rest_mean
    float[N, R, 2]; events: per object a list of {"t": [s, e] (0-based), "kind"}."""
    position = np.asarray(position, np.float64)
    visible = np.asarray(visible, bool)
    covered_since = np.asarray(covered_since)
    rs, re, rm = np.asarray(rest_start), np.asarray(rest_end), np.asarray(rest_mean, np.float64)
    N = len(ids)
    for name, a, shape in (("descriptions", np.asarray(descriptions, object), (N,)), ("position", position, (N, 2)),
                           ("visible", visible, (N,)), ("covered_since", covered_since, (N,)),
                           ("rest_end", re, rs.shape), ("rest_mean", rm, rs.shape + (2,))):
        if a.shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if rs.ndim != 2 or rs.shape[0] != N:
        raise ValueError(f"rest_start: expected shape ({N}, R), got {rs.shape}")
    if events is not None and len(events) != N:
        raise ValueError(f"events: expected one list per object ({N}), got {len(events)}")
    objs = []
    for i in range(N):
        o = {"id": str(ids[i]), "description": str(descriptions[i]), "position": _xy(position[i]),
             "visible": bool(visible[i]),
             "covered_since": int(covered_since[i]) + 1 if covered_since[i] >= 0 else None,
             "rests": [{"t": [int(rs[i, k]) + 1, int(re[i, k]) + 1], "position": _xy(rm[i, k])}
                       for k in range(rs.shape[1]) if rs[i, k] >= 0]}
        ev = list(events[i]) if events is not None else []
        if ev:
            o["events"] = [{"t": [int(e["t"][0]) + 1, int(e["t"][1]) + 1], "kind": str(e["kind"])} for e in ev]
        objs.append(o)
    return {"objects": objs, "near_px": _r1(near_px), "demonstration": demonstration}


def memory_text(d: Mapping) -> str:
    """Lay out a memory dict like the paper's appendix (valid JSON)."""
    dumps = json.dumps
    tw = max([len(dumps(r["t"])) for o in d["objects"] for r in o["rests"]] or [0]) + 1
    lines = ['{"objects": [']
    for n, o in enumerate(d["objects"]):
        lines.append(f'  {{"id": {dumps(o["id"])}, "description": {dumps(o["description"])}, '
                     f'"position": {dumps(o["position"])},')
        lines.append(f'   "visible": {dumps(o["visible"])}, "covered_since": {dumps(o["covered_since"])},')
        rests = [f'{{"t": {(dumps(r["t"]) + ",").ljust(tw)} "position": {dumps(r["position"])}}}' for r in o["rests"]]
        tail = "}" if "events" not in o else ","
        if not rests:
            lines.append(f'   "rests": []{tail}')
        else:
            pad = " " * len('   "rests": [')
            for k, r in enumerate(rests):
                head = '   "rests": [' if k == 0 else pad
                lines.append(head + r + ("," if k < len(rests) - 1 else "]" + tail))
        if "events" in o:
            lines.append(f'   "events": {dumps(o["events"])}}}')
        lines[-1] += "," if n < len(d["objects"]) - 1 else "],"
    if not d["objects"]:
        lines[-1] += "],"
    lines.append(f' "near_px": {dumps(d["near_px"])},')
    lines.append(f' "demonstration": {dumps(d["demonstration"])}}}')
    return "\n".join(lines)
