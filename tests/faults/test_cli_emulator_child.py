"""`run --serial emulator` when its emulator child dies: the gateway stops with one sentence
(exit 1) and never writes into the terminal that gets the emulator's recycled /dev/pts/N.

The test kills the real emulator process with SIGKILL and then takes pseudo-terminals (the
kernel hands out the lowest free number) until it holds the emulator's old number, as an
unrelated terminal would, and reads what arrives on it.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
from live_gateway import free_port, wait_for

DEADLINE_S = 60.0  # an upper bound for the gateway to stop, not a timing being measured


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError), open(f"/proc/{entry}/stat") as f:
                # the command name may hold spaces: the ppid is the 2nd field after ')'
                if int(f.read().rpartition(")")[2].split()[1]) == pid:
                    out.append(int(entry))
    return out


def _health(port: int) -> Any:
    try:
        r = httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=2.0)
    except httpx.TransportError:
        return None
    return r.json() if r.status_code == 200 else None


def test_a_dead_emulator_stops_the_gateway_and_its_recycled_pty_is_never_opened(
    tmp_path: Path,
) -> None:
    port = free_port()
    cmd = [sys.executable, "-m", "gateway", "run", "--serial", "emulator", "--port", str(port)]
    cmd += ["--db", str(tmp_path / "gw.sqlite3")]
    env = {**os.environ, "WMSN_SERIAL__RECONNECT_S": "0.2"}  # reopen tries come fast
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    held: list[tuple[int, int]] = []  # (master, slave) of every pty the test took
    recycled: int | None = None
    try:
        health = wait_for(
            lambda: (h := _health(port)) is not None and h["serial"]["connected"] and h,
            "the gateway on the emulator",
        )
        pty_path = str(health["serial"]["port"])
        assert pty_path.startswith("/dev/pts/"), pty_path
        (child,) = _children(proc.pid)
        os.kill(child, signal.SIGKILL)

        deadline = time.monotonic() + DEADLINE_S
        while proc.poll() is None and time.monotonic() < deadline:
            if recycled is None:
                with contextlib.suppress(OSError):
                    master, slave = os.openpty()
                    if os.ttyname(slave) == pty_path:
                        os.set_blocking(master, False)
                        recycled = master
                    held.append((master, slave))
                    if os.ttyname(slave) > pty_path and len(held) > 1:
                        os.close(master)  # not the one: give the number back for later
                        os.close(slave)
                        held.pop()
            time.sleep(0.1)
        written = b""
        if recycled is not None:
            with contextlib.suppress(BlockingIOError):
                written = os.read(recycled, 65536)
        assert proc.poll() is not None, (
            f"the gateway still runs {DEADLINE_S:.0f} s after its emulator died"
            + (f"; it wrote {len(written)} bytes into {pty_path}" if written else "")
        )
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        for master, slave in held:
            with contextlib.suppress(OSError):
                os.close(master)
            with contextlib.suppress(OSError):
                os.close(slave)
    lines = [x for x in err.splitlines() if " ERROR " not in x and " WARNING " not in x]
    last = [x for x in lines if x.startswith("wmsn-gateway run:")]
    assert proc.returncode == 1, err[-2000:]
    assert "Traceback" not in err, err[-2000:]
    assert (
        len(last) == 1 and "the emulator (pid" in last[0] and "was killed by SIGKILL" in last[0]
    ), err[-2000:]
    assert written == b"", f"the gateway wrote {written!r} into the recycled {pty_path}"
