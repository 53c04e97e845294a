"""``python -m ledger_jax.sweep``: the engine's main job (host code).

With no arguments it runs the embedded CPU default (``configs/smoke.toml``): every task, a few
test episodes each, the scripted executor and the rule-based ``ledger`` planner, physics ``auto``.

Outputs in ``--out``: episodes.jsonl (one line per finished episode, the source of truth for
``--resume``), results.json, table.md, variance.md, summary.png and optional MP4s.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import signal
import sys
import threading
import time
from typing import Any, Dict, List, Optional, Sequence

from ledger_jax import config as C
from ledger_jax import results as R


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ledger_jax.sweep", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--config", help="config file (TOML/JSON) or shipped name: " + ", ".join(C.available_configs()))
    p.add_argument("--tasks", help="task names, suite names or 'all' (comma or space separated)")
    p.add_argument("--split", help="train / val / test")
    p.add_argument("--episodes", type=int, help="episodes per task and seed")
    p.add_argument("--seeds", help="evaluation seeds, e.g. '7,42,0'")
    p.add_argument("--planner", help="ledger | tracker-only | oracle | openai | anthropic")
    p.add_argument("--policy", help="scripted | pi05")
    p.add_argument("--checkpoint", help="policy checkpoint directory (pi05: an openpi params directory)")
    p.add_argument("--backend", help="physics backend: auto | cpu | mjx")
    p.add_argument("--batch", type=int, help="episodes stepped in parallel (continuous batching)")
    p.add_argument("--decision-loop", dest="decision_loop", help="once | redecide | carry")
    p.add_argument("--out", help="output directory")
    p.add_argument("--resume", action="store_true", default=None, help="continue an interrupted sweep in --out")
    p.add_argument("--videos", type=int, help="write MP4s of the first N episodes of each task")
    p.add_argument("--chunk", type=int, help="control steps per jitted device chunk")
    p.add_argument("--planner-model", dest="planner_model", help="LLM model name (openai/anthropic)")
    p.add_argument("--planner-base-url", dest="planner_base_url", help="LLM server base URL")
    p.add_argument("--planner-cache", dest="planner_cache", help="on-disk LLM reply cache directory")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def load_config(argv: Optional[Sequence[str]] = None) -> tuple[C.SweepConfig, argparse.Namespace]:
    args = build_parser().parse_args(argv)
    cfg = C.load_file(args.config) if args.config else C.SweepConfig()
    overrides = {k: v for k, v in vars(args).items() if k not in ("config", "no_progress") and v is not None}
    if overrides:
        cfg = C.from_mapping(overrides, cfg, source="command line")
    return cfg, args


def _versions() -> Dict[str, str]:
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


def _device() -> Dict[str, Any]:
    import jax
    d = jax.devices()[0]
    return {"platform": d.platform, "kind": getattr(d, "device_kind", str(d)), "count": jax.device_count(),
            "host": platform.node()}


class _Progress:
    """tqdm progress bar: episodes done, success so far, ETA (host)."""

    def __init__(self, total: int, done: int, successes: int, enabled: bool):
        self.successes, self.done = successes, done
        self.bar = None
        if enabled:
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=done, unit="ep", dynamic_ncols=True, smoothing=0.1)
            self._post()

    def _post(self):
        if self.bar is not None:
            rate = self.successes / self.done if self.done else 0.0
            self.bar.set_postfix_str(f"success {100 * rate:.1f}%")

    def update(self, rec: Dict[str, Any], task: str):
        self.done += 1
        self.successes += rec["status"] == "success"
        if self.bar is not None:
            self.bar.set_description(task)
            self.bar.update(1)
            self._post()

    def close(self):
        if self.bar is not None:
            self.bar.close()


_STOP = threading.Event()


def _request_stop(signum, frame):
    """SIGTERM / SIGINT: stop at the next chunk boundary (a safe point); finished episodes are kept
    and the result files stay whole. A second signal does the same; nothing is raised from inside
    arbitrary code (an exception raised in a signal handler can be swallowed by a GC callback)."""
    _STOP.set()


def _check_stop():
    if _STOP.is_set():
        raise KeyboardInterrupt


def run(cfg: C.SweepConfig, progress: bool = True) -> Dict[str, Any]:
    """Run a sweep; returns the aggregated results (also written to ``cfg.out``)."""
    import envs
    from envs.physics import enable_compilation_cache
    from ledger_jax import harness as H
    from ledger_jax.planner import make_planner

    enable_compilation_cache()
    task_names = C.resolve_tasks(cfg.tasks, envs.TASKS)
    try:
        planner = make_planner(cfg.planner, **H.planner_kwargs(cfg))
        planner.check()  # missing API key, bad option: fail before any episode runs
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise C.ConfigError(f"field 'planner': {e}") from None
    try:
        policy = H.make_policy(cfg)
    except (KeyError, TypeError, ValueError) as e:
        raise C.ConfigError(f"field 'policy': {e}") from None

    os.makedirs(cfg.out, exist_ok=True)
    ep_path = os.path.join(cfg.out, "episodes.jsonl")
    if os.path.exists(ep_path) and not cfg.resume:
        raise C.ConfigError(f"field 'out': {cfg.out} already holds episodes.jsonl; pass --resume to continue it "
                            f"or choose another --out")
    records = R.read_episodes(ep_path) if cfg.resume else []
    done_keys = {R.episode_key(r) for r in records}
    suites = {t: envs.TASKS[t].suite for t in task_names}
    suites.update({r["task"]: envs.TASKS[r["task"]].suite for r in records if r["task"] in envs.TASKS})
    indices = range(cfg.episode_offset, cfg.episode_offset + cfg.episodes)
    pending = {t: [(s, i) for s in cfg.seeds for i in indices if (t, cfg.split, s, i) not in done_keys]
               for t in task_names}
    wanted = {(t, cfg.split, s, i) for t in task_names for s in cfg.seeds for i in indices}
    in_scope = [r for r in records if R.episode_key(r) in wanted]
    total = len(wanted)
    meta = {"config": cfg.to_dict(), "versions": _versions(), "device": _device(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "method": f"{cfg.planner}+{cfg.policy}"}
    method = {"ledger": "Ledger", "tracker-only": "Tracker", "oracle": "Oracle"}.get(cfg.planner, cfg.planner)
    bar = _Progress(total, len(in_scope), sum(r["status"] == "success" for r in in_scope), progress)
    t0 = time.time()

    def on_done(rec: Dict[str, Any]):
        R.append_episode(ep_path, rec)
        records.append(rec)
        bar.update(rec, rec["task"])

    def flush(final: bool = False):
        meta["wall_s"] = time.time() - t0
        meta["finished" if final else "updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        return R.write_all(cfg.out, records, suites, meta, method, plot=final)

    interrupted = False
    _STOP.clear()
    main_thread = threading.current_thread() is threading.main_thread()
    prev = {sig: signal.signal(sig, _request_stop) for sig in (signal.SIGTERM, signal.SIGINT)} if main_thread else {}
    try:
        for t in task_names:
            if not pending[t]:
                continue
            H.run_task(envs.TASKS[t], cfg, planner, policy, pending[t], on_done, should_stop=_check_stop)
            flush()
            _check_stop()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        for sig, h in prev.items():
            signal.signal(sig, h)
        bar.close()
        res = flush(final=True)
    if interrupted:
        print(f"\ninterrupted: {len(records)} finished episodes kept in {ep_path}; rerun with --resume",
              file=sys.stderr)
        raise KeyboardInterrupt
    return res


def main(argv: Optional[Sequence[str]] = None) -> int:
    try:
        cfg, args = load_config(argv)
        res = run(cfg, progress=not args.no_progress)
    except C.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    print(open(os.path.join(cfg.out, "table.md")).read() if os.path.exists(os.path.join(cfg.out, "table.md")) else "")
    print(f"avg success {100 * res['avg']:.1f}% over {res['episodes']} episodes; "
          f"planner calls/episode {res['planner_calls_per_episode']:.2f}; results in {cfg.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
