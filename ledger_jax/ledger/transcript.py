"""# host: the action transcript of a demonstration.

The paper's transcript is written by a video VLM from annotated demonstration frames.
Here the default captioner writes it from the simulator's event log of the
demonstration, in the appendix's style: an ordered account of grasps, placements,
presses and swaps naming objects by description and letter, then a paragraph
``Press timing, answered separately: ...``. The event log is ground truth; real
transcripts are not. ``error_rate`` r makes it as wrong as a captioner is, with three
kinds of error (:data:`ERROR_KINDS`), each at rate r, drawn from independent streams of
one seed (seed it per episode with :func:`episode_seed`):

- ``swapped_order``: an event and the next exchange places in the account (their ticks
  stay in order), each event with probability r (a swapped pair is not drawn again);
- ``wrong_letter``: an event's object (and the object it went onto) becomes another one,
  a look-alike (same description) when there is one, else any other, each field with
  probability r (real transcripts are wrong about identical objects);
- ``missed_press``: a press is left out, each with probability r.

A real video VLM plugs in through :class:`VideoVLMCaptioner` (frames + prompt -> text);
:class:`OpenAICompatibleVLM` is that callable for an OpenAI-compatible server.

Event log entries (dicts, ordered by tick): ``{"t": tick, "kind": kind, "obj": letter,
"onto": letter or None}`` with kind one of :data:`EVENT_KINDS` (``envs.tasks.demo.
demo_events`` makes them, with slots in place of letters). Ticks are 1-based like the
ledger's.

Adapters: anything implementing :class:`Captioner` (``caption(demo) -> str``) can
replace the default, e.g. a video VLM fed ``demo.frames`` (see :class:`VideoVLMCaptioner`).
"""
from __future__ import annotations

import dataclasses
import difflib
import zlib
from typing import Callable, Dict, List, Mapping, Optional, Protocol, Sequence, Tuple, runtime_checkable

import numpy as np

EVENT_KINDS = ("grasp", "place", "release", "drop", "press", "swap", "lift", "lower", "highlight")
PRESS_HEADER = "Press timing, answered separately:"
ERROR_KINDS = ("swapped_order", "wrong_letter", "missed_press")


def episode_seed(task: str, split: str, seed: int, index: int) -> int:
    """The transcript-error seed of one episode (stable across processes and batch layouts)."""
    return zlib.crc32(f"transcript/{task}/{split}/{int(seed)}/{int(index)}".encode())


@dataclasses.dataclass
class Demonstration:
    """What a captioner may look at: frames (uint8 [T, H, W, 3], optional), the event log,
    and the tracked objects {letter: description} (letters as annotated on the frames)."""
    objects: Mapping[str, str]
    events: Sequence[Mapping] = ()
    frames: Optional[np.ndarray] = None
    fps: float = 20.0


@runtime_checkable
class Captioner(Protocol):
    """Turns a demonstration into the transcript string stored in the ledger."""

    def caption(self, demo: Demonstration) -> str: ...


def _short(desc: str) -> str:
    """'red cube (small red cube)' -> 'red cube'."""
    return desc.split("(")[0].strip()


def validate_events(events: Sequence[Mapping], objects: Mapping[str, str]) -> List[dict]:
    """Check and normalise an event log; errors name the bad entry and field."""
    out, last_t = [], -np.inf
    for k, e in enumerate(events):
        for f in ("t", "kind", "obj"):
            if f not in e:
                raise ValueError(f"events[{k}]: missing field {f!r}")
        if e["kind"] not in EVENT_KINDS:
            close = difflib.get_close_matches(str(e["kind"]), EVENT_KINDS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"events[{k}].kind: unknown {e['kind']!r}{hint} (valid: {', '.join(EVENT_KINDS)})")
        for f in ("obj", "onto"):
            v = e.get(f)
            if v is not None and v not in objects:
                raise ValueError(f"events[{k}].{f}: {v!r} is not a tracked object ({', '.join(objects)})")
        if e["t"] < last_t:
            raise ValueError(f"events[{k}].t: ticks must not decrease ({e['t']} after {last_t})")
        last_t = e["t"]
        out.append({"t": int(e["t"]), "kind": e["kind"], "obj": e["obj"], "onto": e.get("onto")})
    return out


