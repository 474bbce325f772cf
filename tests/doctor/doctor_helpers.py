"""The emulator behind a real pty, set up as a commissioning fault, and `doctor` run on it.

`radio(*options)` starts `wmsn-gateway emulate` (a child process with its own pty) with extra
options (--baud, --api-mode, --set xbee.ap=0 ...); `doctor(path, *options)` runs the real
command and returns its exit code and output. Waits are bounds, never timed assertions.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import tempfile
from collections.abc import Iterator

LISTEN = ["--listen", "6"]


@contextlib.contextmanager
def radio(*options: str) -> Iterator[str]:
    cmd = [sys.executable, "-m", "gateway", "emulate", "--scenario", "paper-room1"]
    cmd += ["--seed", "3", "--duration", "240", "--exit-with-parent", *options]
    with tempfile.TemporaryFile(mode="w+") as log:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True)
        try:
            assert proc.stdout is not None
            path = proc.stdout.readline().strip()
            if not path.startswith("/dev/"):
                proc.wait(timeout=10)
                log.seek(0)
                raise AssertionError(f"the emulator did not start: {log.read()}")
            yield path
        finally:
            proc.terminate()
            proc.wait(timeout=10)


def doctor(port: str, *options: str, stdin: int | None = subprocess.DEVNULL) -> tuple[int, str]:
    cmd = [sys.executable, "-m", "gateway", "doctor", "--serial", port, *LISTEN, *options]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=180, stdin=stdin)
    assert "Traceback" not in done.stderr, done.stderr
    return done.returncode, done.stdout + done.stderr


def problems(output: str) -> list[str]:
    """The problem sentences of a doctor report (the lines after "problems:")."""
    lines = output.splitlines()
    if "problems:" not in lines:
        return []
    return [ln.strip()[2:] for ln in lines[lines.index("problems:") + 1 :] if ln.startswith("  - ")]
