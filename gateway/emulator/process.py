"""The emulator as a child process behind a real pseudo-terminal, for the gateway's commands.

`EmulatorProcess` starts `wmsn-gateway emulate` (gateway/commands/emulate.py) and waits for
the path of its pty, which is then opened like a USB XBee coordinator's /dev/ttyUSB0. The
child runs in its own session (a Ctrl-C or systemd's SIGTERM to the gateway's group must not
stop the emulated coordinator before the gateway has shut down in order) and with
`--exit-with-parent` (it does not outlive a killed gateway). `start_emulator(settings)` is
what `run --serial emulator` uses.

What it guarantees: `path` is the pty once the constructor returns, or
`EmulatorStartError` says in one sentence why the emulator did not start. Afterwards
`problem()` watches the child: None while it runs and still holds the master side of `path`,
else one sentence saying what happened. A pty's number is recycled as soon as nobody holds it
(/dev/pts/N may then be someone's terminal), so the gateway asks before every reopen of the
port and stops, with that sentence, once the child is gone (`serve(port_check=...)` in
gateway/commands/common.py). It does not restart the child: a new emulator would be a new
network with new clocks, which a user should see as a new run, not as a reconnect.
"""

from __future__ import annotations

import contextlib
import os
import signal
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
        self._tty_index = _pts_index(line)

    def problem(self) -> str | None:
        """None while the child runs and holds the master of `path`; else why not, in one
        sentence (its exit code and last line of stderr)."""
        code = self.proc.poll()
        index = self._tty_index
        if code is None and index is not None and not _holds_pty_master(self.proc.pid, index):
            try:  # a dying process drops its files before its exit status is there
                code = self.proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                return f"the emulator (pid {self.proc.pid}) no longer holds its pty {self.path}"
        if code is None:
            return None
        how = f"was killed by {_signal_name(-code)}" if code < 0 else f"exited with code {code}"
        return f"the emulator (pid {self.proc.pid}) {how}{self._last_words()}"

    def _last_words(self) -> str:
        with contextlib.suppress(OSError, ValueError):
            self.log.seek(0)
            lines = [x.strip() for x in self.log.read().splitlines() if x.strip()]
            if lines:
                return f" ({lines[-1][:200]})"
        return ""

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def _pts_index(path: str) -> int | None:
    """N of /dev/pts/N (None for any other path)."""
    head, _, tail = path.rpartition("/")
    return int(tail) if head == "/dev/pts" and tail.isdigit() else None


def _holds_pty_master(pid: int, index: int) -> bool:
    """Whether process `pid` has the master of /dev/pts/`index` open (Linux: its fdinfo says
    `tty-index`); True where /proc cannot tell (then only the child's life is checked)."""
    fdinfo = f"/proc/{pid}/fdinfo"
    try:
        fds = os.listdir(fdinfo)
    except OSError:
        return True
    for fd in fds:
        with contextlib.suppress(OSError), open(f"{fdinfo}/{fd}") as f:
            for row in f:
                key, _, value = row.partition(":")
                if key == "tty-index" and value.strip() == str(index):
                    return True
    return False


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
