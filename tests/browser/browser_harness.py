"""Helpers of the dashboard tests: a live GatewayService in a thread, and headless Chromium.

`start_chrome()` drives Debian's chromium through Debian's chromedriver with selenium, with no
background traffic (the machine has no network but 127.0.0.1). Before the page's own script
runs, INSTRUMENT records JS errors (uncaught, unhandled rejections, console.error) and the
poses that arrive on the page's WebSocket, so a test can tell WebSocket data from the initial
REST read. (A module of its own, not conftest.py: every test folder has a conftest module.)
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

from gateway.config import load_settings
from gateway.service import GatewayService

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
HAVE_CHROME = os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)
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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(cond: Any, what: str) -> Any:
    """cond()'s first truthy value; fails after WAIT_S."""
    end = time.monotonic() + WAIT_S
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.1)


def get_json(url: str, token: str | None = None) -> Any:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        r = httpx.get(url, timeout=2.0, headers=headers)
    except httpx.TransportError:
        return None
    return r.json() if r.status_code == 200 else None


@contextlib.contextmanager
def live_service(port: str, tmp_path: Path, **options: Any) -> Iterator[tuple[GatewayService, str]]:
    """GatewayService on serial `port`, HTTP on a free port; yields (service, base URL)."""
    settings = load_settings(
        None,
        **{
            "serial.port": port,
            "http.port": free_port(),
            "database": tmp_path / "gw.sqlite3",
            **options,
        },
    )
    service = GatewayService(settings, port=port)
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    thread = threading.Thread(target=loop.run_until_complete, args=(service.run(stop),))
    thread.start()
    base = f"http://127.0.0.1:{settings.http.port}"
    try:
        token = settings.http.token
        wait_for(lambda: get_json(base + "/api/v1/health", token) is not None, "the HTTP server")
        yield service, base
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(timeout=15)
        loop.close()
    assert not thread.is_alive(), "the service did not stop"


def start_chrome(profile: Path) -> Any:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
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
        f"--user-data-dir={profile}",
    ):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=opts, service=Service(CHROMEDRIVER))
    driver.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": INSTRUMENT})
    return driver


def table(driver: Any, name: str) -> list[list[str]]:
    """The cells of table #name, read in one script (the page redraws them every 200 ms)."""
    rows: list[list[str]] = driver.execute_script(
        "return [...document.querySelectorAll(arguments[0])].map("
        "r => [...r.querySelectorAll('td')].map(td => td.textContent))",
        f"#{name} tbody tr",
    )
    return rows


def page_errors(driver: Any) -> list[str]:
    """JS errors the page met, and SEVERE entries of the browser's console log."""
    errors: list[str] = list(driver.execute_script("return window.__errors"))
    errors += [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    return errors
