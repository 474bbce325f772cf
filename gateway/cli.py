"""The `wmsn-gateway` command.

Each subcommand lives in its own module under `gateway.commands` and exposes
`register(subparsers)`, which adds its parser and sets `func` (a callable taking the
parsed arguments and returning an exit code).

Bad input is one sentence on stderr and exit code 2, never a traceback, and that is decided
here for every command, not in each:
- `CommandError` (gateway.commands): what a command found wrong, in its words (its `code`
  is 2, or 1 for a failure that is not the input's, such as the emulator dying);
- a number option that is not finite (`--duration nan`, `--speed inf`): argparse's `float`
  takes them, no command wants them;
- an `OSError` naming a file (a folder that does not exist, a read-only disk, a directory
  where a file was asked for): the files a command opens are the ones the user named.
Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from collections.abc import Sequence

from gateway import __version__
from gateway.commands import COMMAND_MODULES, CommandError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wmsn-gateway",
        description="Gateway for wireless multimedia sensor networks (XBee + PIXY camera nodes).",
    )
    parser.add_argument("--version", action="version", version=f"wmsn-gateway {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        module = importlib.import_module(f"gateway.commands.{name}")
        module.register(sub)
    return parser


def _non_finite_option(args: argparse.Namespace) -> str | None:
    """The first option whose value is a float that is NaN or infinite, as a sentence."""
    for name, value in vars(args).items():
        values = value if isinstance(value, list) else [value]
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                return f"--{name.replace('_', '-')} must be a finite number, got {v}"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    command = f"wmsn-gateway {args.command}"
    bad = _non_finite_option(args)
    if bad is not None:
        print(f"{command}: {bad}", file=sys.stderr)
        return 2
    try:
        code: int = args.func(args)
    except CommandError as exc:
        print(f"{command}: {exc}", file=sys.stderr)
        return exc.code
    except OSError as exc:
        if exc.filename is None:
            raise
        print(f"{command}: cannot use {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":
    raise SystemExit(main())
