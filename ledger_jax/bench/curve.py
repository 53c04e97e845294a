"""``python -m ledger_jax.bench curve RUN... --out DIR [--json]``: success against training steps.

Each RUN is a sweep output directory (or episodes file) of a learned policy; every episode record
names the weights it ran with (``checkpoint``: path, step, ...). The episodes are grouped by that
step (and by the row's planner), each group aggregated as the sweep does (``results.aggregate``:
unassisted successes per task, suite means over the tasks run, Avg), and written as
``DIR/curve.md`` (one table per row: step, episodes, tasks, the suites, Avg), ``DIR/curve.json``
and ``DIR/curve.png`` (Avg and each suite against the step, one panel per row). Episodes run with
no checkpoint (a scripted policy, random weights) are refused: a curve needs the step.
Host code only; no JAX.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Dict, List, Mapping, Sequence

from ledger_jax import results as R
from ledger_jax.bench.compare import records

ROW_NAMES = {"oracle": "Oracle", "ledger": "Ledger", "tracker-only": "Tracker", "none": "FrameSamp"}


def load(path: str) -> List[Dict[str, Any]]:
    """Episode records of a sweep directory or episodes file (``compare.records``), each (planner,
    step, episode) once."""
    seen = {}
    for r in records(path):
        seen[(r.get("planner"), checkpoint_step(r)) + tuple(R.episode_key(r))] = r
    return list(seen.values())


def checkpoint_step(rec: Mapping[str, Any]) -> int:
    ck = rec.get("checkpoint")
    if not isinstance(ck, Mapping) or ck.get("step") is None:
        raise ValueError(f"episode {R.episode_key(rec)}: no 'checkpoint' with a 'step' in its record (a curve "
                         "needs episodes of a trained checkpoint: --policy pi05 --checkpoint RUN)")
    return int(ck["step"])


def curve(records: Sequence[Mapping[str, Any]]) -> Dict[str, List[Dict[str, Any]]]:
    """{row: [{step, episodes, tasks, suites, avg}, ...] by step} from episode records."""
    from envs.tasks import TASKS
    groups: Dict[str, Dict[int, List[Mapping[str, Any]]]] = {}
    for r in records:
        row = ROW_NAMES.get(r.get("planner"), r.get("planner") or "?")
        groups.setdefault(row, {}).setdefault(checkpoint_step(r), []).append(r)
    out: Dict[str, List[Dict[str, Any]]] = {}
    for row, by_step in groups.items():
        points = []
        for step in sorted(by_step):
            rs = by_step[step]
            suites = {t: TASKS[t].suite if t in TASKS else "?" for t in {r["task"] for r in rs}}
            agg = R.aggregate(rs, suites)
            points.append({"step": step, "episodes": agg["episodes"], "tasks": len(agg["tasks"]),
                           "suites": agg["suites"], "avg": agg["avg"]})
        out[row] = points
    return out


def table(points_by_row: Mapping[str, List[Mapping[str, Any]]]) -> str:
    """Markdown: per row, success (%) per suite and Avg against the training step."""
    lines = []
    suites = R.suite_order()
    for row, points in points_by_row.items():
        lines += [f"**{row}**", "", "| step | episodes | tasks | " + " | ".join(suites) + " | Avg |",
                  "|---|---|---|" + "---|" * (len(suites) + 1)]
        for p in points:
            cells = [R._pct(p["suites"].get(s)) if s in p["suites"] else "-" for s in suites]
            lines.append(f"| {p['step']} | {p['episodes']} | {p['tasks']} | " + " | ".join(cells)
                         + f" | {R._pct(p['avg'])} |")
        lines.append("")
    return "\n".join(lines)


def plot(points_by_row: Mapping[str, List[Mapping[str, Any]]], path: str) -> None:  # host
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = list(points_by_row)
    fig, axes = plt.subplots(1, len(rows), figsize=(4.2 * len(rows), 3.4), squeeze=False)
    for ax, row in zip(axes[0], rows):
        pts = points_by_row[row]
        steps = [p["step"] for p in pts]
        ax.plot(steps, [100 * p["avg"] for p in pts], "k-o", label="Avg", lw=2)
        for s in R.suite_order():
            ys = [(p["step"], 100 * p["suites"][s]) for p in pts if s in p["suites"]]
            if ys:
                ax.plot(*zip(*ys), "-o", label=s, ms=3, lw=1)
        ax.set_title(row)
        ax.set_xlabel("training step")
        ax.set_ylabel("success (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    R.atomic_write(path, _png(fig))
    plt.close(fig)


def _png(fig) -> bytes:
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


def main(argv: List[str] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.bench curve",
                                 description="success against training steps, from sweeps of checkpoints")
    ap.add_argument("runs", nargs="+", help="sweep output directories or episodes .jsonl files")
    ap.add_argument("--out", required=True, help="folder for curve.md, curve.json, curve.png")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        recs = [r for path in args.runs for r in load(path)]
        if not recs:
            raise ValueError(f"no episodes in {', '.join(args.runs)}")
        pts = curve(recs)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    R.atomic_write(os.path.join(args.out, "curve.md"), table(pts))
    R.atomic_write(os.path.join(args.out, "curve.json"), json.dumps(pts, indent=2))
    try:
        plot(pts, os.path.join(args.out, "curve.png"))
    except ImportError as e:  # matplotlib missing: the table and JSON are still written
        print(f"curve.png not written ({e})", file=sys.stderr)
    print(table(pts))
    if args.json:
        print(json.dumps({"bench": "curve", "rows": pts}))
    return 0
