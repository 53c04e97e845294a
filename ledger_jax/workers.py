"""``--workers N``: one sweep run by several worker processes on one machine (host code).

Why: every task has its own scene and so its own compiled programs, and one task's batch is
too small to fill a large GPU, so a one-process sweep spends most of its time compiling one
task after another and stepping latency-bound chunks. N processes on the same device overlap
their compiles (on the host's cores) with each other's device work. Their kernels share the
device by time slicing unless CUDA MPS runs their kernels at once (``field 'mps'``, default
``auto``: ``ledger_jax.mps``). On an H100 (BENCHMARKS.md): time-sliced, 8 workers hid the compile
time but did not add device throughput (run 4); under MPS, 4 processes of the 150-world physics
step ran 2.3x the steps/s of time slicing (run 6).

How: the sweep process becomes a scheduler. It prepares the job as ``sweep.run`` does
(``ledger_jax.job.prepare``: tasks, planner and policy checks, resume, pending episodes; the
policy's weights are not loaded here), then starts one child per task with work left (``python -m
ledger_jax.sweep`` with the same config, that task only and the hidden ``--worker-part I``),
at most N at a time, the most expensive first (``task_cost``: measured seconds per episode where
known, ``MEASURED_S_PER_EPISODE``), and the next one when a child ends. A child is a ``WorkerPart``: it runs all of its task's pending episodes and appends them to
``episodes.part-{I}.jsonl`` (and its metadata to ``meta.part-{I}.json``), with I the task's
position in ``envs.TASKS``, so a part file always belongs to the same task and ``--resume`` works
with any N (resume and merge read every part file: ``distributed.read_all``). When all children
have ended the parent merges the parts into ``episodes.jsonl`` and writes the derived files.

Children: no progress bar (the parent shows one over all tasks, fed by the new lines of the
part files), ``XLA_PYTHON_CLIENT_PREALLOCATE=false`` unless set (the N processes share one
device's memory), stdout and stderr appended to ``OUT/logs/<task>.log``.

Stops and failures: SIGINT/SIGTERM to the parent forwards SIGTERM to the running children
(each stops at its next chunk boundary, keeping its finished episodes), starts no new ones,
waits, merges and raises ``KeyboardInterrupt`` (exit 130); a second signal kills the children
at once (every finished episode is already fsynced in its part file). A child that exits
non-zero is reported with its task and log; the others go on, everything finished is merged,
and ``run`` raises ``WorkersFailed`` (exit 1).
"""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Dict, IO, List, Mapping, Optional, Sequence

from ledger_jax import config as C
from ledger_jax import distributed as DI
from ledger_jax import mps as M
from ledger_jax import results as R

# How a child is started after ``sys.executable`` (tests put a prelude in front of sweep.main).
CHILD_MAIN: List[str] = ["-m", "ledger_jax.sweep"]
POLL_S = 0.5
# Cost model for the start order. Measured: wall seconds per episode of each task's worker in
# the paper protocol on one H100 (docs/bench/h100-2026-12-13-paper-repro-batch4096/paper_warm_results.json, 2026-12-13: 8
# workers under CUDA MPS, warm compile cache, 150 episodes per task, start to end of the child).
# A task's child lasts about as long as its longest episodes (all its slots start at once),
# which the static estimate below cannot see: run 6's static order started the Button* tasks
# (no demonstration) late, and ButtonUnmaskSwap, the slowest, finished 170 s after every other task.
MEASURED_S_PER_EPISODE: Dict[str, float] = {
    "BinFill": 1.989, "PickXtimes": 0.961, "SwingXtimes": 0.447, "StopCube": 1.081,
    "VideoUnmask": 1.165, "ButtonUnmask": 1.789, "VideoUnmaskSwap": 0.694, "ButtonUnmaskSwap": 2.390,
    "PickHighlight": 1.105, "VideoRepick": 1.879, "VideoPlaceButton": 0.567, "VideoPlaceOrder": 0.914,
    "MoveCube": 1.061, "InsertPeg": 2.203, "PatternLock": 0.310, "RouteStick": 0.390,
}
# Static fallback for a task not measured (a new task): control steps per episode = its
# demonstration + a typical rollout (closed-loop oracle runs on CPU: 75 to 410 steps after the
# demo, mean about 240), converted to seconds at S_PER_STATIC_STEP.
ROLLOUT_STEPS = 300
S_PER_STATIC_STEP = 0.0021   # the measured tasks' median s/episode over their static steps
STOP_CODES = (130, -signal.SIGTERM, -signal.SIGINT, -signal.SIGKILL)


