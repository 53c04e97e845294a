"""Debug one planner on one saved prompt (host code).

    python -m ledger_jax.planner --planner ledger --prompt-file prompt.txt [--image frame.png]
        [--option model=... --option base_url=http://127.0.0.1:8000/v1 ...]

Prints every raw reply of the backend, then the validated plan as one JSON object ``{"steps": [...]}``
on the last line. Exit 1 with the validation error when the plan is invalid, 2 on bad arguments.
Tracked ids and the gripper state are read from the prompt itself.
"""
from __future__ import annotations

import argparse
import json
import sys

from ledger_jax.planner.backends import DEFAULT_PLANNER, PLANNERS, make_planner
from ledger_jax.planner.prompt import PromptError, parse_prompt
from ledger_jax.planner.types import STATUS_OK, Decision
from ledger_jax.planner.validate import steps_json


def _option(text: str):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--option {text!r} must be KEY=VALUE")
    k, v = text.split("=", 1)
    try:
        return k, json.loads(v)
    except json.JSONDecodeError:
        return k, v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.planner", description=__doc__.split("\n\n")[0])
    ap.add_argument("--planner", default=DEFAULT_PLANNER, help=f"one of {', '.join(PLANNERS)}")
    ap.add_argument("--prompt-file", required=True, help="a prompt as build_prompt writes it")
    ap.add_argument("--image", help="annotated frame (PNG/JPEG) for multimodal backends")
    ap.add_argument("--option", action="append", type=_option, default=[], metavar="KEY=VALUE",
                    help="backend option (JSON value or string), repeatable")
    a = ap.parse_args(argv)
    try:
        planner = make_planner(a.planner, **dict(a.option))
        planner.check()
        with open(a.prompt_file) as f:
            prompt = f.read()
        view = parse_prompt(prompt)
    except (KeyError, TypeError, OSError, PromptError, RuntimeError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    image = None
    if a.image:
        import cv2
        bgr = cv2.imread(a.image, cv2.IMREAD_COLOR)
        if bgr is None:
            print(f"error: cannot read image {a.image!r}", file=sys.stderr)
            return 2
        image = bgr[..., ::-1].copy()
    ids = [str(o["id"]) for o in view.memory["objects"] if isinstance(o, dict) and "id" in o]
    try:
        (r,) = planner.decide_batch_sync([Decision(0, prompt, ids, view.gripper, image)])
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for i, text in enumerate(r.replies, 1):
        print(f"--- reply {i} ---\n{text}")
    for e in r.errors:
        print(f"--- rejected: {e}", file=sys.stderr)
    if r.status != STATUS_OK:
        print(f"error: {r.status}: {r.errors[-1] if r.errors else ''}", file=sys.stderr)
        return 1
    print(steps_json(r.steps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