def inject_errors(events: Sequence[Mapping], objects: Mapping[str, str], rate: float, seed: int = 0,
                  kinds: Sequence[str] = ERROR_KINDS, log: Optional[List[Dict]] = None) -> List[dict]:
    """The event log with captioner errors of ``kinds`` (module docstring), each at ``rate``.

    Deterministic for a seed; each kind draws from its own stream, so turning one kind off does
    not change the others. ``log`` (a list) receives one ``{"kind", "index", ...}`` per error made
    (``index``: position in the log as that kind saw it)."""
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"error_rate: expected 0..1, got {rate}")
    for k in kinds:
        if k not in ERROR_KINDS:
            close = difflib.get_close_matches(str(k), ERROR_KINDS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"kinds: unknown error kind {k!r}{hint} (valid: {', '.join(ERROR_KINDS)})")
    log = [] if log is None else log
    rng_press, rng_letter, rng_order = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
    out = [dict(e) for e in events]
    if "missed_press" in kinds:
        kept = []
        for i, e in enumerate(out):
            if e["kind"] == "press" and rng_press.uniform() < rate:
                log.append({"kind": "missed_press", "index": i, "t": e["t"]})
            else:
                kept.append(e)
        out = kept
    if "wrong_letter" in kinds:
        letters = list(objects)
        for i, e in enumerate(out):
            for f in ("obj", "onto"):
                v = e.get(f)
                if v is None or rng_letter.uniform() >= rate:
                    continue
                twins = [l for l in letters if l != v and _short(objects[l]) == _short(objects[v])]
                pool = twins or [l for l in letters if l != v]
                if pool:
                    e[f] = pool[int(rng_letter.integers(len(pool)))]
                    log.append({"kind": "wrong_letter", "index": i, "field": f, "was": v, "now": e[f]})
    if "swapped_order" in kinds:
        i = 0
        while i < len(out) - 1:
            if rng_order.uniform() < rate:
                a, b = out[i], out[i + 1]
                out[i], out[i + 1] = {**b, "t": a["t"]}, {**a, "t": b["t"]}
                log.append({"kind": "swapped_order", "index": i})
                i += 2
            else:
                i += 1
    return out


def letters_by_position(events: Sequence[Mapping], obj_xy, track_xy, track_valid, letters: Sequence[str],
                        near_px: float) -> List[dict]:
    """# host: an event log in object slots -> in letters, the way a captioner reading letters drawn
    at the tracks' positions on the frames would name them: each event's ``obj`` / ``onto`` becomes
    the letter of the valid track nearest to that object's image position at the event's tick, if
    one lies within ``near_px`` (else an event loses its object and is dropped, ``onto`` becomes None).
    No track-to-slot identity is used, so a tracker's identity errors reach the transcript.

    events: ``{"t": tick (1-based), "kind", "obj": slot, "onto": slot or None}``; obj_xy float[T, nobj, 2]
    (frame t - 1 for tick t); track_xy float[T, N, 2]; track_valid bool[T, N]; letters: one per track."""
    obj_xy, track_xy, track_valid = np.asarray(obj_xy), np.asarray(track_xy), np.asarray(track_valid, bool)
    T = len(track_xy)

    def letter(t, slot):
        if slot is None:
            return None
        f = int(np.clip(int(t) - 1, 0, T - 1))
        d = np.linalg.norm(track_xy[f, :len(letters)] - obj_xy[f, int(slot)], axis=-1)
        d = np.where(track_valid[f, :len(letters)], d, np.inf)
        k = int(np.argmin(d)) if len(d) else -1
        return letters[k] if k >= 0 and d[k] < near_px else None
    out = []
    for e in events:
        obj = letter(e["t"], e.get("obj"))
        if obj is None:
            continue
        out.append({**e, "obj": obj, "onto": letter(e["t"], e.get("onto"))})
    return out


