"""CUDA MPS for ``--workers N`` on one GPU (host code).

Why: the worker processes of a ``--workers`` sweep share one GPU. Without MPS their kernels are
time-sliced: one process's kernels at a time. The closed loop's physics step at ~150 worlds is
latency-bound (small kernels), so time slicing adds no device throughput. Under the CUDA
Multi-Process Service the processes' kernels run at once. Measured on one H100 (BENCHMARKS.md,
"Physics at the closed loop's batch"): 4 processes of the 150-world physics bench, 43,600 steps/s
together when time-sliced, 101,200 under MPS (2.3x).

How: ``field 'mps'``: ``"off"``, ``"on"`` (fail when MPS cannot start), ``"auto"`` (the default:
MPS when there is more than one worker, the backend is not ``cpu`` and ``nvidia-cuda-mps-control``
is on PATH; otherwise, or when its start fails, time slicing with a warning). A private control
daemon is started with its own pipe and log directories (``CUDA_MPS_PIPE_DIRECTORY`` /
``CUDA_MPS_LOG_DIRECTORY`` under a temporary directory), handed to the children through their
environment, and told to ``quit`` when the sweep ends, however it ends. Where the environment
already names ``CUDA_MPS_PIPE_DIRECTORY`` (an MPS server someone runs), the children use that one
and nothing is started or stopped. What was used is recorded in ``metadata.mps``.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from typing import Dict, Optional

from ledger_jax import config as C

CONTROL = "nvidia-cuda-mps-control"
MODES = ("auto", "on", "off")     # field 'mps'
START_TIMEOUT_S = 30.0


class MpsError(C.ConfigError):
    """``mps = "on"`` and the daemon could not be started; the message names the field and says why."""


class Mps:
    """# host: the MPS daemon of one sweep. ``start()`` returns the environment the children
    need (empty: none); ``stop()`` ends a daemon this object started; ``state`` is what
    ``metadata.mps`` records."""

    def __init__(self, mode: str, workers: int, backend: str, control: Optional[str] = None):
        if mode not in MODES:
            raise ValueError(f"field 'mps': unknown mode {mode!r} (valid: {', '.join(MODES)})")
        if backend == C.AUTO:
            raise ValueError("field 'backend': resolve 'auto' first (ledger_jax.config.resolved)")
        self.mode, self.workers, self.backend = mode, workers, backend
        self.control = control if control is not None else shutil.which(CONTROL)
        self.root: Optional[str] = None
        self.env: Dict[str, str] = {}
        self.state = "off"

    def _unavailable(self, why: str) -> Dict[str, str]:
        if self.mode == "on":
            raise MpsError(f"field 'mps': 'on' but CUDA MPS cannot start: {why}; use mps = 'auto' (time slicing "
                           f"when MPS is missing) or 'off'")
        print(f"warning: CUDA MPS not used ({why}); the {self.workers} workers share the GPU by time slicing",
              file=sys.stderr)
        self.state = f"off ({why})"
        return {}

    def start(self) -> Dict[str, str]:
        if self.mode == "off" or self.workers < 2:
            self.state = "off" if self.mode == "off" else "off (one worker)"
            return {}
        if self.backend == "cpu":
            if self.mode == "on":
                raise MpsError("field 'mps': 'on' needs a GPU backend, but field 'backend' is 'cpu'")
            self.state = "off (backend cpu)"
            return {}
        if os.environ.get("CUDA_MPS_PIPE_DIRECTORY"):
            self.state = f"external ({os.environ['CUDA_MPS_PIPE_DIRECTORY']})"
            return {}
        if not self.control:
            return self._unavailable(f"{CONTROL} not found on PATH")
        self.root = tempfile.mkdtemp(prefix="ledger_jax_mps_")
        env = {"CUDA_MPS_PIPE_DIRECTORY": os.path.join(self.root, "pipe"),
               "CUDA_MPS_LOG_DIRECTORY": os.path.join(self.root, "log")}
        for d in env.values():
            os.makedirs(d)
        try:
            r = subprocess.run([self.control, "-d"], env=dict(os.environ, **env), capture_output=True, text=True,
                               timeout=START_TIMEOUT_S)
            ok, why = r.returncode == 0, f"{CONTROL} -d exited {r.returncode}: {(r.stderr or r.stdout).strip()[:200]}"
        except (OSError, subprocess.TimeoutExpired) as e:
            ok, why = False, f"{CONTROL} -d: {e}"
        if not ok:
            shutil.rmtree(self.root, ignore_errors=True)
            self.root = None
            return self._unavailable(why)
        self.env = env
        self.state = "on (private daemon)"
        return dict(env)

    def stop(self) -> None:
        """Quit the daemon this object started (idempotent; errors are reported, not raised: the
        sweep's results are already written)."""
        if not self.env:
            return
        env, self.env = self.env, {}
        try:
            subprocess.run([self.control], input="quit\n", env=dict(os.environ, **env), capture_output=True,
                           text=True, timeout=START_TIMEOUT_S)
        except (OSError, subprocess.TimeoutExpired) as e:
            print(f"warning: could not stop the CUDA MPS daemon ({e}); pipe directory "
                  f"{env['CUDA_MPS_PIPE_DIRECTORY']}", file=sys.stderr)
            return
        shutil.rmtree(self.root, ignore_errors=True)
