"""Dispatch ``python -m ledger_jax.bench <name> ...`` to ``ledger_jax.bench.<name>.main``."""
import difflib
import importlib
import sys

from ledger_jax.bench import BENCHMARKS


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m ledger_jax.bench {%s} [options]" % ",".join(BENCHMARKS))
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in BENCHMARKS:
        close = difflib.get_close_matches(name, BENCHMARKS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        print(f"error: unknown benchmark {name!r}{hint} (valid: {', '.join(BENCHMARKS)})", file=sys.stderr)
        return 2
    mod = importlib.import_module(f"ledger_jax.bench.{name}")
    return int(mod.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
