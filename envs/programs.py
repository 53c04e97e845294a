"""A bounded, per-process cache of objects that hold compiled programs (runners).

Every XLA CPU executable keeps its machine code in memory mappings of its own, and a runner holds
tens of executables. A process that kept every runner it ever built (a sweep over all 16 tasks, a
``record --tasks all``, a test worker) ran into the kernel's limit on mappings per process
(``vm.max_map_count``, 65,530 by default): LLVM's next allocation then failed ("Cannot allocate
memory") and the process died in the compiler with a segmentation fault. A ``ProgramCache`` keeps
the ``capacity`` most recently used entries; an evicted runner's executables are freed once nothing
else refers to it (JAX's own compilation caches are keyed weakly on the traced functions).
"""
from __future__ import annotations

import collections
import gc
import threading
import weakref
from typing import Any, Hashable, Optional

_CACHES: "weakref.WeakSet[ProgramCache]" = weakref.WeakSet()


class ProgramCache:
    """# host: least-recently-used ``key -> runner`` map of at most ``capacity`` entries; thread safe."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"ProgramCache capacity must be at least 1, got {capacity}")
        self.capacity = int(capacity)
        self._items: "collections.OrderedDict[Hashable, Any]" = collections.OrderedDict()
        self._lock = threading.Lock()
        _CACHES.add(self)

    def get(self, key: Hashable) -> Optional[Any]:
        """The entry (now the most recently used), or None."""
        with self._lock:
            v = self._items.get(key)
            if v is not None:
                self._items.move_to_end(key)
            return v

    def put(self, key: Hashable, value: Any) -> Any:
        """Store ``value`` unless ``key`` holds one already (that one is returned: two threads
        building the same runner end up sharing the first), evicting the least recently used."""
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            self._items[key] = value
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
            return value

    def ensure(self, capacity: int) -> None:
        """Hold at least ``capacity`` entries (a sweep compiling N tasks ahead needs N + 2)."""
        with self._lock:
            self.capacity = max(self.capacity, int(capacity))

    def items(self):
        """A snapshot of the ``(key, runner)`` pairs, least recently used first."""
        with self._lock:
            return list(self._items.items())

    def pop(self, key: Hashable, default: Any = None) -> Any:
        with self._lock:
            return self._items.pop(key, default)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._items


def clear_all() -> None:
    """Empty every program cache of this process and collect what they held (tests call this
    between modules)."""
    for c in list(_CACHES):
        c.clear()
    gc.collect()