@dataclasses.dataclass(frozen=True)
class WorkerPart(DI.Cluster):
    """A child of a ``--workers`` sweep: every pending episode of its one task (no round robin),
    appended to part file ``part``; the parent merges, so the child writes no derived files.
    (``multi`` is what makes ``sweep.run`` write part files and its own metadata; no
    ``jax.distributed`` is involved, and its barrier returns at once without a client.)"""
    part: int = 0

    @property
    def multi(self) -> bool:
        return True

    @property
    def is_main(self) -> bool:
        return False

    def share(self, items):
        return list(items)

    def episodes_path(self, out: str) -> str:
        return os.path.join(out, f"episodes.part-{self.part}.jsonl")

    def meta_path(self, out: str) -> str:
        return os.path.join(out, f"meta.part-{self.part}.json")


class WorkersFailed(RuntimeError):
    """Some children exited non-zero. ``results``: the merged results of everything that did
    finish (None when nothing did); ``failed``: their entries of ``metadata.worker_runs``."""

    def __init__(self, failed: List[Dict[str, Any]], results: Optional[Dict[str, Any]]):
        self.failed, self.results = failed, results
        super().__init__("; ".join(f"worker for task {f['task']} failed (exit {f['returncode']}); log: {f['log']}"
                                   for f in failed))


def part_index(task: str, registry: Mapping[str, Any]) -> int:
    """A task's part-file index: its position in the task registry (the same for every N)."""
    return list(registry).index(task)


def task_cost(spec: Any, pending: int, task: str) -> float:
    """Estimated seconds of a task's child: pending episodes x its measured seconds per episode
    (``MEASURED_S_PER_EPISODE``), or for a task not measured x (demonstration steps +
    ``ROLLOUT_STEPS``) x ``S_PER_STATIC_STEP``. Only the order matters (longest first)."""
    if task in MEASURED_S_PER_EPISODE:
        return pending * MEASURED_S_PER_EPISODE[task]
    return pending * (int(getattr(spec, "demo_steps", 0)) + ROLLOUT_STEPS) * S_PER_STATIC_STEP


def schedule(pending: Mapping[str, Sequence], registry: Mapping[str, Any]) -> List[str]:
    """Tasks with pending episodes, most expensive first (ties: registry order)."""
    order = list(registry)
    todo = [t for t, eps in pending.items() if eps]
    return sorted(todo, key=lambda t: (-task_cost(registry[t], len(pending[t]), t), order.index(t)))


@dataclasses.dataclass
class _Worker:
    task: str
    part: int
    proc: subprocess.Popen
    log: str
    log_file: IO
    started: float
    offset: int            # bytes of the part file read so far (progress)
    new: int = 0           # episodes this child appended
    ended: Optional[float] = None


