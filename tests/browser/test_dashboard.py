"""The dashboard in a real headless Chromium against the live gateway on the emulator.

The emulator runs as its own process behind a real pty (as `demo` runs it), its cameras are
calibrated from its boards, and a live GatewayService reads the pty with those cameras and
serves REST, the WebSocket and the page on 127.0.0.1. Selenium drives Debian's chromium
through Debian's chromedriver. Before the page's own script runs, the test adds a script that
records JS errors (uncaught, unhandled rejections, console.error) and counts the poses that
arrive on the page's WebSocket, so the test can tell WebSocket data from the initial REST read.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from gateway.config import load_settings
from gateway.service import GatewayService

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
# dashboard.js draws robot r in colours[(r - 1) % 7] and the nodes in #555.
PALETTE = [[0xD6, 0x27, 0x28], [0x1F, 0x77, 0xB4], [0x2C, 0xA0, 0x2C], [0x94, 0x67, 0xBD]]
PALETTE += [[0xFF, 0x7F, 0x0E], [0x8C, 0x56, 0x4B], [0xE3, 0x77, 0xC2]]
WAIT_S = 30.0  # a bound on waits for things that take a second or two; never a timed assertion

INSTRUMENT = """
window.__errors = [];
window.__wsPoses = [];
addEventListener("error", e => __errors.push("error: " + e.message));
addEventListener("unhandledrejection", e => __errors.push("unhandled rejection: " + e.reason));
const consoleError = console.error.bind(console);
console.error = (...a) => { __errors.push("console.error: " + a.join(" ")); consoleError(...a); };
const PageWebSocket = window.WebSocket;
window.WebSocket = function (...args) {
  const ws = new PageWebSocket(...args);
  ws.addEventListener("message", ev => {
    const e = JSON.parse(ev.data);
    if (e.type === "pose") __wsPoses.push({robot: e.robot, t: e.t, pos: e.tracked || e.position});
  });
  return ws;
};
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(cond: Any, what: str) -> Any:
    end = time.monotonic() + WAIT_S
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.1)


@dataclass
class Gateway:
    service: GatewayService
    base: str
    cameras: Path


@pytest.fixture
def gateway(tmp_path: Path) -> Iterator[Gateway]:
    from gateway.commands.demo import EmulatorProcess, calibrate

    obs, cameras = tmp_path / "OBS.json", tmp_path / "CAMERAS.json"
    emu = EmulatorProcess("paper-room1", 0, 2, 115200, "fine", calibration_obs=obs)
    try:
        calibrate(obs, cameras)
        settings = load_settings(
            None,
            **{
                "serial.port": emu.path,
                "cameras": cameras,
                "http.port": _free_port(),
                "database": tmp_path / "gw.sqlite3",
            },
        )
        service = GatewayService(settings, port=emu.path)
        loop = asyncio.new_event_loop()
        stop = asyncio.Event()
        thread = threading.Thread(target=loop.run_until_complete, args=(service.run(stop),))
        thread.start()
        base = f"http://127.0.0.1:{settings.http.port}"
        try:
            _wait(lambda: _get(base + "/api/v1/health") is not None, "the HTTP server")
            yield Gateway(service, base, cameras)
        finally:
            loop.call_soon_threadsafe(stop.set)
            thread.join(timeout=15)
            loop.close()
        assert not thread.is_alive(), "the service did not stop"
    finally:
        emu.close()


def _get(url: str) -> Any:
    try:
        r = httpx.get(url, timeout=2.0)
    except httpx.TransportError:
        return None
    return r.json() if r.status_code == 200 else None


@pytest.fixture
def chrome(tmp_path: Path) -> Iterator[Any]:
    if not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)):
        pytest.skip("Debian's chromium and chromium-driver are not installed")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    # No background traffic: the machine has no network but 127.0.0.1.
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        "--window-size=1200,900",
        f"--user-data-dir={tmp_path / 'chrome-profile'}",
    ):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=opts, service=Service(CHROMEDRIVER))
    try:
        driver.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": INSTRUMENT})
        yield driver
    finally:
        driver.quit()


