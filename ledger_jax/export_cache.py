"""Traced programs kept on disk (``jax.export``), so a warm run skips Python tracing and lowering.

Host code. JAX's persistent compilation cache skips XLA's compilation, but every new process still
traces each program in Python and lowers it to StableHLO before it can look the compiled program
up. For a task's closed-loop chunk (MJX physics, tracker, ledger, executor, vmapped, in a loop)
that alone took 20.9 s of tracing and 3.7 s of lowering on the development CPU (ButtonUnmaskSwap,
150 slots), and the warm-cache paper runs on the GPU spent 23-54 s per task "compiling".

``ExportedJit(name, fn, key)`` behaves like ``jax.jit(fn, donate_argnums=...)``. On its first call
with a given argument signature it looks for ``<dir>/<name>-<hash>.jaxexport``: the program
serialised by ``jax.export`` together with its output tree. Found: it is deserialised and called
(lowering embeds the stored module; no Python tracing of ``fn``). Missing: ``fn`` is traced and
exported once, the file written atomically, then called the same way, so the first run and every
later run execute the same module (and share one persistent-cache entry).

The hash covers everything the trace can depend on: the source of ``envs``, ``ledger_jax`` and
``policies`` (every ``.py`` file), the versions of jax, jaxlib, mujoco and mujoco-mjx, JAX's x64
flag, the caller's ``key`` (task, backend, batch, chunk, ...; what the runner's closure captured),
the module constants a process has changed at run time (``patched_constants``: a test or a user
that sets ``envs.tasks.base.EPISODE_LIMIT = 200`` traces a different program from the same
source), and the argument tree with every leaf's shape and dtype. A changed line of code is a new file, never
a stale program. A file that cannot be read (corrupt, from another jax) is reported once, replaced
by a fresh export, and the run goes on.

Not for programs with host callbacks (``jax.export`` cannot serialise them) or with large
closed-over constants (pi0.5 weights); callers use plain ``jax.jit`` there. The ``cpu`` physics
backend's C MuJoCo step is a named custom call (``CUSTOM_CALLS``), not a callback, so it exports.
"""
from __future__ import annotations

import ast
import functools
import hashlib
import os
import pickle
import re
import sys
import tempfile
import threading
import time
import warnings
from typing import Any, Callable, Dict, Optional, Sequence, Tuple

import jax

FORMAT = 1
LOAD_EVENT = "/jax/core/compile/ledger_export_load_duration"
_PACKAGES = ("envs", "ledger_jax", "policies")
_DIR: Optional[str] = None
# Custom-call targets this project registers in every process that runs its programs (the ``cpu``
# physics backend's C MuJoCo step, ``envs.physics.cpu``); jax.export refuses unknown ones.
CUSTOM_CALLS = ("ledger_jax_mujoco_step",)
STATS = {"loaded": 0, "exported": 0, "replaced": 0, "failed": 0}


def set_directory(path: Optional[str]) -> None:
    """Where exports live (``None``: off, every ``ExportedJit`` is a plain ``jax.jit``)."""
    global _DIR
    if path:
        try:
            import flatbuffers  # noqa: F401  (jax.export's serialisation needs it)
        except ImportError:
            warnings.warn("ledger_jax export cache off: the 'flatbuffers' package is missing "
                          "(pip install flatbuffers); every run traces its programs again")
            path = None
    _DIR = path
    if path:
        os.makedirs(path, exist_ok=True)


def directory() -> Optional[str]:
    return _DIR


@functools.lru_cache(maxsize=None)
def code_fingerprint() -> str:
    """sha256 over the project's Python sources and the versions that shape a trace."""
    import importlib
    h = hashlib.sha256(f"format {FORMAT}\n".encode())
    for pkg in _PACKAGES:
        mod = importlib.import_module(pkg)
        root = os.path.dirname(os.path.abspath(mod.__file__))
        for dirpath, dirnames, files in os.walk(root):
            dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
            for f in sorted(files):
                if f.endswith(".py"):
                    p = os.path.join(dirpath, f)
                    h.update(os.path.relpath(p, os.path.dirname(root)).encode() + b"\0")
                    with open(p, "rb") as fh:
                        h.update(hashlib.sha256(fh.read()).digest())
    from importlib import metadata
    vers = []
    # Installed distributions' versions (read from their metadata: nothing is imported, so a cpu
    # run never loads MJX).
    for m in ("jax", "jaxlib", "mujoco", "mujoco-mjx"):
        try:
            vers.append(f"{m}={metadata.version(m)}")
        except metadata.PackageNotFoundError:
            vers.append(f"{m}=absent")
    vers.append(f"x64={jax.config.jax_enable_x64}")
    h.update("\n".join(vers).encode())
    return h.hexdigest()


