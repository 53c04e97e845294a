"""Task registry: ``TASKS`` maps the 16 RoboMME task names to task objects.

Each task lives in its own module ``envs.tasks.<module>`` defining ``TASK`` (a
``envs.tasks.base.Task`` subclass instance). Modules are imported on first access, so a
missing or broken task does not break the others; a name is registered once its module
file exists. Unknown names raise ``KeyError`` listing the valid names, closest first.
"""
from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Mapping

from envs.tasks.base import Task, closest_first

# name -> module (suite order of docs/ROBOMME_TASKS.md).
MODULES = {
    "BinFill": "bin_fill", "PickXtimes": "pick_xtimes", "SwingXtimes": "swing_xtimes",
    "StopCube": "stop_cube",
    "VideoUnmask": "video_unmask", "ButtonUnmask": "button_unmask", "VideoUnmaskSwap": "video_unmask_swap",
    "ButtonUnmaskSwap": "button_unmask_swap",
    "PickHighlight": "pick_highlight", "VideoRepick": "video_repick", "VideoPlaceButton": "video_place_button",
    "VideoPlaceOrder": "video_place_order",
    "MoveCube": "move_cube", "InsertPeg": "insert_peg", "PatternLock": "pattern_lock", "RouteStick": "route_stick",
}


class TaskRegistry(Mapping):
    """Read-only mapping name -> Task (lazily imported, cached)."""

    def __init__(self, modules):
        self._modules = dict(modules)
        self._cache = {}

    def _available(self):
        return [n for n, m in self._modules.items()
                if importlib.util.find_spec(f"envs.tasks.{m}") is not None]

    def __getitem__(self, name: str) -> Task:
        if name not in self._cache:
            if name not in self._modules or name not in self._available():
                valid = self._available()
                raise KeyError(f"unknown task {name!r}; valid tasks (closest first): "
                               f"{', '.join(closest_first(str(name), valid))}")
            mod = importlib.import_module(f"envs.tasks.{self._modules[name]}")
            self._cache[name] = mod.TASK
        return self._cache[name]

    def __iter__(self):
        return iter(self._available())

    def __len__(self):
        return len(self._available())

    def __contains__(self, name):
        return name in self._modules and name in self._available()

    def __repr__(self):
        return f"TaskRegistry({', '.join(self)})"


TASKS = TaskRegistry(MODULES)


def get_task(name: str) -> Task:
    return TASKS[name]
