"""The dashboard of a gateway that requires a bearer token, in a real headless Chromium.

The test plays the XBee coordinator on a real pty (real API frames made with `protocol`), so
no emulator is needed: two nodes report once. The page is opened as `/?token=...`; it must
send the token on every REST call and on the WebSocket (URL-encoded: this one has `/`, `+`
and `&`), and show the nodes with no error in the console.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx
import pytest
from browser_harness import page_errors, table
from live_gateway import live_service, wait_for

from protocol import layout as L
from protocol.messages import Block, DetectionReport, KeyFrame, encode
from protocol.xbee import ReceivePacket, encode_frame

pytestmark = pytest.mark.slow  # an end-to-end run of real processes

TOKEN = "s3cret/+&=token"


def report_frame(node: int) -> bytes:
    blocks = (Block(1, 100, 100, 20, 30),)
    flags = L.DR_FLAG_PIXY_OK | L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID
    report = DetectionReport(node, 1, 1, 1000, flags, (KeyFrame(0, blocks), KeyFrame(500, blocks)))
    packet = ReceivePacket(0x0013A20040000000 + node, 0x1000 + node, 0x01, encode(report))
    return encode_frame(packet, api_mode=2)


@pytest.fixture
def guarded(tmp_path: Path) -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    try:
        with live_service(os.ttyname(slave), tmp_path, **{"http.token": TOKEN}) as (_, base):
            yield master, base
    finally:
        os.close(master)
        os.close(slave)


def test_the_page_sends_the_token_on_rest_and_websocket(
    guarded: tuple[int, str], chrome: Any
) -> None:
    from selenium.webdriver.common.by import By

    master, base = guarded
    assert httpx.get(base + "/api/v1/nodes").status_code == 401
    for node in (7, 9):
        os.write(master, report_frame(node))
    chrome.get(f"{base}/?token={quote(TOKEN, safe='')}")
    wait_for(lambda: chrome.find_element(By.ID, "link").text == "live", "the WebSocket badge")
    wait_for(lambda: [r[0] for r in table(chrome, "nodes")] == ["7", "9"], "the two nodes")
    # Health is readable sections of name / value rows, not a JSON dump.
    status = wait_for(
        lambda: chrome.execute_script(
            "const r = [...document.querySelectorAll('#health section[data-part=service] tr')]"
            ".map(tr => [...tr.cells].map(td => td.textContent));"
            "return r.find(x => x[0] === 'status');"
        ),
        "the health sections",
    )
    assert status == ["status", "ok"]
    assert "{" not in chrome.find_element(By.ID, "health").text
    # No camera and no node map on this gateway: the page asks, gets 404, and says nothing.
    errors = [e for e in page_errors(chrome) if "/api/v1/cameras" not in e]
    assert [e for e in errors if "/api/v1/nodemap" not in e] == []
