"""`wmsn-gateway doctor` on a real pty names each commissioning fault in one sentence with its
fix, and says "ok" for a good setup (the emulator plays each fault as a real radio would: a
wrong baud garbles the bytes, AP=0 sends no frames, router firmware forms no network)."""

from __future__ import annotations

import pytest
from doctor_helpers import doctor, problems, radio


def test_a_good_setup_is_ok_and_every_node_is_listed() -> None:
    with radio() as port:
        code, out = doctor(port)
    assert code == 0, out
    assert out.splitlines()[-1] == "ok"
    assert f"radio on {port}: answers at 115200 baud, API mode AP=2" in out
    assert "VR=21A7 (ZigBee Coordinator API)" in out
    assert "nodes: 4 joined" in out
    for name in ("CAM01", "CAM02", "CAM03", "CAM04"):
        line = next(ln for ln in out.splitlines() if ln.strip().startswith(name))
        assert " dBm " in line and "DetectionReports 0" not in line, line


@pytest.mark.parametrize(
    ("options", "sentence"),
    [
        (
            ["--baud", "9600"],
            "the coordinator's UART runs at 9600 baud (BD=3) but the gateway opens the port at "
            "115200: set ATBD7 then ATWR (XCTU: BD Interface Data Rate = 115200), or "
            "`wmsn-gateway doctor --fix`, or run the gateway with --baud 9600",
        ),
        (
            ["--set", "xbee.ap=0"],
            "the coordinator is in transparent mode (AP=0) and sends no API frames: set ATAP2 "
            "then ATWR (XCTU: AP API Enable = API enabled with escaping [2]), or "
            "`wmsn-gateway doctor --fix`",
        ),
        (
            ["--api-mode", "1"],
            "the coordinator runs API mode AP=1 but the gateway is configured for AP=2: set "
            "ATAP2 then ATWR (XCTU: AP API Enable = API enabled with escaping [2]), or "
            "`wmsn-gateway doctor --fix`, or run the gateway with --api-mode 1",
        ),
        (
            ["--set", "xbee.function=router"],
            "the radio runs ZigBee Router API firmware (VR=23A7), not a coordinator, so it forms "
            "no network for the nodes: load the 'ZigBee Coordinator API' function set in XCTU",
        ),
        (
            ["--set", "late_joiners=4", "--set", "late_join_s=600"],
            "no node has joined the coordinator's network (ND found none): power the nodes and "
            "check that their radios have ID=1234",
        ),
        (
            ["--set", "xbee.silent=2"],
            "node CAM02 (0013A20040A00002) has joined but sent nothing in ",
        ),
    ],
    ids=["wrong-baud", "ap0", "ap1", "router-firmware", "no-node-joined", "node-never-reports"],
)
def test_each_fault_is_one_sentence_with_its_fix(options: list[str], sentence: str) -> None:
    with radio(*options) as port:
        code, out = doctor(port)
    assert code == 1, out
    found = problems(out)
    assert len(found) == 1, out
    assert found[0].startswith(sentence), out
    if "xbee.silent=2" in options:
        assert "serial switch on XBEE (not USB)" in found[0]
    assert "ok" not in out.splitlines()
