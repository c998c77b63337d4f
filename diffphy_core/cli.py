"""`diffphy` command line: one sub-command per module in COMMANDS.

Each command module defines `register(subparsers)` which adds its parser and sets
`func=run(args) -> int`. User errors (DiffPhyError) print one line, no traceback, exit code 2.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .errors import DiffPhyError

#: command modules (diffphy_core.commands.<name>)
COMMANDS = [
    "demo", "reconstruct", "batch", "evaluate", "export", "importer", "bench",
]


def register_plugins(group: str, sub: argparse._SubParsersAction) -> None:
    """Sub-commands other installed packages add (entry points of `group`, each a register(sub)):
    the studio adds `diffphy studio` and `diffphy bench studio` this way, so the core never
    imports the app. One that fails to import (its package half installed) is left out."""
    from importlib.metadata import entry_points

    for ep in entry_points(group=group):
        try:
            register = ep.load()
        except ImportError:
            continue
        register(sub)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="diffphy", description="DiffPhy Studio: physically plausible motion from video.")
    sub = p.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"diffphy_core.commands.{name}").register(sub)
    register_plugins("diffphy.commands", sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import scipy.linalg  # noqa: F401  (loads SciPy's OpenBLAS, so that limit() reaches it too)

    from .blas_threads import limit
    from .jax_setup import configure

    # one BLAS thread: on a loaded 2-core machine OpenBLAS's default (a thread per core, spin-waiting
    # for cores other processes hold) made a demo clip take 84-113 s instead of 9-19 s (README,
    # "Many clips"); the arrays the CLI's numpy code multiplies are small
    limit(1)
    configure()
    try:
        return int(args.func(args) or 0)
    except DiffPhyError as e:
        print(f"diffphy {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"diffphy {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
