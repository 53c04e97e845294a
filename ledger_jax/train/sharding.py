"""Data parallelism and FSDP over a ``jax.sharding.Mesh`` of every device (``jax.devices()``).

One mesh axis, ``data``: the batch is split along it; parameters, optimiser state and EMA are
replicated, or with ``fsdp`` sharded along their largest axis that the device count divides
(openpi's ``fsdp_sharding`` rule: arrays under ``min_bytes`` stay replicated). GSPMD inserts the
collectives, so the step function is the same code for 1 device, N local devices and N hosts;
with several processes (``jax.distributed``) every process feeds its own rows of the global
batch (``global_batch``).
"""
from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "data"
FSDP_MIN_BYTES = 4 * 2 ** 20


def make_mesh() -> Mesh:
    return Mesh(np.asarray(jax.devices()), (AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def array_sharding(shape, itemsize: int, mesh: Mesh, fsdp: bool, min_bytes: int = FSDP_MIN_BYTES) -> NamedSharding:
    n = mesh.shape[AXIS]
    if not fsdp or n == 1 or int(np.prod(shape)) * itemsize < min_bytes:
        return replicated(mesh)
    for axis in np.argsort(shape)[::-1]:
        if shape[axis] % n == 0:
            spec = [None] * len(shape)
            spec[axis] = AXIS
            return NamedSharding(mesh, P(*spec))
    return replicated(mesh)


def state_shardings(abstract: Any, mesh: Mesh, fsdp: bool, min_bytes: int = FSDP_MIN_BYTES):
    """A sharding per leaf of an abstract train state (scalars and small arrays replicated)."""
    return jax.tree.map(lambda a: array_sharding(a.shape, np.dtype(a.dtype).itemsize, mesh, fsdp, min_bytes),
                        abstract)


def local_rows(global_batch: int):  # host
    """This process's rows ``[lo, hi)`` of a global batch (equal shares, process order)."""
    n, i = jax.process_count(), jax.process_index()
    if global_batch % (n * jax.local_device_count()):
        from ledger_jax.train.config import TrainConfigError
        k = jax.local_device_count()
        raise TrainConfigError(f"field 'batch': {global_batch} must divide by the {n * k} devices "
                               f"({n} processes x {k} local devices)")
    share = global_batch // n
    return i * share, (i + 1) * share


def global_batch(local: Any, mesh: Mesh, global_size: int):  # host
    """This process's rows (a pytree of numpy arrays, ``None`` leaves kept) -> global arrays sharded on
    the batch axis."""
    sh = batch_sharding(mesh)

    def put(x):
        shape = (global_size,) + tuple(np.shape(x)[1:])
        return jax.make_array_from_process_local_data(sh, np.asarray(x), shape)

    return jax.tree.map(put, local)
