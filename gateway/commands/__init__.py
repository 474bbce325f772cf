"""Subcommands of `wmsn-gateway`, one module each (see gateway/cli.py)."""

from __future__ import annotations

# Modules listed here are imported by gateway.cli; each defines register(subparsers).
COMMAND_MODULES: tuple[str, ...] = ("demo", "run", "calibrate", "replay", "emulate", "record")
COMMAND_MODULES += ("report",)
COMMAND_MODULES += ("doctor",)


class CommandError(Exception):
    """A problem the user can fix; printed as one sentence, exit code `code` (2; pass 1 for a
    failure that is not the input's, such as the emulator child dying)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code
