"""Sweep outputs: episodes.jsonl (source of truth), results.json, table.md, variance.md, summary.png.

Host code. ``episodes.jsonl`` is appended one flushed+fsynced line per finished episode, so
an interrupted sweep loses nothing finished and ``--resume`` skips those episodes. The other
files are derived from it and written atomically (temp file + ``os.replace``), so a kill never
leaves a half-written results file.

Honest numbers: an episode in which a privileged part ran (:data:`ASSISTS`: the oracle expert
executed a deferral, ground-truth tracks fed a decision, ground-truth subgoals) is *assisted*.
``success_rate`` counts unassisted successes only; ``assisted_rate`` (assisted successes) stands
beside it; suite means and Avg are over ``success_rate``. The run's privilege settings
(:func:`run_settings`: planner, policy, perception, deferral, transcript) head table.md and
title summary.png, whose bars draw the assisted part hatched. Records written before these
fields existed still load: :func:`episode_assists` derives what ran from their other fields
(those runs always read ground-truth tracks).

Identity errors: a grounded decision whose executed target (``decisions[i]["target_slot"]``,
the object the subgoal's pixel lands on) is not the object the oracle would have chosen for the
same step (``decisions[i]["oracle_slot"]``); counted over decisions that carry both.
"""
from __future__ import annotations

import json
import math
import os
import platform
import tempfile
import warnings
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

def suite_order() -> Tuple[str, ...]:
    """The suites in the paper's order (the task registry's ``SUITES``)."""
    from envs.tasks.base import SUITES
    return tuple(SUITES)


def task_order() -> Tuple[str, ...]:
    """The tasks in the paper's column order (Table 1): the order of the registry ``envs.TASKS``."""
    import envs
    return tuple(envs.TASKS)


def short(task: str) -> str:
    """A task's column name in the tables (the task's ``short``; the name itself for a task the
    registry does not know)."""
    import envs
    return getattr(envs.TASKS.get(task), "short", "") or task


# What can assist an episode (the privileged parts of the harness), in the record's "assists" list.
ASSISTS = ("expert", "perception", "planner")
ASSIST_MEANING = {"expert": "the oracle expert executed a deferral", "perception": "ground-truth tracks fed a decision",
                  "planner": "ground-truth subgoals"}
PERCEPTIONS = {"oracle": "oracle (simulator tracks)", "pixels": "pixels (rendered frames, identity-free masks)"}
DEFERRALS = {"oracle": "oracle expert", "hold": "hold still"}


def episode_key(rec: Mapping[str, Any]) -> Tuple[str, str, int, int]:
    return (rec["task"], rec["split"], int(rec["seed"]), int(rec["index"]))


def episode_assists(rec: Mapping[str, Any]) -> List[str]:
    """The privileged parts that ran in one episode (:data:`ASSISTS`). A record without ``assists``
    (written before the field existed, when every decision read the simulator's tracks) gets them
    from its other fields: ``expert`` when ``privileged_steps`` > 0, ``planner`` for the oracle
    planner, ``perception`` when any decision was made."""
    if "assists" in rec:
        return [a for a in ASSISTS if a in rec["assists"]]
    out = []
    if int(rec.get("privileged_steps", 0) or 0) > 0:
        out.append("expert")
    if rec.get("decisions") or int(rec.get("planner_calls", 0) or 0) > 0:
        out.append("perception")
    if rec.get("planner") == "oracle":
        out.append("planner")
    return out


def is_assisted(rec: Mapping[str, Any]) -> bool:
    """True when a privileged part ran in the episode (``assisted``, else :func:`episode_assists`)."""
    return bool(rec["assisted"]) if "assisted" in rec else bool(episode_assists(rec))


def _success(rec: Mapping[str, Any]) -> bool:
    return rec.get("status") == "success"


def identity_errors(records: Iterable[Mapping[str, Any]]) -> Dict[str, Any]:
    """Grounded decisions whose executed target is not the oracle's choice: {decisions, errors, rate}."""
    n = k = 0
    for r in records:
        for d in r.get("decisions") or []:
            t, o = d.get("target_slot"), d.get("oracle_slot")
            if t is None or o is None:
                continue
            n += 1
            k += int(int(t) != int(o))
    return {"decisions": n, "errors": k, "rate": (k / n) if n else None}


