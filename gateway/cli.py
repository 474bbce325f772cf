"""The `wmsn-gateway` command.

Each subcommand lives in its own module under `gateway.commands` and exposes
`register(subparsers)`, which adds its parser and sets `func` (a callable taking the
parsed arguments and returning an exit code). Errors a user can fix are raised as
`CommandError` and printed as one sentence on stderr with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.func(args)
    except CommandError as exc:
        print(f"wmsn-gateway {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":
    raise SystemExit(main())
