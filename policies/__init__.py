"""Low-level policies: registry ``POLICIES`` and ``make_policy(name, **opts)``.

- ``scripted``: the scripted executor (``policies.scripted``): executes one subgoal sentence at the
  pixel it is given; an empty subgoal falls back to the task's privileged expert (labelled as
  privileged memory in the results).
- ``pi05``: the Flax pi0.5 port with the frame-sampling modulator (``policies.pi05``), loaded from an
  openpi params directory (``--checkpoint DIR``).
"""
from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Callable, Dict, Optional


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """What the harness needs to know to drive a policy."""
    name: str
    checkpoint: Optional[str] = None
    options: Dict[str, Any] = dataclasses.field(default_factory=dict)


def _scripted(checkpoint=None, **opts) -> PolicySpec:
    if checkpoint:
        raise ValueError("policy 'scripted' takes no --checkpoint (it has no weights)")
    return PolicySpec("scripted", None, opts)


def _pi05(checkpoint=None, **opts) -> PolicySpec:
    """Loads the weights now (``policies.pi05_spec``), so a bad checkpoint fails before any episode;
    the loaded ``Pi05Policy`` travels in ``options["model"]``."""
    from policies import pi05_spec
    if "model" not in opts:
        opts["model"] = pi05_spec.load(checkpoint)
    return PolicySpec("pi05", checkpoint, opts)


POLICIES: Dict[str, Callable[..., PolicySpec]] = {"scripted": _scripted, "pi05": _pi05}


def make_policy(name: str, **opts) -> PolicySpec:
    if name not in POLICIES:
        close = difflib.get_close_matches(name, POLICIES, n=1, cutoff=0.0)
        raise KeyError(f"unknown policy {name!r}; valid: {', '.join(POLICIES)} (closest: {close[0]!r})")
    return POLICIES[name](**opts)