def run_settings(metadata: Optional[Mapping[str, Any]]) -> Dict[str, Any]:
    """What was ground truth in a run, from its config (``metadata["config"]``). Fields a run's config
    lacks take the values the harness had before they existed: perception and deferral ``oracle``,
    the event-log transcript with error rate 0."""
    cfg = dict((metadata or {}).get("config") or {})
    from ledger_jax.privilege import perception_of
    perception = perception_of(cfg.get("planner"), cfg.get("perception", "oracle"))
    return {"planner": cfg.get("planner", "?"), "policy": cfg.get("policy", "?"),
            "perception": perception, "on_defer": cfg.get("on_defer", "oracle"),
            "captioner": cfg.get("captioner", "event_log"),
            "transcript_error_rate": float(cfg.get("transcript_error_rate", 0.0) or 0.0)}


def settings_line(settings: Mapping[str, Any]) -> str:
    """'planner ledger · policy scripted · perception pixels (...) · deferral hold still · transcript ...'."""
    tr = ("VLM captioner" if settings["captioner"] == "vlm"
          else f"event log, error rate {settings['transcript_error_rate']:g}")
    defer = DEFERRALS.get(settings["on_defer"], settings["on_defer"])
    if settings["on_defer"] == "hold" and settings["policy"] not in ("scripted", "?"):
        defer = "the policy's own memory"          # a learned policy acts on the empty subgoal itself
    return (f"planner {settings['planner']} · policy {settings['policy']} · perception "
            f"{PERCEPTIONS.get(settings['perception'], settings['perception'])} · deferral {defer} · transcript {tr}")


# ----------------------------------------------------------------------------- run metadata
def versions() -> Dict[str, str]:
    """The versions of Python, the libraries and the engine (results.json ``metadata.versions``)."""
    out = {"python": platform.python_version()}
    for mod in ("jax", "jaxlib", "mujoco", "flax", "numpy"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - metadata only
            pass
    try:
        import ledger_jax
        out["ledger_jax"] = ledger_jax.__version__
    except Exception:  # noqa: BLE001
        pass
    return out


def throughput(n_episodes: int, wall_s: float, devices: int, compile_s: float = 0.0) -> Dict[str, Any]:
    """Episodes/hour of this invocation, compile time included (``episodes_per_hour``) and without
    the JAX compile time the tasks' runs reported (``episodes_per_hour_steady``; ``bench scaling``
    times a whole second pass on compiled runners instead)."""
    eph = 3600.0 * n_episodes / wall_s if wall_s > 0 else 0.0
    steady = wall_s - compile_s
    ephs = 3600.0 * n_episodes / steady if steady > 0 else 0.0
    return {"episodes": n_episodes, "wall_s": round(wall_s, 3), "devices": devices,
            "compile_s": round(compile_s, 3), "episodes_per_hour": round(eph, 1),
            "episodes_per_hour_steady": round(ephs, 1), "episodes_per_hour_per_device": round(eph / devices, 1)}


# ----------------------------------------------------------------------------- episodes.jsonl
def append_episode(path: str, rec: Mapping[str, Any]) -> None:
    """Append one record as a line (flushed, fsynced). A torn last line left by a kill mid-write
    is cut off first (its episode is not in ``read_episodes`` and re-runs); appended to, it would
    have swallowed this record too."""
    line = json.dumps(rec, sort_keys=True, default=_json_default)
    _drop_torn_tail(path)
    with open(path, "a", encoding="utf-8") as f:
        f.write(line + "\n")
        f.flush()
        os.fsync(f.fileno())


def _drop_torn_tail(path: str) -> None:
    """A file not ending in a newline ends in an unfinished record (every record is written with
    its newline in one write): truncate it to its last complete line. A tail that still parses
    (a record that lost only its newline) gets the newline instead."""
    try:
        size = os.path.getsize(path)
    except OSError:
        return
    if size == 0:
        return
    with open(path, "rb+") as f:
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return
        f.seek(0)
        data = f.read()                  # only after a kill: the usual append reads one byte
        cut = data.rfind(b"\n") + 1
        tail = data[cut:]
        try:
            json.loads(tail)
        except ValueError:
            f.truncate(size - len(tail))
            warnings.warn(f"{path}: dropped a torn last line ({len(tail)} bytes: an interrupted write); "
                          "its episode re-runs")
        else:
            f.seek(0, os.SEEK_END)
            f.write(b"\n")
        f.flush()
        os.fsync(f.fileno())


def read_episodes(path: str) -> List[Dict[str, Any]]:
    """All complete episode records; a torn last line (killed mid-write) is skipped with a warning."""
    if not os.path.exists(path):
        return []
    out, bad = [], 0
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                bad += 1
    if bad:
        warnings.warn(f"{path}: skipped {bad} unreadable line(s) (an interrupted write); those episodes re-run")
    # Keep the last record per key (a resumed episode never duplicates a result).
    dedup: Dict[Tuple, Dict[str, Any]] = {}
    for r in out:
        dedup[episode_key(r)] = r
    return list(dedup.values())


def _json_default(o):
    try:
        import numpy as np
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"not JSON serialisable: {type(o)}")


