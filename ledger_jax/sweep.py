"""``python -m ledger_jax.sweep``: the engine's main job (host code).

With no arguments it runs the embedded CPU default (``configs/smoke.toml``): every task, a few
test episodes each, the scripted executor and the rule-based ``ledger`` planner, physics ``auto``.

Outputs in ``--out``: episodes.jsonl (one line per finished episode, the source of truth for
``--resume``), results.json, table.md, variance.md, summary.png and optional MP4s.

Several devices: ``--devices N`` shards each batch over N local devices (``ledger_jax.sharding``).
Several hosts: one process per host with ``--coordinator HOST:PORT --num-hosts K --host-index i``
(``ledger_jax.distributed``; docs/MULTIHOST.md); ``--merge`` gathers the hosts' part files by hand.
Several processes on one machine: ``--workers N`` runs the tasks in N child processes at once, one
task each, sharing the device (``ledger_jax.workers``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import signal
import sys
import threading
import time
from typing import Any, Dict, Optional, Sequence

from ledger_jax import config as C
from ledger_jax import distributed as DI
from ledger_jax import results as R


def build_parser() -> argparse.ArgumentParser:
    def one_of(field: str) -> str:
        return " | ".join(C.valid_names(field))

    p = argparse.ArgumentParser(prog="python -m ledger_jax.sweep", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--config", help="config file (TOML/JSON) or shipped name: " + ", ".join(C.available_configs()))
    p.add_argument("--tasks", help="task names, suite names or 'all' (comma or space separated)")
    p.add_argument("--split", help=one_of("split"))
    p.add_argument("--episodes", type=int, help="episodes per task and seed")
    p.add_argument("--seeds", help="evaluation seeds, e.g. '7,42,0'")
    p.add_argument("--episode-offset", dest="episode_offset", type=int, help="first episode index")
    p.add_argument("--planner", help=one_of("planner"))
    p.add_argument("--policy", help=one_of("policy"))
    p.add_argument("--checkpoint", help="policy checkpoint directory (pi05: an openpi params directory)")
    p.add_argument("--backend", help="physics backend: " + one_of("backend"))
    p.add_argument("--batch", type=int, help="episodes stepped in parallel (continuous batching)")
    p.add_argument("--devices", help="local devices the batch is sharded over (a count, or 'all'); "
                                     "batch must be a multiple of it")
    p.add_argument("--decision-loop", dest="decision_loop", help=one_of("decision_loop"))
    p.add_argument("--out", help="output directory")
    p.add_argument("--resume", action="store_true", default=None, help="continue an interrupted sweep in --out")
    p.add_argument("--videos", type=int, help="write MP4s of the first N episodes of each task")
    p.add_argument("--chunk", type=int, help="control steps per jitted device chunk")
    p.add_argument("--planner-model", dest="planner_model", help="LLM model name (openai/anthropic)")
    p.add_argument("--planner-base-url", dest="planner_base_url", help="LLM server base URL")
    p.add_argument("--planner-cache", dest="planner_cache", help="on-disk LLM reply cache directory")
    g = p.add_argument_group("privilege (what is ground truth below the planner; docs/PERCEPTION.md)")
    g.add_argument("--perception", help="the ledger's tracks: " + one_of("perception")
                   + " (auto: oracle for --planner oracle, else pixels)")
    g.add_argument("--on-defer", dest="on_defer", help="an empty subgoal: " + one_of("on_defer")
                   + " (hold: the policy's own memory; oracle: the scripted executor runs the task's expert, assisted)")
    g.add_argument("--transcript-error-rate", dest="transcript_error_rate", type=float,
                   help="the event-log captioner's error rate per kind (swapped order, wrong letter, missed press)")
    g.add_argument("--captioner", help="demonstration transcripts: " + one_of("captioner"))
    g.add_argument("--vlm-model", dest="vlm_model", help="--captioner vlm: the model (an OpenAI-compatible server)")
    g.add_argument("--vlm-base-url", dest="vlm_base_url", help="--captioner vlm: the server's base URL")
    g.add_argument("--perception-res", dest="perception_res", type=int,
                   help="pixel tracker frame size, a multiple of 16 from 64 to 256 (0: 256 on a GPU, 128 on a CPU)")
    g.add_argument("--perception-every", dest="perception_every", type=int,
                   help="the pixel tracker sees every k-th control step (0: 1 on a GPU, 4 on a CPU)")
    g.add_argument("--perception-shadows", dest="perception_shadows",
                   help="shadow rays in the pixel tracker's frames: " + one_of("perception_shadows"))
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--workers", type=int, help="worker processes on this machine, one task each, at most N at "
                                               "once on the same device (ledger_jax.workers); 1 = one process")
    p.add_argument("--compile-ahead", dest="compile_ahead", type=int,
                   help="threads compiling the next tasks' programs while the current task steps "
                        "(ledger_jax.compile_ahead); 0 = each task compiles in its turn")
    p.add_argument("--mps", help="CUDA MPS for --workers on one GPU: auto (default: when workers > 1, a GPU "
                                 "backend and nvidia-cuda-mps-control) | on | off (time slicing); ledger_jax.mps")
    p.add_argument("--deterministic", action="store_true", default=None,
                   help="GPU: XLA's deterministic ops (--xla_gpu_deterministic_ops=true), so the same episodes "
                        "repeat step for step run to run; about 1.7x the device time of a contact-rich task")
    p.add_argument("--worker-part", dest="worker_part", type=int, help=argparse.SUPPRESS)  # a --workers child
    g = p.add_argument_group("multi-host (one process per host; see docs/MULTIHOST.md)")
    g.add_argument("--coordinator", help="HOST:PORT of process 0's coordination service "
                                         "(default: $JAX_COORDINATOR_ADDRESS)")
    g.add_argument("--num-hosts", dest="num_hosts", type=int, help="processes in the sweep ($JAX_NUM_PROCESSES)")
    g.add_argument("--host-index", dest="host_index", type=int, help="this process, 0..K-1 ($JAX_PROCESS_ID)")
    g.add_argument("--merge", action="store_true", help="only gather the part files in --out into episodes.jsonl "
                                                        "and the derived files, then exit")
    return p


HOST_FLAGS = ("config", "no_progress", "coordinator", "num_hosts", "host_index", "merge", "worker_part")


def load_config(argv: Optional[Sequence[str]] = None) -> tuple[C.SweepConfig, argparse.Namespace]:
    args = build_parser().parse_args(argv)
    cfg = C.load_file(args.config) if args.config else C.SweepConfig()
    overrides = {k: v for k, v in vars(args).items() if k not in HOST_FLAGS and v is not None}
    if overrides:
        cfg = C.from_mapping(overrides, cfg, source="command line")
    return cfg, args


DETERMINISTIC_FLAG = "--xla_gpu_deterministic_ops=true"


def enable_export_cache(compile_cache_dir: str) -> Optional[str]:
    """Traced programs on disk beside JAX's compilation cache (``ledger_jax.export_cache``): a warm
    run skips tracing and lowering too. Directory ``$LEDGER_JAX_EXPORT_DIR``, else
    ``<compilation cache>-traced``; ``LEDGER_JAX_EXPORTS=0`` turns it off."""
    from ledger_jax import export_cache as EC
    if os.environ.get("LEDGER_JAX_EXPORTS", "1") == "0":
        EC.set_directory(None)
        return None
    EC.set_directory(os.environ.get("LEDGER_JAX_EXPORT_DIR") or compile_cache_dir.rstrip("/") + "-traced")
    return EC.directory()


def apply_xla_flags(cfg: C.SweepConfig) -> None:
    """``deterministic``: add XLA's deterministic-ops flag to ``XLA_FLAGS`` (read once, when JAX starts
    its backend). GPU runs are otherwise not reproducible episode by episode (unordered float32
    scatter-adds in MJX); CPU runs are deterministic either way, and the flag is a no-op there."""
    if not cfg.deterministic:
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if DETERMINISTIC_FLAG in flags.split():
        return
    from jax._src import xla_bridge
    if xla_bridge.backends_are_initialized():
        raise C.ConfigError("field 'deterministic': JAX's backend already runs in this process, so XLA flags "
                            f"can no longer change; set XLA_FLAGS={DETERMINISTIC_FLAG} before Python starts, or "
                            "pass --deterministic to python -m ledger_jax.sweep")
    os.environ["XLA_FLAGS"] = (flags + " " + DETERMINISTIC_FLAG).strip()


def _device(used: int = 1) -> Dict[str, Any]:
    """The accelerator: ``count`` = every device JAX sees (all hosts), ``local`` = this process's,
    ``used`` = the local devices the episodes are sharded over (``--devices``)."""
    import jax
    d = jax.local_devices()[0]
    return {"platform": d.platform, "kind": getattr(d, "device_kind", str(d)), "count": jax.device_count(),
            "local": jax.local_device_count(), "used": used, "host": platform.node()}


_STOP = threading.Event()


def _request_stop(signum, frame):
    """SIGTERM / SIGINT: stop at the next chunk boundary (a safe point); finished episodes are kept
    and the result files stay whole. A second signal does the same; nothing is raised from inside
    arbitrary code (an exception raised in a signal handler can be swallowed by a GC callback)."""
    _STOP.set()


def _check_stop():
    if _STOP.is_set():
        raise KeyboardInterrupt


def run(cfg: C.SweepConfig, progress: bool = True, cluster: Optional[DI.Cluster] = None) -> Dict[str, Any]:
    """Run a sweep; returns the aggregated results (also written to ``cfg.out``).

    ``cluster``: this process's place in a multi-host sweep (``jax.distributed`` already initialised,
    ``DI.initialize``); it runs its share of the episodes, appends them to its part file, and after
    the barrier process 0 merges every part. The return value is then the merged results on process 0
    and this host's own on the others."""
    import envs
    from envs.physics import enable_compilation_cache
    from ledger_jax import compile_ahead as CA
    from ledger_jax import harness as H
    from ledger_jax import job as J
    from ledger_jax import sharding as SH
    from ledger_jax.planner import planner_label

    cluster = cluster or DI.Cluster()
    apply_xla_flags(cfg)                           # before anything starts JAX's backend
    enable_export_cache(enable_compilation_cache())
    cfg = C.resolved(cfg)                          # backend 'auto' -> the one it means here
    n_dev = SH.resolve(cfg.devices, cfg.batch)     # more than exist / batch not a multiple: named error now
    job = J.prepare(cfg, cluster)
    records, pending, suites = job.records, job.pending, job.suites
    ep_path = cluster.episodes_path(cfg.out)
    run_cfg = dataclasses.replace(cfg, devices=n_dev)
    meta = {"config": cfg.to_dict(), "versions": R.versions(), "device": _device(n_dev), "devices": n_dev,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "method": f"{cfg.planner}+{cfg.policy}",
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "deterministic": DETERMINISTIC_FLAG in os.environ.get("XLA_FLAGS", "").split()}
    if cluster.multi:
        meta.update(host_index=cluster.host_index, num_hosts=cluster.num_hosts)
    if job.policy is not None and job.policy.weights():
        meta["checkpoint"] = job.policy.weights()     # each episode's record names its own too
    n_before = len(records)
    method = planner_label(cfg.planner)
    bar = J.Progress.of(job, progress)
    t0 = time.time()

    def on_done(rec: Dict[str, Any]):
        R.append_episode(ep_path, rec)
        records.append(rec)
        bar.update(rec, rec["task"])

    timing: Dict[str, Dict[str, Any]] = {}
    meta["timing"] = timing   # per task: wall / compile / steady-state seconds, chunks (harness.RunTiming)

    def flush(final: bool = False):
        meta["wall_s"] = time.time() - t0
        meta["finished" if final else "updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        meta["throughput"] = R.throughput(len(records) - n_before, meta["wall_s"], n_dev,
                                          sum(v.get("compile_s", 0.0) for v in timing.values()))
        meta["throughput"]["device_s"] = round(sum(v.get("device_s", 0.0) for v in timing.values()), 3)
        from ledger_jax import export_cache as EC
        meta["export_cache"] = {"dir": EC.directory(), **EC.STATS}    # traced programs loaded / exported
        if cluster.multi:    # derived files come from the merge; each host keeps its own metadata
            R.atomic_write(cluster.meta_path(cfg.out), json.dumps(meta, indent=2, default=R._json_default))
            return R.aggregate(records, suites, meta)
        return R.write_all(cfg.out, records, suites, meta, method, plot=final)

    interrupted = False
    _STOP.clear()
    main_thread = threading.current_thread() is threading.main_thread()
    prev = {sig: signal.signal(sig, _request_stop) for sig in (signal.SIGTERM, signal.SIGINT)} if main_thread else {}
    todo = [t for t in job.tasks if pending[t]]
    H.keep_runners(cfg.compile_ahead + 2)
    ahead = CA.Ahead(todo, lambda t: H.warm_task(envs.TASKS[t], run_cfg, job.planner, job.policy, pending[t]),
                     threads=cfg.compile_ahead)
    try:
        for t in todo:
            bar.phase(f"compiling {t}")
            compiled = ahead.wait(t, should_stop=_check_stop)
            bar.phase(t)
            H.run_task(envs.TASKS[t], run_cfg, job.planner, job.policy, pending[t], on_done,
                       should_stop=_check_stop, timings=timing)
            timing[t]["compile_ahead"] = compiled
            timing[t]["compile_s"] = round(timing[t]["compile_s"] + compiled["waited_s"], 3)
            flush()
            _check_stop()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        ahead.close()
        for sig, h in prev.items():
            signal.signal(sig, h)
        bar.close()
        res = flush(final=True)
        if cluster.multi:
            DI.barrier()                      # every host is done (or stopped) and its files are whole
            if cluster.is_main:
                res = DI.merge(cfg.out, suites)
        elif DI.part_files(cfg.out):          # a single-host resume of a multi-host directory
            res = DI.merge(cfg.out, suites, metadata=meta)
    if interrupted:
        print(f"\ninterrupted: {len(records)} finished episodes kept in {ep_path}; rerun with --resume",
              file=sys.stderr)
        raise KeyboardInterrupt
    return res


