"""`run` with no port is an error that lists the ports; a coordinator that never answers is
named in the log and in /api/v1/health (`coordinator.status` "not answering")."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import tty
from pathlib import Path

import httpx
from live_gateway import free_port, wait_for


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("WMSN_")}


def test_run_without_a_port_is_an_error_that_lists_the_ports(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "gateway", "run", "--db", str(tmp_path / "d.db")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=_env())
    assert done.returncode == 2
    assert done.stderr.startswith(
        "wmsn-gateway run: no serial port given: pass --serial PORT or set serial.port in the "
        "config (ports present: "
    ), done.stderr
    assert "--serial emulator runs the built-in emulator" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_a_coordinator_that_never_answers_is_named_in_the_log_and_in_health(
    tmp_path: Path,
) -> None:
    master, slave = os.openpty()  # a port with nothing behind it: nothing ever comes back
    tty.setraw(slave)
    path = os.ttyname(slave)
    port = free_port()
    cmd = [sys.executable, "-m", "gateway", "run", "--serial", path, "--port", str(port)]
    cmd += ["--db", str(tmp_path / "gw.sqlite3")]
    with tempfile.TemporaryFile(mode="w+") as err:
        gw = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, text=True, env=_env())
        try:

            def coordinator() -> object:
                try:
                    h = httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=1).json()
                except httpx.TransportError:
                    return None
                c = h["coordinator"]
                return c if c["status"] == "not answering" else None

            state = wait_for(coordinator, "health to say the coordinator is not answering")
        finally:
            gw.send_signal(signal.SIGTERM)
            gw.wait(timeout=20)
            os.close(slave)
            os.close(master)
        err.seek(0)
        log = err.read()
    sentence = f"the coordinator on {path} has not answered in "
    assert state["answered"] is False
    assert state["warnings"][0].startswith(sentence)
    assert "(nothing arrived at all): run `wmsn-gateway doctor --serial" in log
    warning = [ln for ln in log.splitlines() if sentence in ln]
    assert len(warning) == 1 and " WARNING " in warning[0], log
    assert gw.returncode == 0, log


def test_the_bench_log_says_joins_first_reports_and_every_frame_in_lines_of_text(
    tmp_path: Path,
) -> None:
    port = free_port()
    cmd = [sys.executable, "-m", "gateway", "run", "--serial", "emulator", "--port", str(port)]
    cmd += ["--db", str(tmp_path / "gw.sqlite3"), "--log-level", "DEBUG"]
    with tempfile.TemporaryFile(mode="w+") as err:
        gw = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, text=True, env=_env())
        try:

            def reporting() -> bool:
                try:
                    nodes = httpx.get(f"http://127.0.0.1:{port}/api/v1/nodes", timeout=1).json()
                except httpx.TransportError:
                    return False
                return len(nodes) == 4 and all(n["reports"] > 0 for n in nodes)

            wait_for(reporting, "four nodes with reports")
        finally:
            gw.send_signal(signal.SIGTERM)
            gw.wait(timeout=20)
        err.seek(0)
        log = err.read().splitlines()
    info = [ln.split(" INFO ", 1)[1] for ln in log if " INFO wmsn.network: " in ln]
    assert any(ln.startswith("wmsn.network: coordinator 0013A20040B0C0DE answers: ") for ln in info)
    for node in (1, 2, 3, 4):
        assert any(ln.startswith(f"wmsn.network: node {node} joined: ") for ln in info), info
        assert any(f"node {node}" in ln and "first DetectionReport" in ln for ln in info) or any(
            ln.startswith(f"wmsn.network: node {node} joined: ")
            and ln.endswith("first message DetectionReport")
            for ln in info
        ), info
    assert not any("{" in ln for ln in info), info  # text, not a dict's repr
    debug = [ln for ln in log if " DEBUG wmsn.network: " in ln]
    assert any("rx 0x90 ReceivePacket from " in ln and "DetectionReport)" in ln for ln in debug)
    assert any("rx 0x88 AtCommandResponse AT" in ln for ln in debug)
    assert any("tx 0x10 TransmitRequest (beacon) to " in ln for ln in debug)
