"""The dashboard in a real headless Chromium against the live gateway on the emulator.

The emulator runs as its own process behind a real pty (as `demo` runs it), its cameras are
calibrated from its boards, and a live GatewayService reads the pty with those cameras and
serves REST, the WebSocket and the page on 127.0.0.1 (browser_harness.py has the browser).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from browser_harness import external_requests, page_errors, requests_made, table
from live_gateway import get_json, live_service, wait_for

from gateway.service import GatewayService

pytestmark = pytest.mark.slow  # an end-to-end run of real processes

# dashboard.js draws robot r in colours[(r - 1) % 7] and the nodes in #555.
PALETTE = [[0xD6, 0x27, 0x28], [0x1F, 0x77, 0xB4], [0x2C, 0xA0, 0x2C], [0x94, 0x67, 0xBD]]
PALETTE += [[0xFF, 0x7F, 0x0E], [0x8C, 0x56, 0x4B], [0xE3, 0x77, 0xC2]]


@dataclass
class Gateway:
    service: GatewayService
    base: str
    cameras: Path


@pytest.fixture
def gateway(tmp_path: Path) -> Iterator[Gateway]:
    from gateway.commands.demo import calibrate
    from gateway.emulator.process import EmulatorProcess

    obs, cameras = tmp_path / "OBS.json", tmp_path / "CAMERAS.json"
    emu = EmulatorProcess("paper-room1", 0, 2, 115200, "fine", calibration_obs=obs)
    try:
        calibrate(obs, cameras)
        with live_service(emu.path, tmp_path, cameras=cameras) as (service, base):
            yield Gateway(service, base, cameras)
    finally:
        emu.close()


def test_dashboard_shows_the_nodes_and_draws_live_poses(
    gateway: Gateway, chrome: Any, tmp_path: Path
) -> None:
    from selenium.webdriver.common.by import By

    chrome.get(gateway.base + "/")
    wait_for(lambda: chrome.find_element(By.ID, "link").text == "live", "the WebSocket badge")

    # Every node the gateway knows is listed, as REST lists them, with the centre of its
    # calibrated camera as its position.
    wait_for(
        lambda: len(rows := table(chrome, "nodes")) == 4 and all(r[5] for r in rows), "the nodes"
    )
    rest_nodes = get_json(gateway.base + "/api/v1/nodes")
    rows = table(chrome, "nodes")
    assert [r[0] for r in rows] == [str(n["node"]) for n in rest_nodes] == ["1", "2", "3", "4"]
    centres = {c["id"]: c["center"] for c in json.loads(gateway.cameras.read_text())["cameras"]}
    assert {int(r[0]): (r[5], r[6]) for r in rows} == {
        n: (f"{c[0]:.2f}", f"{c[1]:.2f}") for n, c in centres.items()
    }

    # Poses arrive on the page's WebSocket, and the robots table shows the newest of them:
    # compared in one snapshot of the page (the table redraws every 200 ms).
    wait_for(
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
    shown = wait_for(lambda: chrome.execute_script(snapshot), "the robots table to match")
    robots = [int(r[0]) for r in shown]
    assert robots
    # REST serves what the service has committed (every 0.5 s): the same robots, soon.
    wait_for(
        lambda: {p["robot"] for p in get_json(gateway.base + "/api/v1/robots")} == set(robots),
        "REST to list the same robots",
    )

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

    # Where things are: cameras at their CAMERAS.json centres, the room outline through
    # them, each robot at one of its newest WebSocket poses, in the canvas's published
    # world-to-pixel mapping, all read in one script (the page redraws every 200 ms).
    cams = json.loads(gateway.cameras.read_text())["cameras"]
    snap = chrome.execute_script(
        """
      const out = {};
      for (const id of ["room", "side"]) {
        const c = document.getElementById(id);
        out[id] = {map: {...c.dataset}, w: c.width, h: c.height,
                   px: Array.from(c.getContext("2d").getImageData(0, 0, c.width, c.height).data)};
      }
      out.poses = window.__wsPoses.slice(-12);
      return out;"""
    )
    top, side = snap["room"], snap["side"]

    def pixel(view: dict[str, Any], x: float, y: float) -> list[int]:
        m = {k: float(v) for k, v in view["map"].items()}
        px = m["margin"] + (x - m["x0"]) * m["scale"]
        py = view["h"] - m["margin"] - (y - m["y0"]) * m["scale"]
        i = 4 * (int(py) * view["w"] + int(px))
        return list(view["px"][i : i + 3])

    def rounded(view: dict[str, Any], x: float, y: float) -> list[int]:
        # camera squares are drawn around the rounded pixel position
        m = {k: float(v) for k, v in view["map"].items()}
        px = round(m["margin"] + (x - m["x0"]) * m["scale"])
        py = round(view["h"] - m["margin"] - (y - m["y0"]) * m["scale"])
        i = 4 * (py * view["w"] + px)
        return list(view["px"][i : i + 3])

    grey, outline = [0x55, 0x55, 0x55], [0x1D, 0x2B, 0x3A]
    for cam in cams:
        x, y, z = cam["center"]
        assert rounded(top, x, y) == grey, f"camera {cam['id']} not at its centre (top)"
        assert rounded(side, x, z) == grey, f"camera {cam['id']} not at its height (side)"
    xs, ys = [c["center"][0] for c in cams], [c["center"][1] for c in cams]
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    for x, y in (
        ((x0 + x1) / 2, y0),
        ((x0 + x1) / 2, y1),
        (x0, (y0 + y1) / 2),
        (x1, (y0 + y1) / 2),
    ):
        assert pixel(top, x, y) == outline, f"no room outline at ({x:.2f}, {y:.2f})"
    for robot in robots:
        colour = PALETTE[(robot - 1) % len(PALETTE)]
        recent = [p["pos"] for p in snap["poses"] if p["robot"] == robot][-3:]
        assert any(
            all(
                pixel(top, pos[0] + dx / 200, pos[1] + dy / 200) == colour
                for dx in (-1, 0, 1)
                for dy in (-1, 0, 1)
            )
            for pos in recent
        ), f"robot {robot}'s dot is not at any of its newest poses"
    # Nothing is drawn in colour at the empty middle of the room (a control for the checks).
    assert pixel(top, (x0 + x1) / 2, (y0 + y1) / 2) not in [grey, outline, *PALETTE]

    # Health is sections, not a JSON dump; the node table has a state for every node.
    parts = chrome.execute_script(
        "return [...document.querySelectorAll('#health section')].map(s => s.dataset.part)"
    )
    assert {"service", "serial", "decoder", "pipeline"} <= set(parts)
    assert all(r[12] in ("ok", "unsynced", "quiet", "lost") for r in table(chrome, "nodes"))

    # No camera-less gateway here, but no node map either: its 404 is the page asking.
    errors = [e for e in page_errors(chrome) if "/api/v1/nodemap" not in e]
    assert errors == []
    urls = requests_made(chrome)
    assert any("/api/v1/cameras" in u for u in urls)  # the log does see the page's requests
    assert external_requests(urls) == []
