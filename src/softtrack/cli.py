"""The `softtrack` command line: one sub-command per module.

Each module named in SUBCOMMANDS has ``register(subparsers)``, which adds its parser and sets
``func`` (called with the parsed arguments, returns the exit status).  Modules import their heavy
dependencies inside ``func`` so that ``softtrack --help`` stays fast.

Exit status: 0 success, 2 bad input or usage (one line on stderr, never a traceback), 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import List, Optional

SUBCOMMANDS = (
    "softtrack.track_cli",  # softtrack track
    "softtrack.bench",  # softtrack bench
    "softtrack.sim.cli",  # softtrack simulate
    "softtrack.evaluation.cli",  # softtrack evaluate, softtrack suite
)


class UserError(Exception):
    """Bad input: reported as one line ``softtrack: error: ...`` and exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="softtrack",
        description="Track a surgeon-drawn active constraint on soft tissue in endoscope video.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name and name.startswith(exc.name):
                continue  # that part of softtrack is not installed (yet)
            raise
        module.register(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"softtrack: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("softtrack: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
