"""Fixtures for the firmware tests: the AVR build, the host build of the logic, the harness.

Each is built once per session with the firmware's own Makefile (firmware/arduino/Makefile),
so the tests check exactly what `make -C firmware/arduino` produces.
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware" / "arduino"


def _make(target: str | None) -> subprocess.CompletedProcess[str]:
    cmd = ["make", "-s", "-C", str(FIRMWARE)] + ([target] if target else [])
    result = subprocess.run(cmd, capture_output=True, text=True)
    assert result.returncode == 0, f"{' '.join(cmd)} failed:\n{result.stdout}\n{result.stderr}"
    return result


def _need(tool: str) -> None:
    if shutil.which(tool) is None:
        pytest.skip(f"{tool} is not installed (Debian packages: see firmware/arduino/README.md)")


@pytest.fixture(scope="session")
def avr_build() -> subprocess.CompletedProcess[str]:
    _need("avr-gcc")
    return _make(None)


@pytest.fixture(scope="session")
def firmware_elf(avr_build: subprocess.CompletedProcess[str]) -> Path:
    return FIRMWARE / "build-uno" / "wmsn_node.elf"


@pytest.fixture(scope="session")
def harness(firmware_elf: Path) -> Path:
    _need("pkg-config")
    _make("harness")
    return FIRMWARE / "build-sim" / "harness"


class HostDriver:
    """The host build of the firmware logic (firmware/arduino/host/driver.cpp) over a pipe."""

    def __init__(self, exe: Path) -> None:
        self._proc = subprocess.Popen(
            [str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1
        )

    def ask(self, line: str) -> list[str]:
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._proc.stdin.write(line + "\n")
        self._proc.stdin.flush()
        out = []
        while (reply := self._proc.stdout.readline().strip()) != "end":
            assert reply, "host driver exited"
            out.append(reply)
        return out

    def one(self, line: str) -> str:
        (reply,) = self.ask(line)
        return reply

    def close(self) -> None:
        assert self._proc.stdin is not None
        self._proc.stdin.close()
        self._proc.wait(timeout=5)


@pytest.fixture(scope="session")
def host() -> Iterator[HostDriver]:
    _need("g++")
    _make("host")
    driver = HostDriver(FIRMWARE / "host" / "build" / "driver")
    yield driver
    driver.close()
