"""The AVR build: `make -C firmware/arduino` with arduino-mk, inside the UNO's budgets."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.firmware

FLASH_BYTES = 32_256  # 32 KB less the 0.5 KB boot loader
RAM_BYTES = 2_048


def _sizes(elf: Path) -> tuple[int, int]:
    out = subprocess.run(
        ["avr-size", "-C", "--mcu=atmega328p", str(elf)], capture_output=True, text=True, check=True
    ).stdout
    print(out)
    program = re.search(r"Program:\s+(\d+) bytes", out)
    data = re.search(r"Data:\s+(\d+) bytes", out)
    assert program and data, out
    return int(program.group(1)), int(data.group(1))


def test_builds_an_elf_and_a_hex(
    avr_build: subprocess.CompletedProcess[str], firmware_elf: Path
) -> None:
    assert firmware_elf.stat().st_size > 0
    hex_file = firmware_elf.with_suffix(".hex")
    lines = hex_file.read_text().splitlines()
    assert lines[-1] == ":00000001FF"  # Intel HEX end-of-file record


def test_flash_is_at_most_half_of_the_uno(firmware_elf: Path) -> None:
    program, _ = _sizes(firmware_elf)
    assert program <= FLASH_BYTES // 2, f"flash {program} B > 50 % of {FLASH_BYTES} B"


def test_static_ram_is_at_most_sixty_percent(firmware_elf: Path) -> None:
    _, data = _sizes(firmware_elf)
    assert data <= RAM_BYTES * 60 // 100, f"static RAM {data} B > 60 % of {RAM_BYTES} B"


def test_firmware_never_uses_serial_print(firmware_elf: Path) -> None:
    # The UART carries the XBee API stream: any Print::print/println would corrupt it.
    syms = subprocess.run(
        ["avr-nm", "-C", str(firmware_elf)], capture_output=True, text=True, check=True
    ).stdout
    assert "Print::print" not in syms and "Print::println" not in syms