def _name(objects, letter):
    return f"the {_short(objects[letter])} ({letter})"


def _clauses(events, objects) -> List[str]:
    """One clause per action; a grasp and the place/release of the same object join."""
    out, k = [], 0
    while k < len(events):
        e = events[k]
        o = _name(objects, e["obj"])
        onto = _name(objects, e["onto"]) if e.get("onto") else None
        kind = e["kind"]
        nxt = events[k + 1] if k + 1 < len(events) else None
        if kind == "grasp":
            c = f"the robot arm picks up {o}"
            if nxt is not None and nxt["obj"] == e["obj"] and nxt["kind"] in ("place", "release", "drop"):
                c += " and " + _put("it", nxt, objects)
                k += 1
        elif kind in ("place", "release", "drop"):
            c = "the robot arm " + _put(o, e, objects)
        elif kind == "press":
            c = f"the robot arm presses {o}"
        elif kind == "swap":
            c = f"{o} and {onto} exchange places" if onto else f"{o} moves to a new place"
        elif kind == "lift":
            c = f"{o} is lifted"
        elif kind == "lower":
            c = f"{o} is lowered" + (f" over {onto}" if onto else "")
        else:
            c = f"{o} is highlighted"
        out.append(c)
        k += 1
    return out


def _put(o, e, objects) -> str:
    if e["kind"] == "drop":
        return f"drops {o}"
    if e["kind"] == "place" and e.get("onto"):
        return f"places {o} on top of {_name(objects, e['onto'])}"
    return f"puts {o} down" + (f" next to {_name(objects, e['onto'])}" if e.get("onto") else "")


def narrate(events: Sequence[Mapping], objects: Mapping[str, str]) -> str:
    """Ordered account + press-timing paragraph (see the module docstring)."""
    clauses = _clauses(list(events), objects)
    if not clauses:
        body = "The demonstration shows no robot actions."
    else:
        sents = []
        for k, c in enumerate(clauses):
            lead = "" if k == 0 else ("Finally, " if k == len(clauses) - 1 and len(clauses) > 2 else "Then ")
            sents.append(lead + (c[0].upper() + c[1:] if k == 0 else c) + ".")
        body = " ".join(sents)
    return body + "\n\n" + PRESS_HEADER + " " + press_paragraph(events, objects)


def press_paragraph(events: Sequence[Mapping], objects: Mapping[str, str]) -> str:
    presses = [k for k, e in enumerate(events) if e["kind"] == "press"]
    if not presses:
        return ("There is no pressing action observed in the video. No object is pressed, and there is no "
                "placement immediately before or after a press.")
    out = []
    for n, k in enumerate(presses):
        e = events[k]
        before = next((events[j] for j in range(k - 1, -1, -1) if events[j]["kind"] == "place"), None)
        after = next((events[j] for j in range(k + 1, len(events)) if events[j]["kind"] == "place"), None)
        s = f"Press {n + 1}: The {_name(objects, e['obj'])[4:]} is pressed at tick {e['t']}."
        s += (f" Immediately before it, {_name(objects, before['obj'])} was placed on "
              f"{_name(objects, before['onto']) if before.get('onto') else 'the table'} (tick {before['t']})."
              if before else " No placement precedes it.")
        s += (f" Immediately after it, {_name(objects, after['obj'])} is placed on "
              f"{_name(objects, after['onto']) if after.get('onto') else 'the table'} (tick {after['t']})."
              if after else " No placement follows it.")
        out.append(s)
    return " ".join(out)


@dataclasses.dataclass
class EventLogCaptioner:
    """Default captioner: narrates the simulator's event log (frames unused).

    error_rate: the rate of each kind of captioner error (:func:`inject_errors`); seed: one per
    episode (:func:`episode_seed`). ``errors`` holds what the last caption got wrong."""
    error_rate: float = 0.0
    seed: int = 0
    errors: List[Dict] = dataclasses.field(default_factory=list, compare=False, repr=False)

    def __post_init__(self):
        if not 0.0 <= float(self.error_rate) <= 1.0:
            raise ValueError(f"transcript_error_rate: expected 0..1, got {self.error_rate}")

    def caption(self, demo: Demonstration) -> str:
        events = validate_events(demo.events, demo.objects)
        self.errors = []
        if self.error_rate > 0:
            events = inject_errors(events, demo.objects, self.error_rate, self.seed, log=self.errors)
        return narrate(events, demo.objects)


