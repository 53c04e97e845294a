"""``python -m policies.pi05 shapes --config NAME [--modulator]``: the parameter tree as JSON on one line."""
from __future__ import annotations

import argparse
import json
import sys

from policies.pi05.config import CONFIGS, get_config
from policies.pi05.params import shapes_json


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m policies.pi05")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sp = sub.add_parser("shapes", help="print {path: [shape, dtype]} via jax.eval_shape (no weights allocated)")
    sp.add_argument("--config", default="pi05", help=f"one of {', '.join(CONFIGS)}")
    sp.add_argument("--modulator", action="store_true", help="include the frame-sampling modulator subtree")
    args = ap.parse_args(argv)
    try:
        cfg = get_config(args.config)
    except KeyError as e:
        print(f"error: {e.args[0]}", file=sys.stderr)
        return 2
    print(json.dumps(shapes_json(cfg, modulator=args.modulator), separators=(",", ":")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
