"""Sweep configuration: one frozen dataclass, loaded from TOML/JSON files and CLI flags.

Host code. Every field can be set in a config file under ``configs/`` or with the
matching ``--flag`` (underscores become dashes). Unknown fields, unknown names and
bad values raise ``ConfigError`` naming the field and suggesting the closest valid one.
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import os
from typing import Any, Dict, Iterable, Mapping, Optional, Sequence, Tuple, Union

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    tomllib = None  # type: ignore

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
AUTO = "auto"       # field 'backend': MJX on an accelerator, else C MuJoCo (``resolved``)
PRIVILEGE_NAMES = {"perception": "PERCEPTIONS", "on_defer": "ON_DEFER", "captioner": "CAPTIONERS",
                   "perception_shadows": "SHADOWS"}      # name fields whose registry is ledger_jax.privilege


def valid_names(field: str) -> Tuple[str, ...]:
    """The valid values of a name field, read from the registry that owns them (imported on use:
    they pull in JAX and MuJoCo)."""
    if field == "split":
        from envs.tasks.base import SPLITS
        return tuple(SPLITS)
    if field == "backend":
        from envs.physics import BACKENDS
        return (AUTO, *BACKENDS)
    if field == "decision_loop":
        from ledger_jax.planner.types import DECISION_LOOPS
        return tuple(DECISION_LOOPS)
    if field == "mps":
        from ledger_jax.mps import MODES
        return tuple(MODES)
    if field == "policy":
        from policies import POLICIES
        return tuple(POLICIES)
    if field == "planner":
        from ledger_jax.planner import PLANNERS
        return tuple(PLANNERS)
    if field in PRIVILEGE_NAMES:
        from ledger_jax import privilege as PV
        return tuple(getattr(PV, PRIVILEGE_NAMES[field]))
    raise KeyError(f"field {field!r} is not a name field")


class ConfigError(ValueError):
    """A configuration field or value is invalid; the message names it."""


def suggest(name: str, valid: Iterable[str]) -> str:
    valid = list(valid)
    close = difflib.get_close_matches(name, valid, n=1, cutoff=0.4)
    return f"; did you mean {close[0]!r}?" if close else ""


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """What a sweep runs. Defaults are the embedded CPU smoke run."""
    tasks: Tuple[str, ...] = ("all",)
    split: str = "test"
    episodes: int = 2
    seeds: Tuple[int, ...] = (7,)
    planner: str = "ledger"
    policy: str = "scripted"
    checkpoint: Optional[str] = None
    backend: str = "auto"
    batch: int = 16
    devices: Union[int, str] = 1     # local devices the batch is sharded over; 'all' = every one
    workers: int = 1                 # worker processes on this machine, one task each (ledger_jax.workers)
    compile_ahead: int = 2           # threads compiling the next tasks' programs while one steps; 0: in turn
    mps: str = "auto"                # CUDA MPS for the workers on one GPU: auto | on | off (ledger_jax.mps)
    deterministic: bool = False      # GPU: XLA's deterministic ops, reproducible episodes (BENCHMARKS: 1.7x device time)
    decision_loop: str = "carry"
    out: str = "runs/smoke"
    resume: bool = False
    videos: int = 0
    chunk: int = 25
    max_reprompts: int = 2
    planner_model: Optional[str] = None
    planner_base_url: Optional[str] = None
    planner_concurrency: int = 16
    planner_timeout_s: float = 60.0
    planner_cache: Optional[str] = None
    episode_offset: int = 0
    name: str = "smoke"
    # Privilege (ledger_jax.privilege, docs/PERCEPTION.md): what is ground truth below the planner.
    perception: str = "auto"         # oracle (simulator tracks) | pixels (pixel tracker) | auto (oracle: planner oracle)
    on_defer: str = "hold"           # an empty subgoal: hold (the policy's own memory) | oracle (the privileged expert)
    transcript_error_rate: float = 0.0   # the event-log captioner's error rate per error kind
    captioner: str = "event_log"     # event_log | vlm (a video VLM given the demonstration's frames)
    vlm_model: Optional[str] = None
    vlm_base_url: Optional[str] = None
    perception_res: int = 0          # the pixel tracker's frame size (0: 256 on a GPU, 128 on a CPU)
    perception_every: int = 0        # it sees every k-th control step (0: 1 on a GPU, 4 on a CPU)
    perception_shadows: str = "auto"  # its frames' shadow rays: on | off | auto (on a GPU only)

    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["tasks"] = list(self.tasks)
        d["seeds"] = list(self.seeds)
        return d


FIELDS = {f.name: f for f in dataclasses.fields(SweepConfig)}
OR_ALL = " or 'all'"


def _coerce(name: str, value: Any) -> Any:
    """Convert a raw value (from TOML/JSON or a CLI string) to the field's type."""
    default = FIELDS[name].default
    try:
        if name == "devices":
            if isinstance(value, str) and value.strip().lower() == "all":
                return "all"
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError(value)
            return int(value)
        if name in ("tasks",):
            if isinstance(value, str):
                value = [v for v in value.replace(",", " ").split() if v]
            return tuple(str(v) for v in value)
        if name == "seeds":
            if isinstance(value, (int, str)):
                value = [v for v in str(value).replace(",", " ").split() if v]
            return tuple(int(v) for v in value)
        if isinstance(default, bool):
            if isinstance(value, str):
                if value.lower() in ("1", "true", "yes", "on"):
                    return True
                if value.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if isinstance(default, int):
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError(value)
            return int(value)
        if isinstance(default, float):
            return float(value)
        return None if value is None else str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"field {name!r}: cannot use {value!r} (expected {type(default).__name__}"
                          f"{' list' if name in ('tasks', 'seeds') else ''}"
                          f"{OR_ALL if name == 'devices' else ''})") from None