_PARSE_LOCK = threading.Lock()
_CONSTANT = re.compile(r"_?[A-Z][A-Z0-9_]*$")


def _immutable(v) -> bool:
    if isinstance(v, (bool, int, float, complex, str, bytes, type(None))):
        return True
    return isinstance(v, tuple) and all(_immutable(x) for x in v)


@functools.lru_cache(maxsize=None)
def _source_literals(path: str) -> Dict[str, Any]:
    """``{NAME: value}`` of a module's top-level ``NAME = <literal>`` constants (immutable literals:
    numbers, strings, tuples of them), read from its source. Names a function rebinds with
    ``global`` are module state, not constants, and are left out; so is a name whose last top-level
    assignment is not a literal."""
    try:
        with open(path, "rb") as f, _PARSE_LOCK:     # CPython's parser is not safe in two threads at once
            tree = ast.parse(f.read(), filename=path)
    except (OSError, SyntaxError, ValueError):
        return {}
    state = {n for node in ast.walk(tree) if isinstance(node, ast.Global) for n in node.names}
    out: Dict[str, Any] = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            name, value = node.targets[0].id, node.value
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value is not None:
            name, value = node.target.id, node.value
        else:
            continue
        if not _CONSTANT.match(name) or name in state:
            continue
        try:
            v = ast.literal_eval(value)
            constant = _immutable(v)
        except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
            constant = False                          # not a literal
        if constant:
            out[name] = v
        else:
            out.pop(name, None)
    return out


def patched_constants() -> Tuple[Tuple[str, str, str], ...]:
    """``(module, NAME, repr(value))`` for every loaded project module constant whose value differs
    from its literal in the source: what a trace can read that ``code_fingerprint`` cannot see.
    Empty in a process that changed nothing, whichever project modules it has imported, so
    unpatched processes share their files. Not covered: constants computed in the source (not
    literals), and mutable containers changed in place."""
    out = []
    for name, mod in sorted(sys.modules.items()):
        if mod is None or name.split(".")[0] not in _PACKAGES:
            continue
        path = getattr(mod, "__file__", None) or ""
        if not path.endswith(".py"):
            continue
        for k, lit in _source_literals(path).items():
            cur = getattr(mod, k, lit)
            if type(cur) is not type(lit) or cur != lit:
                out.append((name, k, repr(cur)))
    return tuple(out)


def _struct(x) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=bool(getattr(x, "weak_type", False)))