@dataclasses.dataclass
class VideoVLMCaptioner:
    """Adapter for a video VLM (e.g. Qwen3-VL): ``generate(frames, prompt) -> text``.

    ``generate(frames uint8[F, H, W, 3], prompt: str) -> str`` is any callable (a local model, an
    HTTP client: :class:`OpenAICompatibleVLM`). ``frames`` are the demonstration's front frames,
    annotated with the tracks' letters (``envs.render.video.annotate``) by the caller, subsampled
    here to ``max_frames`` evenly spaced ones; two questions are asked (the account, then press
    timing) and joined in the ledger's form."""
    generate: Callable[[np.ndarray, str], str]
    max_frames: int = 32

    ACCOUNT = ("The frames show a robot demonstration; tracked objects are marked with letters: {objs}. "
               "Describe in order what the robot arm grasps, where it places each object, what it presses.")
    PRESS = ("Which object is pressed, when, and which placement happens immediately before and after "
             "each press? Tracked objects: {objs}.")

    def caption(self, demo: Demonstration) -> str:
        if demo.frames is None or len(demo.frames) == 0:
            raise ValueError("demo.frames: a video captioner needs the demonstration frames")
        idx = np.linspace(0, len(demo.frames) - 1, min(self.max_frames, len(demo.frames))).round().astype(int)
        frames = np.asarray(demo.frames)[idx]
        objs = ", ".join(f"{l} = {_short(d)}" for l, d in demo.objects.items())
        account = self.generate(frames, self.ACCOUNT.format(objs=objs)).strip()
        press = self.generate(frames, self.PRESS.format(objs=objs)).strip()
        return f"{account}\n\n{PRESS_HEADER} {press}"


@dataclasses.dataclass
class OpenAICompatibleVLM:
    """# host: ``generate`` for :class:`VideoVLMCaptioner` through an OpenAI-compatible chat-completions
    server (vLLM, SGLang, Ollama, a hosted API): one request per question, the frames as PNG data URLs
    in one user message after the question.

        vlm = OpenAICompatibleVLM(model="Qwen/Qwen3-VL-30B-A3B-Instruct", base_url="http://localhost:8000/v1")
        captioner = VideoVLMCaptioner(vlm, max_frames=32)

    The key comes from ``api_key_env`` (any value for a local server)."""
    model: str
    base_url: Optional[str] = None
    api_key_env: str = "OPENAI_API_KEY"
    max_tokens: int = 1024
    timeout_s: float = 300.0
    temperature: Optional[float] = 0.0

    def __call__(self, frames: np.ndarray, prompt: str) -> str:
        import base64
        import os

        import openai

        from ledger_jax.planner.llm import encode_png
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"frames: expected uint8[F, H, W, 3], got {frames.dtype}{list(frames.shape)}")
        content = [{"type": "text", "text": prompt}] + [
            {"type": "image_url", "image_url": {"url": "data:image/png;base64," + base64.b64encode(encode_png(f)).decode()}}
            for f in frames]
        client = openai.OpenAI(api_key=os.environ.get(self.api_key_env) or "none", base_url=self.base_url,
                               timeout=self.timeout_s)
        extra = {} if self.temperature is None else {"temperature": self.temperature}
        resp = client.chat.completions.create(model=self.model, messages=[{"role": "user", "content": content}],
                                              max_tokens=self.max_tokens, **extra)
        return resp.choices[0].message.content or ""


def transcribe(demo: Optional[Demonstration], captioner: Optional[Captioner] = None) -> Optional[str]:
    """The ledger's ``demonstration`` field: None when the episode has no demonstration."""
    if demo is None:
        return None
    return (captioner or EventLogCaptioner()).caption(demo)