def from_mapping(data: Mapping[str, Any], base: Optional[SweepConfig] = None, source: str = "config") -> SweepConfig:
    base = base or SweepConfig()
    updates = {}
    for key, value in data.items():
        k = key.replace("-", "_")
        if k not in FIELDS:
            raise ConfigError(f"{source}: unknown field {key!r}{suggest(k, FIELDS)} "
                              f"(valid: {', '.join(sorted(FIELDS))})")
        updates[k] = _coerce(k, value)
    cfg = dataclasses.replace(base, **updates)
    try:
        validate(cfg)
    except ConfigError as e:
        if source != "command line":
            raise
        raise ConfigError(_with_flags(str(e))) from None
    return cfg


def _with_flags(message: str) -> str:
    """A message naming fields, with each field's command-line flag beside it."""
    import re
    return re.sub(r"field '(\w+)'", lambda m: f"field '{m[1]}' (--{m[1].replace('_', '-')})"
                  if m[1] in FIELDS else m[0], message)


def named_config_path(name: str) -> str:
    return os.path.join(CONFIG_DIR, f"{name}.toml")


def available_configs() -> Tuple[str, ...]:
    if not os.path.isdir(CONFIG_DIR):
        return ()
    return tuple(sorted(f[:-5] for f in os.listdir(CONFIG_DIR) if f.endswith(".toml")))


def load_file(path_or_name: str, base: Optional[SweepConfig] = None) -> SweepConfig:
    """Load a config file (TOML or JSON), or a shipped config by name (``smoke``, ``paper``...)."""
    path = path_or_name
    if not os.path.exists(path):
        named = named_config_path(path_or_name)
        if os.path.exists(named):
            path = named
        else:
            raise ConfigError(f"config {path_or_name!r} not found (no such file, and no shipped config of that "
                              f"name{suggest(path_or_name, available_configs())}; shipped: "
                              f"{', '.join(available_configs())})")
    with open(path, "rb") as f:
        raw = f.read()
    try:
        if path.endswith(".json"):
            data = json.loads(raw)
        else:
            data = tomllib.loads(raw.decode())
    except Exception as e:  # noqa: BLE001 - any parse error becomes a ConfigError naming the file
        raise ConfigError(f"config file {path}: cannot parse: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: top level must be a table of fields")
    return from_mapping(data, base, source=f"config file {path}")


def validate(cfg: SweepConfig) -> None:
    def choice(field: str, value: str, valid: Sequence[str]):
        if value not in valid:
            raise ConfigError(f"field {field!r}: unknown value {value!r}{suggest(value, valid)} "
                              f"(valid: {', '.join(valid)})")

    for field in ("split", "backend", "decision_loop", "mps"):
        choice(field, getattr(cfg, field), valid_names(field))
    for field in ("episodes", "batch", "chunk"):
        if getattr(cfg, field) < 1:
            raise ConfigError(f"field {field!r}: must be >= 1, got {getattr(cfg, field)}")
    for field in ("videos", "max_reprompts", "episode_offset"):
        if getattr(cfg, field) < 0:
            raise ConfigError(f"field {field!r}: must be >= 0, got {getattr(cfg, field)}")
    if cfg.devices != "all":
        if not isinstance(cfg.devices, int) or isinstance(cfg.devices, bool) or cfg.devices < 1:
            raise ConfigError(f"field 'devices': must be a count >= 1 or 'all', got {cfg.devices!r}")
        if cfg.batch % cfg.devices:
            raise ConfigError(f"field 'batch' ({cfg.batch}) must be a multiple of field 'devices' ({cfg.devices}): "
                              f"every device steps batch/devices episodes")
    if cfg.workers < 1:
        raise ConfigError(f"field 'workers': must be >= 1, got {cfg.workers}")
    if cfg.compile_ahead < 0:
        raise ConfigError(f"field 'compile_ahead': must be >= 0 (0: compile each task in its turn), got {cfg.compile_ahead}")
    if cfg.workers > 1 and cfg.devices != 1:
        raise ConfigError(f"field 'workers': {cfg.workers} worker processes share this machine's device, each "
                          f"stepping its own task on one device; it cannot be combined with field 'devices' "
                          f"({cfg.devices!r}): use devices = 1, or workers = 1 to shard over the devices")
    if not cfg.seeds:
        raise ConfigError("field 'seeds': needs at least one seed")
    if not cfg.tasks:
        raise ConfigError("field 'tasks': needs at least one task, suite name or 'all'")
    privilege(cfg, accelerator=False)


