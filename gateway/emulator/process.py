"""The emulator as a child process behind a real pseudo-terminal, for the gateway's commands.

`EmulatorProcess` starts `wmsn-gateway emulate` (gateway/commands/emulate.py) and waits for
the path of its pty, which is then opened like a USB XBee coordinator's /dev/ttyUSB0. The
child runs in its own session (a Ctrl-C or systemd's SIGTERM to the gateway's group must not
stop the emulated coordinator before the gateway has shut down in order) and with
`--exit-with-parent` (it does not outlive a killed gateway). `start_emulator(settings)` is
what `run --serial emulator` uses.

What it guarantees: `path` is the pty once the constructor returns, or
`EmulatorStartError` says in one sentence why the emulator did not start. It does not watch
the child afterwards.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Protocol

__all__ = ["EmulatorProcess", "EmulatorStartError", "start_emulator"]


class EmulatorStartError(RuntimeError):
    """The emulator process exited before it printed its pty's path."""


class EmulatorProcess:
    """`wmsn-gateway emulate` in a child process; `path` is its pty (like /dev/ttyUSB0)."""

    def __init__(
        self,
        scenario: str,
        seed: int,
        api_mode: int,
        baud: int,
        sync: str,
        truth: Path | None = None,
        calibration_obs: Path | None = None,
    ) -> None:
        cmd = [sys.executable, "-m", "gateway", "emulate", "--scenario", scenario]
        cmd += ["--seed", str(seed), "--api-mode", str(api_mode), "--baud", str(baud)]
        cmd += ["--sync", sync, "--exit-with-parent"]
        if truth is not None:
            cmd += ["--truth", str(truth)]
        if calibration_obs is not None:
            cmd += ["--calibration-obs", str(calibration_obs)]
        # stderr goes to a file: a pipe nobody reads would stall the emulator when full.
        self.log = tempfile.TemporaryFile(mode="w+", prefix="wmsn-emulator-")  # noqa: SIM115
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=self.log, text=True, start_new_session=True
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().strip()
        # The emulator's simulated clock starts right after it prints the path, and
        # CLOCK_MONOTONIC is shared by every process: this maps simulated to our time.
        self.started_monotonic = time.monotonic()
        if not line.startswith("/dev/"):
            self.proc.wait(timeout=5)
            self.log.seek(0)
            err = self.log.read()
            raise EmulatorStartError(f"the emulator did not start: {(err or line).strip()}")
        self.path = line

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


class _SerialOptions(Protocol):
    @property
    def api_mode(self) -> int: ...
    @property
    def baud(self) -> int: ...


class _SyncOptions(Protocol):
    @property
    def mode(self) -> str: ...


class EmulatorOptions(Protocol):
    """What `start_emulator` reads of the gateway's Settings (gateway/config.py)."""

    @property
    def scenario(self) -> str: ...
    @property
    def serial(self) -> _SerialOptions: ...
    @property
    def sync(self) -> _SyncOptions: ...


def start_emulator(settings: EmulatorOptions) -> EmulatorProcess:
    """For `run --serial emulator`: the configured scenario (seed 0) on a pty."""
    return EmulatorProcess(
        settings.scenario, 0, settings.serial.api_mode, settings.serial.baud, settings.sync.mode
    )