def main(argv: Optional[Sequence[str]] = None) -> int:
    try:
        cfg, args = load_config(argv)
        if args.merge:
            res = DI.merge(cfg.out)
            print(f"merged {res['episodes']} episodes ({len(DI.part_files(cfg.out))} part files) into "
                  f"{cfg.out}/episodes.jsonl")
            return 0
        if args.worker_part is not None:          # a child of a --workers sweep: its part file only
            from ledger_jax import workers as W
            res = run(cfg, progress=False, cluster=W.WorkerPart(part=args.worker_part))
            print(f"worker part {args.worker_part}: {res['episodes']} episodes in {cfg.out}")
            return 0
        apply_xla_flags(cfg)
        cluster = DI.from_flags(args.coordinator, args.num_hosts, args.host_index)
        if cfg.workers > 1:
            return _main_workers(cfg, args, cluster)
        DI.initialize(cluster)
        res = run(cfg, progress=not args.no_progress, cluster=cluster)
        if cluster.multi and not cluster.is_main:
            print(f"host {cluster.host_index}: {res['episodes']} episodes in "
                  f"{cluster.episodes_path(cfg.out)}; host 0 merges the results")
            return 0
    except C.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    print(open(os.path.join(cfg.out, "table.md")).read() if os.path.exists(os.path.join(cfg.out, "table.md")) else "")
    print(f"avg success {100 * res['avg']:.1f}% over {res['episodes']} episodes; "
          f"planner calls/episode {res['planner_calls_per_episode']:.2f}; results in {cfg.out}/")
    tp = res.get("metadata", {}).get("throughput") or {}
    if tp.get("episodes"):
        print(f"this run: {tp['episodes']} episodes in {tp['wall_s']:.1f} s ({tp['compile_s']:.1f} s compiling): "
              f"{tp['episodes_per_hour']:.0f} episodes/hour, {tp['episodes_per_hour_steady']:.0f} without compile; "
              f"{tp.get('device_s', 0.0):.1f} s waiting for the device")
    return 0


