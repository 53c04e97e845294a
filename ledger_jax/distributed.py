"""Multi-host sweeps: one process per host, each on its local devices, one results directory.

Host code. ``jax.distributed.initialize`` connects the processes (``--coordinator HOST:PORT
--num-hosts K --host-index i``, or JAX's own ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
``JAX_PROCESS_ID``). No array crosses hosts: episodes are independent, so every process shards
its own episodes over its own local devices (``ledger_jax.sharding``) and only the result files
are shared, through the common ``--out`` directory (a shared file system).

Who runs what: the episode list of each task, in the sweep's fixed order (seed, then index),
is dealt round robin: host i runs items i, i + K, i + 2K, ... This is a function of the episode
key alone, never of what is already done, so the hosts need not agree on anything at start and
every episode has exactly one owner. With ``--resume`` each host skips the episodes found in any
file of ``--out`` (merged or any host's part) and runs the rest of its share.

Files: host i appends its finished episodes to ``episodes.part-{i}.jsonl`` (one fsynced line
each, as ``episodes.jsonl`` in a single-host run) and its metadata to ``meta.part-{i}.json``.
When all are done (a barrier in the coordination service), process 0 merges every part and any
earlier ``episodes.jsonl`` into ``episodes.jsonl``, one record per (task, split, seed, episode
index), and writes the derived files (results.json, table.md, ...). ``python -m ledger_jax.sweep
--merge --out DIR`` does the same step by hand (after a host died, or to merge on another machine).
"""
from __future__ import annotations

import dataclasses
import glob
import json
import os
import re
from typing import Any, Dict, List, Mapping, Optional, Sequence, Set, Tuple, TypeVar

from ledger_jax import results as R
from ledger_jax.config import ConfigError

T = TypeVar("T")
PART_RE = re.compile(r"episodes\.part-(\d+)\.jsonl$")
BARRIER = "ledger_jax_sweep_done"


@dataclasses.dataclass(frozen=True)
class Cluster:
    """Where this process stands among the sweep's processes (one per host)."""
    num_hosts: int = 1
    host_index: int = 0
    coordinator: Optional[str] = None

    def __post_init__(self):
        if self.num_hosts < 1:
            raise ConfigError(f"--num-hosts: must be >= 1, got {self.num_hosts}")
        if not 0 <= self.host_index < self.num_hosts:
            raise ConfigError(f"--host-index: must be in 0..{self.num_hosts - 1} (--num-hosts {self.num_hosts}), "
                              f"got {self.host_index}")
        if self.num_hosts > 1 and not self.coordinator:
            raise ConfigError("--coordinator: a multi-host sweep needs the coordinator's HOST:PORT "
                              "(or JAX_COORDINATOR_ADDRESS)")

    @property
    def multi(self) -> bool:
        return self.num_hosts > 1

    @property
    def is_main(self) -> bool:
        return self.host_index == 0

    def share(self, items: Sequence[T]) -> List[T]:
        """This host's items of a fixed-order list (round robin)."""
        return list(items[self.host_index::self.num_hosts])

    def assign(self, tasks: Sequence[str], split: str, seeds: Sequence[int], indices: Sequence[int],
               done: Set[Tuple] = frozenset()) -> Tuple[Set[Tuple], Dict[str, List[Tuple[int, int]]]]:
        """This host's episodes: (``wanted`` keys (task, split, seed, index) of its share, ``pending``
        {task: [(seed, index)]} of those not in ``done``), each task's list in (seed, index) order."""
        mine = {t: self.share([(s, i) for s in seeds for i in indices]) for t in tasks}
        wanted = {(t, split, s, i) for t in tasks for s, i in mine[t]}
        pending = {t: [(s, i) for s, i in mine[t] if (t, split, s, i) not in done] for t in tasks}
        return wanted, pending

    def episodes_path(self, out: str) -> str:
        """Where this process appends finished episodes."""
        return os.path.join(out, f"episodes.part-{self.host_index}.jsonl" if self.multi else "episodes.jsonl")

    def meta_path(self, out: str) -> str:
        return os.path.join(out, f"meta.part-{self.host_index}.json")


