"""A sweep job before its first episode (host code): what ``sweep.run`` and ``workers.run`` share.

``prepare(cfg, cluster)`` resolves the tasks (``all``, suite names), checks the planner and the
policy (before any episode: a missing API key, a bad checkpoint or an unknown name is a
``ConfigError`` naming the field), refuses an output directory that already holds episodes
unless ``resume`` is set, reads the finished episodes on a resume and deals this process's share
of every task's episodes (``distributed.Cluster.assign``). ``Progress`` is the progress bar over
the job's episodes.
"""
from __future__ import annotations

import dataclasses
import os
import threading
from typing import Any, Dict, List, Mapping, Optional, Set, Tuple

from ledger_jax import config as C
from ledger_jax import distributed as DI
from ledger_jax import results as R


@dataclasses.dataclass
class Job:
    """This process's share of a sweep."""
    cfg: C.SweepConfig
    tasks: Tuple[str, ...]                       # resolved task names, registry order
    records: List[Dict[str, Any]]                # finished episodes found in ``out`` (resume)
    wanted: Set[Tuple]                           # episode keys of this process's share
    pending: Dict[str, List[Tuple[int, int]]]    # task -> (seed, index) still to run
    suites: Dict[str, str]                       # task -> suite, for every task in ``tasks`` and ``records``
    planner: Any = None                          # the checked planner
    policy: Any = None                           # the loaded policy (None when not loaded)

    @property
    def in_scope(self) -> List[Dict[str, Any]]:
        """The finished episodes that belong to this share."""
        return [r for r in self.records if R.episode_key(r) in self.wanted]


def planner_options(cfg: C.SweepConfig) -> Dict[str, Any]:
    """Options for ``make_planner`` from the sweep config (only a planner that ``takes_options``:
    the LLM backends; an unknown name gets none, so ``make_planner`` names it)."""
    from ledger_jax.planner import PLANNERS
    if cfg.planner not in PLANNERS or not PLANNERS[cfg.planner].takes_options:
        return {}
    out = {"max_reprompts": cfg.max_reprompts, "concurrency": cfg.planner_concurrency,
           "timeout_s": cfg.planner_timeout_s}
    if cfg.planner_model:
        out["model"] = cfg.planner_model
    if cfg.planner_base_url:
        out["base_url"] = cfg.planner_base_url
    if cfg.planner_cache:
        out["cache_dir"] = cfg.planner_cache
    return out


def make_planner(cfg: C.SweepConfig):
    """The planner named in the config, checked (``ConfigError`` naming field 'planner')."""
    from ledger_jax.planner import make_planner as mk
    try:
        planner = mk(cfg.planner, **planner_options(cfg))
        planner.check()  # missing API key, bad option: fail before any episode runs
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise C.ConfigError(f"field 'planner': {e}") from None
    return planner


def make_policy(cfg: C.SweepConfig, load: bool = True):
    """The low-level policy named in the config (registry ``policies.POLICIES``), its weights loaded;
    ``load=False``: only the name checked (a process that never runs episodes). Errors are
    ``ConfigError`` naming field 'policy'."""
    import policies
    try:
        if not load:
            policies.check_name(cfg.policy)
            return None
        return policies.make_policy(cfg.policy, checkpoint=cfg.checkpoint)
    except (KeyError, TypeError, ValueError) as e:
        raise C.ConfigError(f"field 'policy': {e}") from None


def prepare(cfg: C.SweepConfig, cluster: Optional[DI.Cluster] = None, load_policy: bool = True) -> Job:
    """Everything a sweep process checks and reads before its first episode (module docstring).
    Output files that mean "already started": ``episodes.jsonl``, this process's part file and, for
    a single process, any host's or worker's part file."""
    import envs
    cluster = cluster or DI.Cluster()
    tasks = C.resolve_tasks(cfg.tasks, envs.TASKS)
    planner = make_planner(cfg)
    policy = make_policy(cfg, load=load_policy)
    os.makedirs(cfg.out, exist_ok=True)
    held = [os.path.join(cfg.out, "episodes.jsonl"), cluster.episodes_path(cfg.out)]
    if not cluster.multi:
        held += DI.part_files(cfg.out)
    held = [p for p in dict.fromkeys(held) if os.path.exists(p)]
    if held and not cfg.resume:
        raise C.ConfigError(f"field 'out': {cfg.out} already holds {os.path.basename(held[0])}; pass --resume to "
                            f"continue it or choose another --out")
    records = DI.read_all(cfg.out) if cfg.resume else []
    indices = range(cfg.episode_offset, cfg.episode_offset + cfg.episodes)
    wanted, pending = cluster.assign(tasks, cfg.split, cfg.seeds, indices, {R.episode_key(r) for r in records})
    suites = {t: envs.TASKS[t].suite for t in tasks}
    suites.update({r["task"]: envs.TASKS[r["task"]].suite for r in records if r["task"] in envs.TASKS})
    return Job(cfg=cfg, tasks=tasks, records=records, wanted=wanted, pending=pending, suites=suites,
               planner=planner, policy=policy)


class Progress:
    """# host: tqdm progress bar: episodes done, success so far, ETA; its label is the phase
    (``compiling <task>``, then the task stepping), redrawn every ``REFRESH_S``."""

    REFRESH_S = 1.0      # the bar is redrawn this often (elapsed time) while nothing finishes, e.g. compiling

    def __init__(self, total: int, done: int, successes: int, enabled: bool):
        self.successes, self.done = successes, done
        self.bar = None
        self._closed = threading.Event()
        if enabled:
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=done, unit="ep", dynamic_ncols=True, smoothing=0.1)
            self._post()
            threading.Thread(target=self._refresh, name="progress", daemon=True).start()

    def _refresh(self):
        while not self._closed.wait(self.REFRESH_S):
            self.bar.refresh()

    @classmethod
    def of(cls, job: Job, enabled: bool) -> "Progress":
        """A bar over the job's share, its finished episodes counted in."""
        done = job.in_scope
        return cls(len(job.wanted), len(done), sum(r["status"] == "success" for r in done), enabled)

    def _post(self):
        if self.bar is not None:
            rate = self.successes / self.done if self.done else 0.0
            self.bar.set_postfix_str(f"success {100 * rate:.1f}%")

    def phase(self, what: str):
        """What the sweep does now, as the bar's label: ``compiling <task>`` (its programs, before its
        first episode) or the task whose episodes are stepping."""
        if self.bar is not None:
            self.bar.set_description(what)
            self.bar.refresh()

    def update(self, rec: Mapping[str, Any], task: str):
        self.done += 1
        self.successes += rec["status"] == "success"
        if self.bar is not None:
            self.bar.set_description(task)
            self.bar.update(1)
            self._post()

    def close(self):
        self._closed.set()
        if self.bar is not None:
            self.bar.close()
