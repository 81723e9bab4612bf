"""``python -m rosejax.config [--check] [PATH]``: write default.yaml from the schema (or check it)."""

from __future__ import annotations

import argparse
import sys

from rosejax.config.generate import defaults_path, render_defaults, write_defaults


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rosejax.config", description=__doc__)
    ap.add_argument("path", nargs="?", default=None, help="where to write (default: the package's default.yaml)")
    ap.add_argument("--check", action="store_true", help="only compare: exit 1 if the file differs")
    args = ap.parse_args(argv)
    path = args.path or defaults_path()
    if args.check:
        try:
            same = open(path).read() == render_defaults()
        except OSError as err:
            print(f"error: {path}: {err.strerror}", file=sys.stderr)
            return 2
        if not same:
            print(f"{path} differs from rosejax/config/schema.py: run python -m rosejax.config", file=sys.stderr)
        return 0 if same else 1
    print(write_defaults(path))
    return 0


if __name__ == "__main__":
    sys.exit(main())