def from_flags(coordinator: Optional[str] = None, num_hosts: Optional[int] = None,
               host_index: Optional[int] = None) -> Cluster:
    """The cluster named by flags, else by JAX's environment variables, else a single host."""
    env = os.environ
    coordinator = coordinator or env.get("JAX_COORDINATOR_ADDRESS")
    try:
        k = num_hosts if num_hosts is not None else int(env.get("JAX_NUM_PROCESSES", "1"))
        i = host_index if host_index is not None else int(env.get("JAX_PROCESS_ID", "0"))
    except ValueError as e:
        raise ConfigError(f"JAX_NUM_PROCESSES / JAX_PROCESS_ID: not an integer ({e})") from None
    if coordinator and ":" not in coordinator:
        raise ConfigError(f"--coordinator: expected HOST:PORT, got {coordinator!r}")
    return Cluster(num_hosts=k, host_index=i, coordinator=coordinator if k > 1 else None)


def initialize(cluster: Cluster, timeout_s: int = 300) -> None:
    """Connect to the other processes (before any other JAX call). A single host does nothing."""
    if not cluster.multi:
        return
    import jax
    jax.distributed.initialize(coordinator_address=cluster.coordinator, num_processes=cluster.num_hosts,
                               process_id=cluster.host_index, initialization_timeout=timeout_s)


def barrier(name: str = BARRIER, timeout_s: float = 24 * 3600) -> None:
    """Wait until every process reached ``name`` (the coordination service's barrier; no device
    collective, so it works on any backend). A single process returns at once."""
    from jax._src import distributed as D
    client = D.global_state.client
    if client is None:
        return
    client.wait_at_barrier(name, int(timeout_s * 1000))


# ----------------------------------------------------------------------------- files
def part_files(out: str) -> List[str]:
    """Every host's part file in ``out``, by host index."""
    found = [p for p in glob.glob(os.path.join(out, "episodes.part-*.jsonl")) if PART_RE.search(p)]
    return sorted(found, key=lambda p: int(PART_RE.search(p).group(1)))


def read_all(out: str) -> List[Dict[str, Any]]:
    """Every finished episode in ``out``: the merged file and every part, one record per key
    (task, split, seed, index). Where two files hold the same key (an episode run twice: a host
    re-ran it before the merge saw it), the merged file's record wins, then the lowest host's."""
    merged: Dict[Tuple, Dict[str, Any]] = {}
    for path in [os.path.join(out, "episodes.jsonl")] + part_files(out):
        for r in R.read_episodes(path):
            merged.setdefault(R.episode_key(r), r)
    return list(merged.values())


def write_merged(out: str, records: Sequence[Mapping[str, Any]]) -> str:
    """Write ``records`` as ``out/episodes.jsonl`` atomically (sorted by key), replacing it."""
    lines = [json.dumps(r, sort_keys=True, default=R._json_default) for r in sorted(records, key=R.episode_key)]
    path = os.path.join(out, "episodes.jsonl")
    R.atomic_write(path, "".join(line + "\n" for line in lines))
    return path


def read_metas(out: str) -> List[Dict[str, Any]]:
    metas = []
    for p in sorted(glob.glob(os.path.join(out, "meta.part-*.json"))):
        try:
            with open(p) as f:
                metas.append(json.load(f))
        except (OSError, json.JSONDecodeError):
            continue
    return sorted(metas, key=lambda m: m.get("host_index", 0))


def merge(out: str, suites: Optional[Mapping[str, str]] = None, plot: bool = True,
          metadata: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """Gather every part of ``out`` into ``episodes.jsonl`` and the derived files; returns results.

    Metadata: ``metadata`` (the merging run's own, e.g. a single-process ``--resume`` of a
    multi-part directory), else host 0's (config, versions, device, ...); plus ``hosts``: each
    part's metadata (devices, episodes run, wall time, episodes/hour)."""
    if not os.path.isdir(out):
        raise ConfigError(f"field 'out': {out} is not a directory")
    records = read_all(out)
    if not records:
        raise ConfigError(f"field 'out': no finished episodes in {out} (no episodes.jsonl, no episodes.part-*.jsonl)")
    write_merged(out, records)
    metas = read_metas(out)
    meta: Dict[str, Any] = dict(metadata) if metadata is not None else (dict(metas[0]) if metas else {})
    meta.pop("host_index", None)
    meta["hosts"] = [{k: m.get(k) for k in ("host_index", "num_hosts", "device", "devices", "throughput", "wall_s")}
                     for m in metas]
    meta["merged_parts"] = [os.path.basename(p) for p in part_files(out)]
    if suites is None:
        suites = {r["task"]: r.get("suite") for r in records}
    from ledger_jax.planner import planner_label
    planner = meta.get("config", {}).get("planner") or records[0].get("planner", "")
    return R.write_all(out, records, suites, meta, planner_label(planner), plot=plot)