def atomic_write(path: str, text: str | bytes) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix="." + os.path.basename(path), suffix=".tmp")
    mode = "wb" if isinstance(text, bytes) else "w"
    try:
        with os.fdopen(fd, mode) as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ----------------------------------------------------------------------------- aggregation
def _mean(xs: Sequence[float]) -> float:
    return float(sum(xs) / len(xs)) if xs else float("nan")


def _std(xs: Sequence[float]) -> float:
    """Population standard deviation over seeds (0 for one seed)."""
    if len(xs) < 2:
        return 0.0
    m = _mean(xs)
    return float(math.sqrt(sum((x - m) ** 2 for x in xs) / len(xs)))


def binomial_stderr(p: float, n: int) -> float:
    return float(math.sqrt(p * (1 - p) / n)) if n else float("nan")


def _rates(rs: Sequence[Mapping[str, Any]]) -> Tuple[float, float]:
    """(unassisted successes, assisted successes) / episodes."""
    ok = [_success(r) for r in rs]
    helped = [is_assisted(r) for r in rs]
    return (_mean([1.0 if o and not h else 0.0 for o, h in zip(ok, helped)]),
            _mean([1.0 if o and h else 0.0 for o, h in zip(ok, helped)]))


def aggregate(records: Iterable[Mapping[str, Any]], suites: Mapping[str, str],
              metadata: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """results.json content from episode records. ``suites`` maps task -> suite name."""
    by_task: Dict[str, List[Mapping[str, Any]]] = {}
    for r in records:
        by_task.setdefault(r["task"], []).append(r)
    ordered = [t for t in task_order() if t in by_task] + sorted(t for t in by_task if t not in task_order())
    tasks: Dict[str, Any] = {}
    seeds = sorted({int(r["seed"]) for rs in by_task.values() for r in rs})
    for t in ordered:
        rs = by_task[t]
        n = len(rs)
        p, pa = _rates(rs)
        per_seed = {}
        for s in seeds:
            ss = [r for r in rs if int(r["seed"]) == s]
            if ss:
                ps, psa = _rates(ss)
                per_seed[str(s)] = {"success_rate": ps, "assisted_rate": psa, "episodes": len(ss)}
        statuses: Dict[str, int] = {}
        reasons: Dict[str, int] = {}
        assists: Dict[str, int] = {}
        for r in rs:
            statuses[r["status"]] = statuses.get(r["status"], 0) + 1
            if r.get("reason"):
                reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
            for a in episode_assists(r):
                assists[a] = assists.get(a, 0) + 1
        tasks[t] = {
            "suite": suites.get(t),
            "success_rate": p,
            "assisted_rate": pa,
            "episodes": n,
            "stderr": binomial_stderr(p, n),
            "per_seed": per_seed,
            "statuses": statuses,
            "reasons": reasons,
            "assisted_episodes": sum(1 for r in rs if is_assisted(r)),
            "assists": assists,
            "identity_errors": identity_errors(rs),
            "planner_calls_per_episode": _mean([float(r.get("planner_calls", 0)) for r in rs]),
            "decisions_per_episode": _mean([float(len(r.get("decisions", []))) for r in rs]),
            "privileged_episodes": sum(1 for r in rs if r.get("privileged_steps", 0) > 0),
            "mean_steps": _mean([float(r.get("steps", 0)) for r in rs]),
        }

    def means(key: str, pick=lambda t: True) -> Dict[str, float]:
        out = {}
        for s in suite_order():
            vals = [tasks[t][key] for t in tasks if tasks[t]["suite"] == s and pick(t)]
            if vals:
                out[s] = _mean(vals)
        return out
    # Per-seed suite means and averages (the paper's seed-variance table), over unassisted successes.
    per_seed_suites: Dict[str, Dict[str, float]] = {}
    for s in seeds:
        row = {}
        for suite in suite_order():
            vals = [tasks[t]["per_seed"][str(s)]["success_rate"] for t in tasks
                    if tasks[t]["suite"] == suite and str(s) in tasks[t]["per_seed"]]
            if vals:
                row[suite] = _mean(vals)
        allv = [tasks[t]["per_seed"][str(s)]["success_rate"] for t in tasks if str(s) in tasks[t]["per_seed"]]
        row["Avg"] = _mean(allv)
        per_seed_suites[str(s)] = row
    n_eps = sum(tasks[t]["episodes"] for t in tasks)
    total_calls = sum(float(r.get("planner_calls", 0)) for rs in by_task.values() for r in rs)
    tokens_in = sum(int(r.get("tokens_in", 0)) for rs in by_task.values() for r in rs)
    tokens_out = sum(int(r.get("tokens_out", 0)) for rs in by_task.values() for r in rs)
    return {
        "tasks": tasks,
        "suites": means("success_rate"),
        "avg": _mean([tasks[t]["success_rate"] for t in tasks]),
        "suites_assisted": means("assisted_rate"),
        "avg_assisted": _mean([tasks[t]["assisted_rate"] for t in tasks]),
        "per_seed": per_seed_suites,
        "episodes": n_eps,
        "assisted_episodes": sum(tasks[t]["assisted_episodes"] for t in tasks),
        "identity_errors": identity_errors(r for rs in by_task.values() for r in rs),
        "planner_calls_per_episode": (total_calls / n_eps) if n_eps else float("nan"),
        "tokens": {"in": tokens_in, "out": tokens_out},
        "settings": run_settings(metadata),
        "metadata": dict(metadata or {}),
    }


# ----------------------------------------------------------------------------- tables
def _pct(x: Optional[float]) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _cell(x: Optional[float], assisted: Optional[float]) -> str:
    """'12.0', or '0.0 (100.0 assisted)' when some successes were assisted."""
    if assisted is None or (isinstance(assisted, float) and math.isnan(assisted)) or assisted <= 0:
        return _pct(x)
    return f"{_pct(x)} ({_pct(assisted)} assisted)"


def main_table(results: Mapping[str, Any], method: str) -> str:
    """The paper's main-table layout: tasks grouped by suite, suite means, Avg (unassisted successes;
    assisted successes in brackets), under a heading naming what was ground truth."""
    tasks = results["tasks"]
    header_groups = []
    for s in suite_order():
        ts = [t for t in task_order() if t in tasks and tasks[t]["suite"] == s]
        ts += sorted(t for t in tasks if tasks[t]["suite"] == s and t not in task_order())
        if not ts:
            continue
        header_groups.append((s, ts))
    head1 = "| Method |" + "".join(f" {short(t)} |" for _, ts in header_groups for t in ts)
    head1 += "".join(f" {s} |" for s, _ in header_groups) + " Avg |"
    ncols = head1.count("|") - 1
    sep = "|" + "---|" * ncols
    sa = results.get("suites_assisted", {})
    row = f"| {method} |" + "".join(f" {_cell(tasks[t]['success_rate'], tasks[t].get('assisted_rate'))} |"
                                    for _, ts in header_groups for t in ts)
    row += "".join(f" {_cell(results['suites'].get(s), sa.get(s))} |" for s, _ in header_groups)
    row += f" {_cell(results['avg'], results.get('avg_assisted'))} |"
    groups = " · ".join(f"{s}: {', '.join(short(t) for t in ts)}" for s, ts in header_groups)
    n = {tasks[t]['episodes'] for t in tasks}
    settings = results.get("settings") or run_settings(results.get("metadata"))
    ide = results.get("identity_errors") or {}
    ide_line = (f" Identity errors: {ide['errors']} of {ide['decisions']} grounded decisions targeted another "
                f"object than the oracle's ({_pct(ide['rate'])}%)." if ide.get("decisions") else "")
    ide_line += _expert_line(tasks)
    return (f"**{method}**: {settings_line(settings)}\n\n"
            f"Success rate (%) per task, suite means and Avg (mean over the tasks run), counting unassisted "
            f"episodes only; \"(x assisted)\" is the share of episodes that succeeded while a privileged part "
            f"ran ({'; '.join(f'{k}: {v}' for k, v in ASSIST_MEANING.items())}). "
            f"Episodes per task: {', '.join(str(x) for x in sorted(n))}; assisted: "
            f"{results.get('assisted_episodes', 0)} of {results.get('episodes', 0)}.{ide_line}\n\n"
            f"Suites: {groups}\n\n{head1}\n{sep}\n{row}\n")


# Why a task's deferral is privileged, where the task's oracle itself defers.
EXPERT_NOTES = {"StopCube": "its oracle defers to an expert timed by the task (the press at the tick the task "
                            "sets), a privileged deferral"}


def _expert_line(tasks: Mapping[str, Any]) -> str:
    """' Deferrals run by the oracle expert (assisted): Stop Cube 2 of 2 (why) ...' for the tasks where it ran."""
    parts = []
    for t in [t for t in task_order() if t in tasks] + sorted(t for t in tasks if t not in task_order()):
        k = int((tasks[t].get("assists") or {}).get("expert", 0))
        if k:
            why = f": {EXPERT_NOTES[t]}" if t in EXPERT_NOTES else ""
            parts.append(f"{short(t)} in {k} of {tasks[t]['episodes']} episodes{why}")
    return (" The oracle expert ran deferrals (counted as assisted) in " + "; ".join(parts) + ".") if parts else ""


def variance_table(results: Mapping[str, Any], method: str) -> str:
    """Mean ± std over evaluation seeds of each suite mean and of Avg."""
    per_seed = results.get("per_seed", {})
    seeds = sorted(per_seed, key=int)
    cols = [s for s in suite_order() if any(s in per_seed[k] for k in seeds)] + ["Avg"]
    head = "| Method | " + " | ".join(cols) + " |"
    sep = "|" + "---|" * (len(cols) + 1)
    cells = []
    for c in cols:
        vals = [100 * per_seed[k][c] for k in seeds if c in per_seed[k]]
        cells.append(f"{_mean(vals):.1f} ± {_std(vals):.1f}" if vals else "–")
    return (f"Mean ± standard deviation over {len(seeds)} evaluation seed(s) ({', '.join(seeds)}) "
            f"of the suite means and the task average (success %).\n\n{head}\n{sep}\n| {method} | "
            + " | ".join(cells) + " |\n")


def summary_figure(results: Mapping[str, Any], title: str = ""):
    """(figure, axes, legend) of :func:`summary_plot` (the caller closes the figure)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    tasks = results["tasks"]
    names = [t for s in suite_order() for t in task_order() if t in tasks and tasks[t]["suite"] == s]
    names += [t for t in tasks if t not in names]
    colours = {"Counting": "#3B82F6", "Permanence": "#0D9488", "Reference": "#D97706", "Imitation": "#7C3AED"}
    fig, ax = plt.subplots(figsize=(max(7, 0.6 * len(names) + 4.5), 4.4))
    x = list(range(len(names)))
    vals = [100 * tasks[t]["success_rate"] for t in names]
    helped = [100 * (tasks[t].get("assisted_rate") or 0.0) for t in names]
    errs = [100 * tasks[t]["stderr"] for t in names]
    col = [colours.get(tasks[t]["suite"], "grey") for t in names]
    ax.bar(x, vals, yerr=errs, capsize=2, color=col)
    ax.bar(x, helped, bottom=vals, color="white", edgecolor=col, hatch="///", linewidth=0.8)
    ax.set_xticks(x)
    ax.set_xticklabels([short(t) for t in names], rotation=60, ha="right", fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    settings = results.get("settings") or run_settings(results.get("metadata"))
    head = title or f"Avg {_pct(results['avg'])}%"
    ax.set_title(f"{head}\n{settings_line(settings)}", fontsize=7.5)
    handles = [Patch(color=c, label=s) for s, c in colours.items() if any(tasks[t]["suite"] == s for t in names)]
    handles.append(Patch(facecolor="white", edgecolor="black", hatch="///", label="assisted"))
    legend = ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return fig, ax, legend


def summary_plot(results: Mapping[str, Any], path: str, title: str = "") -> None:
    """Bar chart of success per task, grouped and coloured by suite: unassisted successes solid, the
    assisted part hatched on top; the title names the run's settings; the legend sits outside the axes."""
    import matplotlib.pyplot as plt
    fig, _, _ = summary_figure(results, title)
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, suffix=".png")
    os.close(fd)
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def write_all(out_dir: str, records: Sequence[Mapping[str, Any]], suites: Mapping[str, str],
              metadata: Mapping[str, Any], method: str, plot: bool = True) -> Dict[str, Any]:
    res = aggregate(records, suites, metadata)
    atomic_write(os.path.join(out_dir, "results.json"), json.dumps(res, indent=2, sort_keys=False, default=_json_default))
    if res["tasks"]:
        atomic_write(os.path.join(out_dir, "table.md"), main_table(res, method))
        atomic_write(os.path.join(out_dir, "variance.md"), variance_table(res, method))
        if plot:
            try:
                summary_plot(res, os.path.join(out_dir, "summary.png"),
                             title=f"{method}: Avg {_cell(res['avg'], res.get('avg_assisted'))}")
            except ImportError as e:  # matplotlib missing: the tables and JSON are still written
                warnings.warn(f"summary.png not written ({e})")
    return res