class ExportedJit:
    """``jax.jit(fn, donate_argnums=donate)`` whose trace is exported to and loaded from disk
    (module docstring). ``key``: a hashable description of everything ``fn`` closes over."""

    def __init__(self, name: str, fn: Callable, key: Tuple[Any, ...], donate_argnums: Sequence[int] = (),
                 **jit_kw):
        self.name, self.fn, self.key = name, fn, tuple(key)
        self.donate, self.jit_kw = tuple(donate_argnums), jit_kw
        self._calls: Dict[Any, Tuple[Callable, Any]] = {}
        self._plain = None

    # -- signature and file
    def _signature(self, args):
        leaves, tree = jax.tree.flatten(args)
        return leaves, tree, (tree, tuple((tuple(l.shape), str(l.dtype), bool(getattr(l, "weak_type", False)))
                                          for l in leaves))

    def path_for(self, sig) -> str:
        tree, avals = sig
        h = hashlib.sha256(repr((code_fingerprint(), patched_constants(), self.name, self.key, str(tree),
                                 avals)).encode()).hexdigest()[:32]
        return os.path.join(_DIR, f"{self.name}-{h}.jaxexport")

    def _load(self, path, n_in):
        with open(path, "rb") as f:
            blob = pickle.load(f)
        if blob.get("format") != FORMAT:
            raise ValueError(f"format {blob.get('format')!r}, expected {FORMAT}")
        exp = jax.export.deserialize(bytearray(blob["exported"]))
        if len(exp.in_avals) != n_in:
            raise ValueError(f"{len(exp.in_avals)} inputs, expected {n_in}")
        return exp, blob["out_tree"]

    def _export(self, path, tree, leaves):
        box = {}

        def flat(*xs):
            out = self.fn(*jax.tree.unflatten(tree, xs))
            out_leaves, box["out_tree"] = jax.tree.flatten(out)
            return out_leaves

        flat.__name__ = flat.__qualname__ = self.name      # compile events and logs name the program
        checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in CUSTOM_CALLS]
        exp = jax.export.export(jax.jit(flat), disabled_checks=checks)(*[_struct(l) for l in leaves])
        blob = {"format": FORMAT, "name": self.name, "exported": bytes(exp.serialize()),
                "out_tree": box["out_tree"]}
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".tmp-", suffix=".jaxexport")
        try:
            with os.fdopen(fd, "wb") as f:
                pickle.dump(blob, f, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, path)          # atomic: a concurrent worker sees the old file or the new one
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return exp, box["out_tree"]

    def _resolve(self, args):
        leaves, tree, sig = self._signature(args)
        if sig in self._calls:
            return leaves, self._calls[sig]
        path = self.path_for(sig)
        exp = None
        if os.path.exists(path):
            try:
                t0 = time.perf_counter()
                exp, out_tree = self._load(path, len(leaves))
                STATS["loaded"] += 1
                # Reported like JAX's own compile events, so run timings count it as start-up.
                jax.monitoring.record_event_duration_secs(LOAD_EVENT, time.perf_counter() - t0, fun_name=self.name)
            except Exception as e:  # noqa: BLE001  (corrupt or foreign file: export afresh)
                warnings.warn(f"ledger_jax export cache: cannot load {path} ({type(e).__name__}: {e}); "
                              f"tracing {self.name!r} again and replacing the file")
                STATS["replaced"] += 1
                exp = None
        if exp is None:
            try:
                exp, out_tree = self._export(path, tree, leaves)
                STATS["exported"] += 1
            except Exception as e:  # noqa: BLE001  (not exportable, e.g. a host callback: plain jit)
                warnings.warn(f"ledger_jax export cache: cannot export {self.name!r} ({type(e).__name__}: "
                              f"{str(e)[:300]}); using a plain jax.jit for it")
                STATS["failed"] += 1
                hit = self._calls[sig] = None
                return leaves, hit
        # Donation in flat terms: every leaf of a donated positional argument.
        sizes = [len(jax.tree.leaves(a)) for a in args]
        starts = [sum(sizes[:i]) for i in range(len(sizes))]
        donate = tuple(j for i in self.donate for j in range(starts[i], starts[i] + sizes[i]))
        def run(*xs):
            return exp.call(*xs)

        run.__name__ = run.__qualname__ = self.name
        call = jax.jit(run, donate_argnums=donate, **self.jit_kw)
        hit = self._calls[sig] = (call, out_tree, exp)
        return leaves, hit

    def out_shapes(self, *args):
        """The outputs' ``ShapeDtypeStruct`` tree for these arguments (loads or exports; runs nothing)."""
        hit = None if _DIR is None else self._resolve(args)[1]
        if hit is None:
            return jax.eval_shape(self.fn, *args)
        _, out_tree, exp = hit
        return jax.tree.unflatten(out_tree, [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exp.out_avals])

    def compile(self, *args) -> None:
        """Compile the program for these arguments (shapes only; runs nothing), so a later call with
        the same signature starts at once (``jax.jit``'s ``lower(...).compile()``, which shares
        its caches with the call)."""
        leaves, hit = (None, None) if _DIR is None else self._resolve(args)
        if hit is None:
            if self._plain is None:
                self._plain = jax.jit(self.fn, donate_argnums=self.donate, **self.jit_kw)
            self._plain.lower(*args).compile()
        else:
            hit[0].lower(*leaves).compile()

    def __call__(self, *args):
        leaves, hit = (None, None) if _DIR is None else self._resolve(args)
        if hit is None:
            if self._plain is None:
                self._plain = jax.jit(self.fn, donate_argnums=self.donate, **self.jit_kw)
            return self._plain(*args)
        call, out_tree, _ = hit
        return jax.tree.unflatten(out_tree, call(*leaves))
