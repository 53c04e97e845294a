"""What a run takes as ground truth below the planner: the settings, their defaults and the
combinations that cannot be honoured (host code; docs/PERCEPTION.md).

``resolve(...)`` turns a sweep's raw fields into a :class:`Privilege` (``auto`` values decided) or
raises :class:`PrivilegeError` naming the field(s); the sweep config wraps it in its own error type.
"""
from __future__ import annotations

import dataclasses
import difflib
from typing import Optional, Sequence

PERCEPTIONS = ("auto", "oracle", "pixels")
ON_DEFER = ("oracle", "hold")              # what the scripted executor does on an empty subgoal
CAPTIONERS = ("event_log", "vlm")
CPU_RES, CPU_EVERY = 128, 4                # the tracker's frames on a CPU (docs/PERCEPTION.md, measured)
GPU_RES, GPU_EVERY = 256, 1
SHADOWS = ("auto", "on", "off")            # the tracker's renderer draws shadow rays (auto: on a GPU only)


class PrivilegeError(ValueError):
    """A privilege setting, or a combination of them, that cannot be honoured; the message names the fields."""


@dataclasses.dataclass(frozen=True)
class Privilege:
    perception: str              # oracle | pixels
    on_defer: str                # oracle | hold
    transcript_error_rate: float
    captioner: str               # event_log | vlm
    perception_res: int          # the pixel tracker's frame size
    perception_every: int        # it sees every k-th control step
    perception_shadows: bool     # its frames have shadows
    vlm_model: Optional[str] = None      # captioner vlm: the model and the server
    vlm_base_url: Optional[str] = None


def _choice(field: str, value: str, valid: Sequence[str]) -> None:
    if value not in valid:
        close = difflib.get_close_matches(str(value), valid, n=len(valid), cutoff=0.0)
        raise PrivilegeError(f"field {field!r}: unknown value {value!r}; valid: {', '.join(valid)}"
                             + (f" (closest: {close[0]!r})" if close else ""))


def perception_of(planner: str, perception: str = "auto") -> str:
    """``auto`` -> ``oracle`` for the oracle planner, ``pixels`` for every other."""
    return ("oracle" if planner == "oracle" else "pixels") if perception == "auto" else perception


def resolve(planner: str, policy: str, accelerator: bool, perception: str = "auto", on_defer: str = "hold",
            transcript_error_rate: float = 0.0, captioner: str = "event_log", vlm_model: Optional[str] = None,
            perception_res: int = 0, perception_every: int = 0, perception_shadows: str = "auto",
            vlm_base_url: Optional[str] = None) -> Privilege:
    """The run's privilege settings, ``auto`` and 0 values decided (``accelerator``: the physics runs
    on a GPU backend), or a :class:`PrivilegeError` naming the field(s) that cannot be honoured."""
    _choice("perception", perception, PERCEPTIONS)
    _choice("on_defer", on_defer, ON_DEFER)
    _choice("captioner", captioner, CAPTIONERS)
    _choice("perception_shadows", perception_shadows, SHADOWS)
    if on_defer == "oracle" and policy != "scripted":
        raise PrivilegeError(f"field 'on_defer' = 'oracle' with field 'policy' = {policy!r}: only the scripted "
                             f"executor has a privileged expert to run on an empty subgoal; use on_defer = 'hold'")
    perception = perception_of(planner, perception)
    if perception == "pixels" and planner == "oracle":
        raise PrivilegeError("field 'perception' = 'pixels' with field 'planner' = 'oracle': the oracle's subgoals "
                             "come from the simulator, not from the tracks; use perception = 'oracle'")
    if not 0.0 <= float(transcript_error_rate) <= 1.0:
        raise PrivilegeError(f"field 'transcript_error_rate': expected 0..1, got {transcript_error_rate}")
    if captioner == "vlm" and not vlm_model:
        raise PrivilegeError("field 'captioner' = 'vlm' needs field 'vlm_model' (and 'vlm_base_url' for a local "
                             "server): the model the demonstration's frames go to")
    if perception_res and (perception_res % 16 or not 64 <= perception_res <= 256):
        raise PrivilegeError(f"field 'perception_res': expected a multiple of 16 from 64 to 256 (or 0: auto), "
                             f"got {perception_res}")
    if perception_every < 0:
        raise PrivilegeError(f"field 'perception_every': expected >= 1 (or 0: auto), got {perception_every}")
    res = perception_res or (GPU_RES if accelerator else CPU_RES)
    every = perception_every or (GPU_EVERY if accelerator else CPU_EVERY)
    shadows = accelerator if perception_shadows == "auto" else perception_shadows == "on"
    return Privilege(perception, on_defer, float(transcript_error_rate), captioner, int(res), int(every), shadows,
                     vlm_model, vlm_base_url)