def _tail(path: str, w: _Worker) -> List[Dict[str, Any]]:
    """Complete records appended to ``path`` since the last call (a torn last line waits)."""
    try:
        with open(path, "rb") as f:
            f.seek(w.offset)
            data = f.read()
    except FileNotFoundError:
        return []
    end = data.rfind(b"\n") + 1
    w.offset += end
    out = []
    for line in data[:end].splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _child_env() -> Dict[str, str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    return env


def _log_tail(path: str, n: int = 6) -> str:
    try:
        with open(path, errors="replace") as f:
            return "".join(f.readlines()[-n:])
    except OSError:
        return ""


class _Pool:
    """# host: the running children, at most ``n`` at once; their part files feed the progress bar."""

    def __init__(self, cfg: C.SweepConfig, n_pending: Mapping[str, int], wanted, bar, registry):
        self.cfg, self.n_pending, self.wanted, self.bar, self.registry = cfg, n_pending, wanted, bar, registry
        self.logs = os.path.join(cfg.out, "logs")
        os.makedirs(self.logs, exist_ok=True)
        self.child_cfg = os.path.abspath(os.path.join(self.logs, "worker-config.json"))
        R.atomic_write(self.child_cfg, json.dumps(dataclasses.replace(cfg, workers=1, resume=True).to_dict(), indent=2))
        self.env = _child_env()
        self.running: List[_Worker] = []
        self.ended: List[_Worker] = []

    def _part_file(self, part: int) -> str:
        return os.path.join(self.cfg.out, f"episodes.part-{part}.jsonl")

    def start(self, task: str) -> None:
        part = part_index(task, self.registry)
        log = os.path.join(self.logs, f"{task}.log")
        f = open(log, "a")
        f.write(f"=== {time.strftime('%Y-%m-%dT%H:%M:%S%z')} worker part {part} ({task}), "
                f"{self.n_pending[task]} episodes ===\n")
        f.flush()
        path = self._part_file(part)
        offset = os.path.getsize(path) if os.path.exists(path) else 0
        cmd = [sys.executable, *CHILD_MAIN, "--config", self.child_cfg, "--tasks", task,
               "--worker-part", str(part), "--no-progress"]
        # Own session: a terminal's Ctrl-C (or a signal to the parent's process group) reaches only
        # the parent, which forwards SIGTERM; the child then stops at its next chunk boundary instead
        # of having its XLA compiler subprocesses (ptxas) killed under it.
        proc = subprocess.Popen(cmd, env=self.env, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
        self.running.append(_Worker(task, part, proc, log, f, time.time(), offset))

    def _collect(self, w: _Worker) -> None:
        for rec in _tail(self._part_file(w.part), w):
            if R.episode_key(rec) in self.wanted:
                w.new += 1
                self.bar.update(rec, rec["task"])

    def poll(self, stopping: bool) -> None:
        """Progress of every running child; the ended ones move to ``ended`` (a failure is
        reported at once, with the end of its log)."""
        for w in list(self.running):
            self._collect(w)
            if w.proc.poll() is None:
                continue
            w.ended = time.time()
            w.log_file.close()
            self._collect(w)
            self.running.remove(w)
            self.ended.append(w)
            if w.proc.returncode != 0 and not (stopping and w.proc.returncode in STOP_CODES):
                msg = f"worker for task {w.task} failed (exit {w.proc.returncode}); log: {w.log}\n{_log_tail(w.log)}"
                if self.bar.bar is not None:
                    self.bar.bar.write(msg, file=sys.stderr)
                else:
                    print(msg, file=sys.stderr)

    def signal_all(self, sig: int) -> None:
        for w in self.running:
            if w.proc.poll() is None:
                w.proc.send_signal(sig)

    def kill_all(self) -> None:
        """Leave no orphan behind (only after an error in the scheduler itself)."""
        for w in self.running:
            if w.proc.poll() is None:
                w.proc.kill()
            w.proc.wait()
            w.log_file.close()


def run(cfg: C.SweepConfig, progress: bool = True) -> Dict[str, Any]:
    """Run the sweep with ``cfg.workers`` child processes; returns the merged results (also
    written to ``cfg.out``). Raises ``KeyboardInterrupt`` after a stop, ``WorkersFailed`` when a
    child failed (both after merging what finished)."""
    import envs
    from ledger_jax import job as J

    C.validate(cfg)
    job = J.prepare(cfg, load_policy=False)    # a checkpoint load belongs in the children
    cfg = C.resolved(cfg, in_child=True)     # the parent never starts JAX's backend: the children need the device
    records, pending, suites = job.records, job.pending, job.suites
    n_before = len(records)
    queue = schedule(pending, envs.TASKS)
    bar = J.Progress.of(job, progress)
    pool = _Pool(cfg, {t: len(v) for t, v in pending.items()}, job.wanted, bar, envs.TASKS)
    mps = M.Mps(cfg.mps, min(cfg.workers, len(queue)), cfg.backend)
    try:
        pool.env.update(mps.start())         # before any child; mps = 'on' that cannot start fails here
    except BaseException:
        bar.close()
        raise
    started, t0 = time.strftime("%Y-%m-%dT%H:%M:%S%z"), time.time()
    stop, signals = threading.Event(), [0]

    def on_signal(signum, frame):
        signals[0] += 1
        stop.set()

    main_thread = threading.current_thread() is threading.main_thread()
    prev = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)} if main_thread else {}
    forwarded = 0
    try:
        while queue or pool.running:
            if stop.is_set():
                queue.clear()
                if forwarded < signals[0]:      # first signal: stop at the next chunk; another: kill now
                    pool.signal_all(signal.SIGTERM if forwarded == 0 else signal.SIGKILL)
                    forwarded = signals[0]
            while queue and len(pool.running) < cfg.workers:
                pool.start(queue.pop(0))
            stop.wait(POLL_S)
            pool.poll(stop.is_set())
    finally:
        pool.kill_all()
        mps.stop()
        for s, h in prev.items():
            signal.signal(s, h)
        bar.close()

    runs = [_run_entry(cfg.out, w, stop.is_set(), t0) for w in pool.ended]
    records = DI.read_all(cfg.out)
    res = (merge(cfg, records, suites, runs, started, time.time() - t0, len(records) - n_before, mps.state)
           if records else None)
    if stop.is_set():
        print(f"\ninterrupted: {len(records)} finished episodes kept in {cfg.out}; rerun with --resume",
              file=sys.stderr)
        raise KeyboardInterrupt
    failed = [r for r in runs if r["status"] == "failed"]
    if failed:
        raise WorkersFailed(failed, res)
    return res


