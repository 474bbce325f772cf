"""`doctor --fix` writes AP, BD and WR only when told to, and the radio then checks out ok;
`doctor` on a port where nothing answers says so, and the pty garbles a wrong baud as a UART."""

from __future__ import annotations

import os
import tty
from pathlib import Path

import pytest
from doctor_helpers import doctor, problems, radio

from gateway.emulator.pty import uart_resample
from gateway.io.doctor import list_serial_ports


def test_fix_turns_a_factory_radio_into_the_gateways_coordinator() -> None:
    with radio("--baud", "9600", "--set", "xbee.ap=0") as port:
        code, out = doctor(port, "--fix", "--yes")
    assert code == 0, out
    assert "answers at 9600 baud, transparent mode (AP=0)" in out
    assert "wrote ATAP2, ATBD7, ATWR, ATCN; checking again" in out
    assert "answers at 115200 baud, API mode AP=2" in out
    assert out.splitlines()[-1] == "ok"


def test_fix_in_api_mode_writes_ap_then_bd_then_wr() -> None:
    with radio("--baud", "9600", "--api-mode", "1") as port:
        code, out = doctor(port, "--fix", "--yes")
    assert code == 0, out
    assert "wrote ATAP2, ATBD7, ATWR; checking again" in out
    assert out.splitlines()[-1] == "ok"


def test_fix_without_a_terminal_or_yes_writes_nothing() -> None:
    with radio("--api-mode", "1") as port:
        code, out = doctor(port, "--fix")
        assert code == 2, out
        assert "--fix asks before it writes, and there is no terminal: add --yes" in out
        code, out = doctor(port)
    assert code == 1
    assert problems(out)[0].startswith("the coordinator runs API mode AP=1")


def test_a_port_where_nothing_answers_is_named_with_what_to_check() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    try:
        code, out = doctor(path)
    finally:
        os.close(slave)
        os.close(master)
    assert code == 1
    assert problems(out) == [
        f"no XBee answered on {path} at any rate from 9600 to 230400 baud, in API or transparent mode (nothing came back at "
        "all): check that this is the coordinator's adapter (see the ports listed above), that "
        "the radio is seated and powered, and pass its port with --serial"
    ]


def test_the_pty_reads_a_wrong_baud_as_garbage_and_the_right_one_as_sent() -> None:
    data = b"OK\r" + bytes(range(256))
    assert uart_resample(data, 9600, 9600) == data
    for tx, rx in ((9600, 115200), (115200, 9600), (57600, 38400)):
        assert b"OK\r" not in uart_resample(data, tx, rx)
    # 0x00 sent at 9600, read at 19200 (two receive bits per sent bit): the start bit and the
    # eight low data bits last 18 receive bits; the first byte reads 0x00 with its stop bit low
    # (a framing error, 0x00); the receiver starts again at once, its bits 0-6 land on sent
    # data bits 5-8 (low) and its bit 7 on the sent stop bit (high): 0x80, stop bit high.
    assert uart_resample(b"\x00", 9600, 19200) == b"\x00\x80"


def test_fix_on_a_terminal_asks_and_a_no_writes_nothing() -> None:
    master, slave = os.openpty()  # the doctor's stdin is a terminal; the answer is typed ahead
    os.write(master, b"n\n")
    try:
        with radio("--api-mode", "1") as port:
            code, out = doctor(port, "--fix", stdin=slave)
            assert "write AP=2, BD=7 (115200 baud) and WR to the coordinator? [y/N]" in out
            assert "nothing written" in out and "wrote " not in out
            assert code == 1
            code, out = doctor(port)
    finally:
        os.close(slave)
        os.close(master)
    assert problems(out)[0].startswith("the coordinator runs API mode AP=1")


def test_ports_are_listed_with_their_by_id_names(tmp_path: Path) -> None:
    ports = list_serial_ports(tmp_path)
    if not ports:
        pytest.skip("this machine has no serial port for pyserial to list")
    link = tmp_path / "usb-FTDI_FT231X_USB_UART_D30ABCDE-if00-port0"
    link.symlink_to(ports[0].device)
    again = list_serial_ports(tmp_path)
    assert again[0].by_id == str(link)
    assert again[0].describe().startswith(f"{ports[0].device}  ({link})")
