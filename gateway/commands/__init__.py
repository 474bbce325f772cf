"""Subcommands of `wmsn-gateway`, one module each (see gateway/cli.py)."""

from __future__ import annotations

# Modules listed here are imported by gateway.cli; each defines register(subparsers).
COMMAND_MODULES: tuple[str, ...] = ("demo", "run", "calibrate", "replay", "emulate", "record")
COMMAND_MODULES += ("report",)
COMMAND_MODULES += ("doctor",)


class CommandError(Exception):
    """A problem the user can fix; printed as one sentence, exit code 2."""