def _run_entry(out: str, w: _Worker, stopping: bool, t0: float) -> Dict[str, Any]:
    """One child's line in ``metadata.worker_runs`` (``start_s`` / ``end_s``: seconds after the
    parent started); its task timing and throughput from its own metadata file, when this child
    wrote it (not one left by an earlier run)."""
    rc = w.proc.returncode
    status = "ok" if rc == 0 else "stopped" if stopping and rc in STOP_CODES else "failed"
    entry = {"task": w.task, "part": w.part, "status": status, "returncode": rc, "log": w.log,
             "episodes": w.new, "start_s": round(w.started - t0, 3), "end_s": round((w.ended or time.time()) - t0, 3)}
    meta_path = os.path.join(out, f"meta.part-{w.part}.json")
    try:
        if os.path.getmtime(meta_path) >= w.started - 2:     # 2 s: coarse file-system clocks
            with open(meta_path) as f:
                m = json.load(f)
            entry.update(timing=m.get("timing", {}).get(w.task), throughput=m.get("throughput"),
                         device=m.get("device"), versions=m.get("versions"), export_cache=m.get("export_cache"))
    except (OSError, json.JSONDecodeError):
        pass
    return entry


def merge(cfg: C.SweepConfig, records: List[Dict[str, Any]], suites: Mapping[str, str],
          runs: List[Dict[str, Any]], started: str, wall_s: float, n_new: int,
          mps: str = "off") -> Dict[str, Any]:
    """Merged ``episodes.jsonl`` and derived files, with the parent's metadata: the config (with
    ``workers``), the run's wall time and episodes/hour, ``timing`` per task as a one-process
    sweep writes it, and ``worker_runs`` (each child: status, log, timing, throughput). The
    episode files are gathered by ``distributed.read_all`` / ``write_merged``, as ``--merge``
    does; only the metadata differs from ``distributed.merge`` (there the first part's)."""
    DI.write_merged(cfg.out, records)
    first = next((r for r in runs if r.get("device")), {})
    tp = R.throughput(n_new, wall_s, 1)
    tp.pop("episodes_per_hour_steady")      # compiles of different workers overlap: no wall - compile
    tp["workers"] = cfg.workers
    tp["compile_s"] = round(sum((r.get("timing") or {}).get("compile_s", 0.0) for r in runs), 3)
    meta = {"config": cfg.to_dict(), "versions": first.get("versions") or R.versions(),
            "device": first.get("device"), "devices": 1, "workers": cfg.workers, "mps": mps, "started": started,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "method": f"{cfg.planner}+{cfg.policy}",
            "wall_s": round(wall_s, 3), "throughput": tp,
            "timing": {r["task"]: r["timing"] for r in runs if r.get("timing")},
            "worker_runs": [{k: v for k, v in r.items() if k not in ("device", "versions", "timing", "export_cache")}
                            for r in runs],
            "merged_parts": [os.path.basename(p) for p in DI.part_files(cfg.out)]}
    caches = [r["export_cache"] for r in runs if r.get("export_cache")]
    if caches:      # the children's traced-program cache, summed (ledger_jax.export_cache)
        meta["export_cache"] = {"dir": caches[0].get("dir"),
                                **{k: sum(c.get(k, 0) for c in caches) for k in ("loaded", "exported", "replaced", "failed")}}
    from ledger_jax.planner import planner_label
    return R.write_all(cfg.out, records, suites, meta, planner_label(cfg.planner), plot=True)