def test_dashboard_shows_the_nodes_and_draws_live_poses(
    gateway: Gateway, chrome: Any, tmp_path: Path
) -> None:
    from selenium.webdriver.common.by import By

    chrome.get(gateway.base + "/")
    _wait(lambda: chrome.find_element(By.ID, "link").text == "live", "the WebSocket badge")

    # The tables are redrawn every 200 ms: read them in one script, not element by element.
    def table(name: str) -> list[list[str]]:
        rows: list[list[str]] = chrome.execute_script(
            "return [...document.querySelectorAll(arguments[0])].map("
            "r => [...r.querySelectorAll('td')].map(td => td.textContent))",
            f"#{name} tbody tr",
        )
        return rows

    # Every node the gateway knows is listed, as REST lists them, with the centre of its
    # calibrated camera as its position.
    _wait(lambda: len(table("nodes")) == 4 and all(r[5] for r in table("nodes")), "the nodes")
    rest_nodes = _get(gateway.base + "/api/v1/nodes")
    rows = table("nodes")
    assert [r[0] for r in rows] == [str(n["node"]) for n in rest_nodes] == ["1", "2", "3", "4"]
    centres = {c["id"]: c["center"] for c in json.loads(gateway.cameras.read_text())["cameras"]}
    assert {int(r[0]): (r[5], r[6]) for r in rows} == {
        n: (f"{c[0]:.2f}", f"{c[1]:.2f}") for n, c in centres.items()
    }

    # Poses arrive on the page's WebSocket, and the robots table shows the newest of them:
    # compared in one snapshot of the page (the table redraws every 200 ms).
    _wait(
        lambda: chrome.execute_script("return window.__wsPoses.length >= 3"),
        "three poses on the page's WebSocket",
    )
    snapshot = """
      const last = new Map();
      for (const p of window.__wsPoses) last.set(p.robot, p);
      const rows = [...document.querySelectorAll("#robots tbody tr")].map(
        r => [...r.querySelectorAll("td")].map(td => td.textContent));
      const want = [...last.values()].sort((a, b) => a.robot - b.robot).map(p =>
        [String(p.robot), p.t.toFixed(1), ...p.pos.map(v => v.toFixed(3))]);
      const got = rows.map(r => r.slice(0, 5));
      return JSON.stringify(got) === JSON.stringify(want) ? got : null;"""
    shown = _wait(lambda: chrome.execute_script(snapshot), "the robots table to match")
    robots = [int(r[0]) for r in shown]
    rest = {p["robot"] for p in _get(gateway.base + "/api/v1/robots")}
    assert set(robots) == rest and robots

    # The canvas has each robot's dot in its colour and the four node squares (8 x 8 px,
    # 7 x 7 of them exactly the colour at a fractional position).
    colours = {str(r): PALETTE[(r - 1) % len(PALETTE)] for r in robots}
    colours["nodes"] = [0x55, 0x55, 0x55]
    counts = chrome.execute_script(
        """
      const c = document.getElementById("room");
      const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
      const want = arguments[0], out = {};
      for (const k in want) out[k] = 0;
      for (let i = 0; i < d.length; i += 4)
        for (const [k, [r, g, b]] of Object.entries(want))
          if (d[i] === r && d[i + 1] === g && d[i + 2] === b && d[i + 3] === 255) out[k]++;
      return out;""",
        colours,
    )
    chrome.save_screenshot(str(tmp_path / "dashboard.png"))
    assert counts["nodes"] >= 4 * 49
    for robot in robots:
        assert counts[str(robot)] >= 60, f"robot {robot} is not drawn"

    errors = chrome.execute_script("return window.__errors")
    severe = [e for e in chrome.get_log("browser") if e["level"] == "SEVERE"]
    assert errors == [] and severe == []
