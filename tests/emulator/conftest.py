"""Fixtures of tests/emulator (defined in emu_live.py)."""

from emu_live import fast_capture, live

__all__ = ["fast_capture", "live"]
