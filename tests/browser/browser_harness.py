"""Helpers of the dashboard tests: headless Chromium (the live service is tests/live_gateway.py).

`start_chrome()` drives Debian's chromium through Debian's chromedriver with selenium, with no
background traffic (the machine has no network but 127.0.0.1). Before the page's own script
runs, INSTRUMENT records JS errors (uncaught, unhandled rejections, console.error) and the
poses that arrive on the page's WebSocket, so a test can tell WebSocket data from the initial
REST read. `external_requests` lists every request that left 127.0.0.1, from Chrome's
DevTools performance log. (A module of its own, not conftest.py: every test folder has a conftest module.)
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
HAVE_CHROME = os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)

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
    # The performance log has every network request the page made (external_requests).
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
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


# Schemes that never reach a network: the browser's own pages and in-page data.
INTERNAL = {"data", "blob", "about", "chrome", "chrome-untrusted", "chrome-error", "devtools"}


def requests_made(driver: Any) -> list[str]:
    """URLs of every request since the last call (Network.requestWillBeSent and WebSocket
    handshakes in the performance log; reading the log empties it)."""
    import json

    urls = []
    for entry in driver.get_log("performance"):
        msg = json.loads(entry["message"])["message"]
        if msg["method"] == "Network.requestWillBeSent":
            urls.append(msg["params"]["request"]["url"])
        elif msg["method"] == "Network.webSocketCreated":
            urls.append(msg["params"]["url"])
    return urls


def external_requests(urls: list[str]) -> list[str]:
    """The URLs that would leave 127.0.0.1: any network scheme to another host, and any
    scheme not known to stay inside the browser."""
    from urllib.parse import urlsplit

    out = []
    for u in urls:
        parts = urlsplit(u)
        if parts.scheme in INTERNAL:
            continue
        if parts.scheme in ("http", "https", "ws", "wss") and parts.hostname == "127.0.0.1":
            continue
        out.append(u)
    return out