def _main_workers(cfg: C.SweepConfig, args: argparse.Namespace, cluster: DI.Cluster) -> int:
    """``--workers N``: the scheduler (``ledger_jax.workers``); exit 1 when a worker failed."""
    from ledger_jax import workers as W
    if cluster.multi:
        raise C.ConfigError(f"field 'workers': --workers {cfg.workers} runs one machine's worker processes and "
                            f"cannot be combined with a multi-host sweep (--num-hosts {cluster.num_hosts}); "
                            f"use --devices per host, or workers = 1")
    failed = []
    try:
        res = W.run(cfg, progress=not args.no_progress)
    except W.WorkersFailed as e:
        res, failed = e.results, e.failed
    if res is not None:
        print(open(os.path.join(cfg.out, "table.md")).read())
        tp = res["metadata"]["throughput"]
        print(f"avg success {100 * res['avg']:.1f}% over {res['episodes']} episodes; results in {cfg.out}/")
        print(f"this run: {tp['episodes']} episodes in {tp['wall_s']:.1f} s with {cfg.workers} workers: "
              f"{tp['episodes_per_hour']:.0f} episodes/hour (worker logs in {cfg.out}/logs/)")
    for f in failed:
        print(f"error: worker for task {f['task']} failed (exit {f['returncode']}); log: {f['log']}",
              file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