def privilege(cfg: SweepConfig, accelerator: Optional[bool] = None):
    """The run's privilege settings (``ledger_jax.privilege.Privilege``: ``auto`` values decided for
    an accelerator when ``accelerator``, else for a CPU; None: for the physics backend, an
    accelerator unless it is ``cpu`` (``auto``: JAX's default backend)); a setting that cannot be
    honoured is a ``ConfigError`` naming the fields."""
    from ledger_jax import privilege as PV
    if accelerator is None:
        if cfg.backend == AUTO:
            import jax
            accelerator = jax.default_backend() != "cpu"
        else:
            accelerator = cfg.backend != "cpu"
    try:
        return PV.resolve(cfg.planner, cfg.policy, accelerator, perception=cfg.perception, on_defer=cfg.on_defer,
                          transcript_error_rate=cfg.transcript_error_rate, captioner=cfg.captioner,
                          vlm_model=cfg.vlm_model, perception_res=cfg.perception_res,
                          perception_every=cfg.perception_every, perception_shadows=cfg.perception_shadows,
                          vlm_base_url=cfg.vlm_base_url)
    except PV.PrivilegeError as e:
        raise ConfigError(str(e)) from None


def resolved(cfg: SweepConfig, in_child: bool = False) -> SweepConfig:
    """``cfg`` with field 'backend' ``auto`` replaced by the backend it means on this machine (mjx on
    an accelerator, else cpu), and the privilege fields' ``auto`` / 0 values by what they mean there
    (``privilege``), so everything after (and results.json's config) reads concrete values. Asking
    starts JAX's backend; ``in_child``: ask a short-lived child process instead (a process that must
    not hold the device, the ``--workers`` parent)."""
    cfg = _resolved_backend(cfg, in_child)
    pv = privilege(cfg)
    return dataclasses.replace(cfg, perception=pv.perception, perception_res=pv.perception_res,
                               perception_every=pv.perception_every,
                               perception_shadows="on" if pv.perception_shadows else "off")


def _resolved_backend(cfg: SweepConfig, in_child: bool) -> SweepConfig:
    if cfg.backend != AUTO:
        return cfg
    if in_child:
        import subprocess
        import sys
        env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false")
        code = "from envs.physics import resolve_backend; print(resolve_backend('auto'))"
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
        backend = r.stdout.strip().splitlines()[-1] if r.returncode == 0 and r.stdout.strip() else ""
        if backend not in valid_names("backend"):
            raise ConfigError(f"field 'backend': could not resolve 'auto' in a child process (exit {r.returncode}): "
                              f"{r.stderr.strip()[-300:]}")
    else:
        from envs.physics import resolve_backend
        backend = resolve_backend(AUTO)
    return dataclasses.replace(cfg, backend=backend)


def resolve_tasks(names: Sequence[str], registry: Mapping[str, Any]) -> Tuple[str, ...]:
    """Expand 'all' and suite names (those of the registry's tasks) into task names, in registry
    order; unknown names raise."""
    order = list(registry)
    suites = list(dict.fromkeys(s for s in (getattr(registry[t], "suite", None) for t in order) if s))
    out = []
    for n in names:
        if n.lower() == "all":
            out.extend(order)
        elif n in suites or n.capitalize() in suites:
            suite = n if n in suites else n.capitalize()
            out.extend(t for t in order if getattr(registry[t], "suite", None) == suite)
        elif n in registry:
            out.append(n)
        else:
            valid = order + suites + ["all"]
            raise ConfigError(f"field 'tasks': unknown task {n!r}{suggest(n, valid)} "
                              f"(valid: {', '.join(valid)})")
    seen = set()
    return tuple(t for t in out if not (t in seen or seen.add(t)))
