"""Episodes sharded over local devices: a 1-D ``Mesh`` over the episode (slot) axis.

The closed loop's slot pytree is ``[B, ...]`` in every leaf (physics, tracker/ledger, boundary
detector, policy state). With ``--devices N`` it lives split in N blocks of ``B / N`` episodes,
one per local device, and the jitted units (chunk, refill, begin, stop) run on all N devices.

Why ``shard_map`` and not plain GSPMD: the ``cpu`` physics backend is a custom call into C
MuJoCo, and XLA's SPMD partitioner does not partition a custom call (it runs once, on one
device, with the whole batch gathered to it). Inside ``shard_map`` each device runs the
per-shard program, its own call included, on its own ``B / N`` episodes. Episodes are
independent, so the body needs no collective: the same single-episode code, vmapped over the
local block. With N = 1 the mesh has one device and the program is the unsharded one.

Per-episode results do not depend on N: each episode's RNG comes from (task, split, seed,
index), and the per-episode arithmetic is the same whatever the local batch (checked by
tests/test_sharding.py, 4 forced host devices against 1).
"""
from __future__ import annotations

from typing import Any, Callable, Sequence, Union

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from ledger_jax.config import ConfigError

AXIS = "episodes"
Devices = Union[int, str]


class DeviceError(ConfigError):
    """``devices`` asks for more devices than exist, or for a bad value; the message names the field."""


def available(platform: str | None = None) -> int:
    """Local devices of this process (on a CPU host: 1 unless XLA_FLAGS forces more)."""
    return len(jax.local_devices(backend=platform))


def resolve(devices: Devices, batch: int | None = None) -> int:
    """The device count ``devices`` names: an int >= 1 or ``'all'`` (every local device).

    Errors name the field: more than exist (lists how many there are), or ``batch`` not a
    multiple of the count."""
    n_avail = available()
    if isinstance(devices, str):
        if devices.strip().lower() != "all":
            try:
                devices = int(devices)
            except ValueError:
                raise DeviceError(f"field 'devices': expected a count >= 1 or 'all', got {devices!r}") from None
        else:
            devices = n_avail
    if devices < 1:
        raise DeviceError(f"field 'devices': must be >= 1 or 'all', got {devices}")
    if devices > n_avail:
        kinds = sorted({d.device_kind for d in jax.local_devices()})
        hint = (" (on a CPU host, XLA_FLAGS=--xla_force_host_platform_device_count=N gives N devices)"
                if jax.default_backend() == "cpu" else "")
        raise DeviceError(f"field 'devices': asked for {devices} devices but this process has {n_avail} local "
                          f"device(s) ({', '.join(kinds)}; platform {jax.default_backend()}){hint}")
    if batch is not None and batch % devices:
        raise DeviceError(f"field 'batch' ({batch}) must be a multiple of field 'devices' ({devices}): every "
                          f"device steps batch/devices episodes")
    return devices


def round_up(batch: int, devices: int) -> int:
    """The smallest multiple of ``devices`` >= ``batch`` (extra slots stay empty and masked)."""
    return -(-batch // devices) * devices


def episode_mesh(devices: int) -> Mesh:
    """A 1-D mesh over the first ``devices`` local devices, axis ``AXIS``."""
    return Mesh(np.asarray(jax.local_devices()[:devices]), (AXIS,))


def batch_sharding(mesh: Mesh, axis: int = 0) -> NamedSharding:
    """Sharding of an array whose ``axis`` is the episode axis."""
    return NamedSharding(mesh, P(*([None] * axis), AXIS))


def put(tree: Any, mesh: Mesh, axis: int = 0) -> Any:
    """# host: place a pytree of [.., B, ..] arrays (numpy or jax) on the mesh, split along ``axis``."""
    sh = batch_sharding(mesh, axis)
    return jax.tree.map(lambda x: jax.device_put(x, sh), tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """# host: a full copy of ``tree`` on every device of the mesh (e.g. policy parameters)."""
    sh = NamedSharding(mesh, P())
    return jax.tree.map(lambda x: jax.device_put(x, sh), tree)


def _spec(axis: Any) -> Any:
    """Episode-axis position -> PartitionSpec (a pytree prefix: one int per argument or output)."""
    if axis is None:
        return P()
    if isinstance(axis, int):
        return P(*([None] * axis), AXIS)
    return type(axis)(_spec(a) for a in axis) if isinstance(axis, (tuple, list)) else axis


def over_episodes(fn: Callable, mesh: Mesh, in_axes: Sequence[Any], out_axes: Any) -> Callable:
    """``fn`` run per device on its block of episodes (``shard_map`` over ``AXIS``).

    ``in_axes``: one entry per positional argument, the position of the episode axis in every leaf
    of that argument (``None``: replicated); ``out_axes`` the same for the outputs (a pytree prefix,
    e.g. ``(0, 1)`` for ``(slots [B, ...], record [K, B, ...])``). ``fn`` sees the local block
    (``B / N`` episodes) and must not mix episodes (there is no collective). Jit the result."""
    # check_vma off: custom calls (C MuJoCo physics) carry no varying-axes type information.
    return jax.shard_map(fn, mesh=mesh, in_specs=tuple(_spec(a) for a in in_axes), out_specs=_spec(out_axes),
                         check_vma=False)
