"""A minimal stand-in gateway for `--fast` captures: it only sends the sync beacons.

In `--fast` mode no gateway process runs, yet nodes must be synchronised for the capture to be
useful, so this sender plays the gateway's part of the sync scheme with nothing but
`protocol`: it learns nodes from what the port outputs (0x95 joins and the node id inside 0x90
RF data), and every `sync_period` it writes a beacon round, stamped with the gateway time of
its write. Its writes are recorded as tx records exactly like a real gateway's would be.

Coarse mode (the paper's): one unicast 0x10 SyncBeacon per known node, in node order, one
write each as soon as the previous frame has left the UART.

Fine mode: one broadcast SyncBeacon per round, with FINE and LATENCY. A broadcast is a single
MAC transmission without acknowledgement or retries, so every node of the hop hears it at the
same instant and the nodes' clocks differ only by what happens after the antenna (UART, main
loop, millis() resolution): the reference-broadcast principle. Unicast beacons each take
their own random radio delay and MAC retries, which the node cannot tell from its clock
error: with unicast beacons the nodes' offsets scatter by that delay (docs/timesync.md,
"Where the spread comes from"). `latency_us` comes from nominal figures: the frame's own UART
time, the XBee turnaround, the airtime per hop, and the node-side UART time of the 0x90
(unicast: plus the nominal hop latency).

Also here: the OBS.json writer (camera-calibration boards seen by each emulated camera) and the
MEAS.json writer of the thesis grid.
"""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

from gateway.emulator.camera import CameraModel
from gateway.emulator.coordinator import PROCESS_US, byte_time_us
from gateway.emulator.radio import airtime_us
from gateway.emulator.scenarios import ScenarioParams, World
from protocol import layout as L
from protocol import messages as M
from protocol import xbee as X

WRITE_GAP_US = 500  # between one beacon frame leaving the UART and the next write


