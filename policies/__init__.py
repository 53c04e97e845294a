"""Low-level policies: registry ``POLICIES`` and ``make_policy(name, **opts)``.

Every policy follows one protocol (``policies.base``: ``init``, ``begin``, ``act`` on the device,
``before_chunk`` on the host), so the closed loop drives any of them the same way.

- ``scripted``: the scripted executor (``policies.scripted``): executes one subgoal sentence at the
  pixel it is given; an empty subgoal falls back to the task's privileged expert (labelled as
  privileged memory in the results).
- ``pi05``: the Flax pi0.5 port with the frame-sampling modulator (``policies.pi05``), loaded from an
  openpi params directory (``--checkpoint DIR``); its closed-loop part is ``policies.pi05.closed_loop``.
"""
from __future__ import annotations

import difflib
from typing import Callable, Dict

from policies.base import ChunkStart, Policy


def _scripted(checkpoint=None, **opts) -> Policy:
    if checkpoint:
        raise ValueError("policy 'scripted' takes no --checkpoint (it has no weights)")
    from policies.scripted import ScriptedPolicy
    return ScriptedPolicy(**opts)


def _pi05(checkpoint=None, model=None) -> Policy:
    """Loads the weights now (``policies.pi05_spec``), so a bad checkpoint fails before any episode;
    ``model``: a ``Pi05Policy`` already loaded (in-process evaluation of weights being trained)."""
    from policies import pi05_spec
    from policies.pi05.closed_loop import Pi05LoopPolicy
    return Pi05LoopPolicy(pi05_spec.load(checkpoint) if model is None else model, checkpoint)


POLICIES: Dict[str, Callable[..., Policy]] = {"scripted": _scripted, "pi05": _pi05}


def check_name(name: str) -> None:
    """``KeyError`` naming the valid policies, closest first, when ``name`` is not registered."""
    if name not in POLICIES:
        close = difflib.get_close_matches(name, POLICIES, n=1, cutoff=0.0)
        raise KeyError(f"unknown policy {name!r}; valid: {', '.join(POLICIES)} (closest: {close[0]!r})")


def make_policy(name: str, **opts) -> Policy:
    check_name(name)
    return POLICIES[name](**opts)


__all__ = ["POLICIES", "ChunkStart", "Policy", "check_name", "make_policy"]
