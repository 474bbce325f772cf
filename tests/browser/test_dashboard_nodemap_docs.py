"""The dashboard's node map view and the offline API docs, in a real headless Chromium.

Node map: the thesis-grid emulator on a pty feeds a live gateway; the page is open before any
node map exists (the view is hidden), then POST /api/v1/nodemap computes one and the page must
draw every placed node where NODEMAP.json puts it (SVG circles in world coordinates, and on
screen by one linear map), good and bad as the map says. Docs: /docs (Swagger UI) and /redoc
(ReDoc) render from the gateway's own files. No request may leave 127.0.0.1 (Chrome's
DevTools performance log), which a control page with an external image shows the check sees.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from browser_harness import external_requests, page_errors, requests_made
from live_gateway import live_service, wait_for

from gateway.emulator.process import EmulatorProcess


@pytest.fixture
def grid_gateway(tmp_path: Path) -> Iterator[str]:
    emu = EmulatorProcess("thesis-grid", 2, 2, 115200, "fine")
    try:
        # no map until the test asks for one (the gateway computes it by itself otherwise)
        with live_service(emu.path, tmp_path, **{"nodemap.auto": False}) as (_, base):
            yield base
    finally:
        emu.close()


def test_node_map_view_after_a_node_map_exists(grid_gateway: str, chrome: Any) -> None:
    base = grid_gateway
    chrome.get(base + "/")
    wait_for(lambda: chrome.find_element("id", "link").text == "live", "the WebSocket badge")
    assert chrome.execute_script("return document.getElementById('nodemap-view').hidden")

    def compute() -> dict[str, Any] | None:
        with contextlib.suppress(httpx.TransportError):
            r = httpx.post(base + "/api/v1/nodemap", json={"method": "ours"}, timeout=30)
            if r.status_code == 200 and len(r.json()["nodes"]) == 100:
                return dict(r.json())
        return None

    nm = wait_for(compute, "a node map of the 100 grid nodes")
    placed = {n["id"]: n for n in nm["nodes"] if n["position"] is not None}
    assert len(placed) >= 50
    script = """
      if (document.getElementById('nodemap-view').hidden) return null;
      const cs = [...document.querySelectorAll('#nodemap-svg circle.node')];
      return cs.map(c => {
        const r = c.getBoundingClientRect();
        return {id: +c.dataset.node, cx: +c.getAttribute('cx'), cy: +c.getAttribute('cy'),
                good: c.classList.contains('good'),
                sx: r.left + r.width / 2, sy: r.top + r.height / 2};
      });"""

    def drawn() -> list[dict[str, Any]] | None:
        # Maps of earlier POSTs (fewer nodes placed) may be drawn first: wait for this one.
        got = chrome.execute_script(script)
        want = {(i, *n["position"]) for i, n in placed.items()}
        return got if got and {(s["id"], s["cx"], s["cy"]) for s in got} == want else None

    shown = wait_for(drawn, "the node map view of the last map computed")
    for s in shown:
        n = placed[s["id"]]
        assert [s["cx"], s["cy"]] == n["position"] and s["good"] == n["good"]
    # On screen: x right and y up, one scale for both axes, every node within 1 px.
    world = np.array([[s["cx"], s["cy"]] for s in shown])
    screen = np.array([[s["sx"], s["sy"]] for s in shown])
    a = np.column_stack([world, np.ones(len(world))])
    (kx, _, bx), *_ = np.linalg.lstsq(a, screen[:, 0], rcond=None)
    (_, ky, by), *_ = np.linalg.lstsq(a, screen[:, 1], rcond=None)
    assert kx > 0 and ky < 0 and abs(kx + ky) < 1e-3 * kx
    assert np.abs(world[:, 0] * kx + bx - screen[:, 0]).max() < 1.0
    assert np.abs(world[:, 1] * ky + by - screen[:, 1]).max() < 1.0
    # 404s of the page asking for cameras (none here) and the node map (before it existed).
    expected = ("/api/v1/cameras - ", "/api/v1/nodemap - ")
    assert [e for e in page_errors(chrome) if not any(x in e for x in expected)] == []
    assert external_requests(requests_made(chrome)) == []


@pytest.fixture
def plain_gateway(tmp_path: Path) -> Iterator[str]:
    master, slave = os.openpty()
    try:
        with live_service(os.ttyname(slave), tmp_path) as (_, base):
            yield base
    finally:
        os.close(master)
        os.close(slave)


def test_docs_render_offline(plain_gateway: str, chrome: Any) -> None:
    base = plain_gateway
    # The check sees a request that would leave the machine (there is no network here).
    chrome.get("data:text/html,<img src='https://cdn.example.invalid/a.png'>")
    assert external_requests(requests_made(chrome)) == ["https://cdn.example.invalid/a.png"]
    assert any("cdn.example.invalid" in e for e in page_errors(chrome))  # and empties the log

    chrome.get(base + "/docs")
    title = wait_for(
        lambda: chrome.execute_script(
            "const t = document.querySelector('.swagger-ui .info .title');"
            "return t && document.querySelectorAll('.opblock').length >= 8 ? t.textContent : null"
        ),
        "Swagger UI to render the API",
    )
    assert title.startswith("wmsn-gateway")
    paths = chrome.execute_script(
        "return [...document.querySelectorAll('.opblock-summary-path')].map(e => e.textContent)"
    )
    assert "/api/v1/robots/{robot}/poses" in [p.replace("\u200b", "") for p in paths]
    assert page_errors(chrome) == []
    urls = requests_made(chrome)
    assert any(u.endswith("/static/vendor/swagger-ui/swagger-ui-bundle.js") for u in urls)
    assert external_requests(urls) == []

    chrome.get(base + "/redoc")
    wait_for(
        lambda: chrome.execute_script(
            "return document.body.innerText.includes('Latest pose of every robot')"
        ),
        "ReDoc to render the API",
    )
    assert "Robot poses and the node map" in chrome.execute_script("return document.body.innerText")
    urls = requests_made(chrome)
    assert any(u.endswith("/static/vendor/redoc/redoc.standalone.js") for u in urls)
    assert external_requests(urls) == []
    assert page_errors(chrome) == []