class BeaconSender:
    def __init__(self, params: ScenarioParams, api_mode: int, baud: int) -> None:
        self.params = params
        self.api_mode = api_mode
        self.baud = baud
        self.fine = params.sync == "fine"
        self.decoder = X.FrameDecoder(api_mode)
        self.nodes: dict[int, int] = {}  # node id -> address64
        self.beacon_seq = 0
        self.frame_id = 0
        self.period_us = int(params.sync_period_s * 1e6)
        self.next_round_us = int(params.first_beacon_s * 1e6)

    def observe(self, data: bytes) -> None:
        """Learn node addresses from bytes the port output."""
        for f in self.decoder.feed(data):
            if isinstance(f, X.ReceivePacket | X.ExplicitRxIndicator):
                try:
                    m = M.decode(f.data)
                except M.DecodeError:
                    continue
                node_id = getattr(m, "node_id", None)
                if isinstance(node_id, int) and 1 <= node_id <= 254:
                    self.nodes[node_id] = f.src64
            elif isinstance(f, X.NodeIdentification) and f.node_id.startswith("CAM"):
                digits = f.node_id[3:]
                if digits.isdigit() and 1 <= int(digits) <= 254:
                    self.nodes[int(digits)] = f.src64

    def _latency_us(self, wire_len: int, rf_len: int, broadcast: bool) -> int:
        p = self.params
        gw_uart = byte_time_us(wire_len, self.baud)
        air = (airtime_us(rf_len) + (0 if broadcast else int(p.latency_ms * 1000))) * p.hops
        node_uart = byte_time_us(rf_len + 16, p.node_baud)
        return min(0xFFFF, gw_uart + PROCESS_US + air + node_uart)

    def round(self, now_us: int) -> list[tuple[int, bytes]]:
        """The writes (time, frame) of the beacon round due at `now_us`, and plan the next.

        Fine: one broadcast. Coarse: one write per node, each after the previous frame has
        left the UART (like a writer that drains the port between frames), stamped with its
        own write time, so a node's beacon does not carry the queueing delay of the frames
        before it.
        """
        self.next_round_us = now_us + self.period_us
        if not self.nodes:
            return []
        self.beacon_seq = self.beacon_seq % 0xFFFF + 1
        out = []
        t = now_us
        targets = sorted(self.nodes.items())
        if self.fine:
            targets = [(L.SB_NODE_BROADCAST, X.BROADCAST64)]
        for node_id, addr in targets:
            self.frame_id = self.frame_id % 255 + 1
            flags = (L.SB_FLAG_FINE | L.SB_FLAG_LATENCY) if self.fine else 0
            beacon = M.SyncBeacon(
                beacon_seq=self.beacon_seq,
                gateway_time_ms=(t // 1000) & 0xFFFFFFFF,
                node_id=node_id,
                flags=flags,
                sync_period_ms=int(self.params.sync_period_s * 1000),
            )
            wire = self._wire(beacon, addr)
            if self.fine:
                broadcast = node_id == L.SB_NODE_BROADCAST
                lat = self._latency_us(len(wire), len(M.encode(beacon)), broadcast)
                wire = self._wire(M.SyncBeacon(**{**_fields(beacon), "latency_us": lat}), addr)
            out.append((t, wire))
            t += byte_time_us(len(wire), self.baud) + WRITE_GAP_US
        return out

    def _wire(self, beacon: M.SyncBeacon, addr: int) -> bytes:
        frame = X.TransmitRequest(self.frame_id, addr, X.UNKNOWN16, 0, 0, M.encode(beacon))
        return X.encode_frame(frame, self.api_mode)


def _fields(b: M.SyncBeacon) -> dict[str, Any]:
    return {k: getattr(b, k) for k in M.SyncBeacon.__dataclass_fields__}


# --- OBS.json: calibration boards as the paper places them ------------------------------------


def _board(
    name: str,
    origin: tuple[float, float, float],
    ex: tuple[float, float, float],
    ey: tuple[float, float, float],
    nx: int,
    ny: int,
    square: float,
) -> dict[str, Any]:
    pts = []
    for j in range(ny):
        for i in range(nx):
            pts.append([origin[k] + (i * ex[k] + j * ey[k]) * square for k in range(3)])
    return {"name": name, "points": pts}


def calibration_observations(world: World, seed: int, noise_px: float = 0.3) -> dict[str, Any]:
    """OBS.json (issue 5): two boards per room seen by every camera of the room.

    The paper calibrates each room's cameras together from two calibration planes (section 3.1):
    here a horizontal board on the floor at the room's centre (A) and a vertical board standing
    across the room's centre line (B), 8 x 6 inner corners of 0.1 m (0.12 m for B).
    """
    rng = random.Random(f"wmsn-emulator:{seed}:obs")
    boards = []
    for r, room in enumerate(world.rooms):
        cx, cy = room.centre
        suffix = "" if r == 0 else str(r + 1)
        boards.append(
            _board("A" + suffix, (cx - 0.35, cy - 0.25, 0.0), (1, 0, 0), (0, 1, 0), 8, 6, 0.1)
        )
        boards.append(_board("B" + suffix, (cx - 0.42, cy, 0.3), (1, 0, 0), (0, 0, 1), 8, 6, 0.12))
    cameras = []
    for cfg in world.nodes:
        cam = cfg.camera
        if cam is None:
            continue
        observations = []
        for b in boards:
            pix: list[list[float] | None] = []
            for p in b["points"]:
                uv = cam.project((p[0], p[1], p[2]))
                if uv is None or not (0 <= uv[0] < cam.width and 0 <= uv[1] < cam.height):
                    pix.append(None)
                else:
                    pix.append([uv[0] + rng.gauss(0, noise_px), uv[1] + rng.gauss(0, noise_px)])
            if any(q is not None for q in pix):
                observations.append({"board": b["name"], "pixels": pix})
        cameras.append(
            {
                "id": cfg.node_id,
                "image_size": [cam.width, cam.height],
                "intrinsics": intrinsics_json(cam),
                "observations": observations,
            }
        )
    return {"boards": boards, "cameras": cameras}


def intrinsics_json(cam: CameraModel) -> dict[str, Any]:
    """Bouguet's names: fc, cc, alpha_c, kc."""
    return {
        "fc": [cam.fx, cam.fy],
        "cc": [cam.cx, cam.cy],
        "alpha_c": cam.alpha,
        "kc": list(cam.kc),
    }


def write_json(path: str | Path, doc: dict[str, Any]) -> None:
    Path(path).write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")


def grid_measurements(world: World) -> dict[str, Any]:
    if world.grid is None:
        raise ValueError("measurements exist only for the thesis-grid scenario (grid_n > 0)")
    meas: dict[str, Any] = world.grid.world.measurements()
    return meas
