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
import math
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gateway.emulator.camera import CameraModel, Vec3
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

# The boards, in every room (section 3.1 and 4: "we manually deploy the two calibration boards at
# the centers of the rooms"; "two calibration planes" seen by the room's cameras at once):
# A lies flat on a table at the room's centre, B stands upright on a stand above it. Sizes are
# inner corners (nx, ny) and the square side (m); BOARD_BORDER is the margin of the physical
# board around its outer corners, which hides what lies behind it.
TABLE_HEIGHT = 0.75  # board A's plane, m (the height of the robots' helmets too)
BOARD_A = (8, 6, 0.10)  # 0.7 x 0.5 m of corners
BOARD_B = (8, 6, 0.12)  # 0.84 x 0.6 m of corners
BOARD_B_BOTTOM = 1.0  # its lowest row of corners, m: clear of every ray from a camera to A
BOARD_BORDER = 0.05


@dataclass(frozen=True, slots=True)
class _Board:
    name: str
    origin: Vec3  # the first corner point
    ex: Vec3  # unit vector along a row of corners
    ey: Vec3  # unit vector along a column
    nx: int
    ny: int
    square: float

    def points(self) -> list[list[float]]:
        return [
            [self.origin[k] + (i * self.ex[k] + j * self.ey[k]) * self.square for k in range(3)]
            for j in range(self.ny)
            for i in range(self.nx)
        ]

    def blocks(self, eye: Vec3, p: Vec3) -> bool:
        """Whether the physical board (its corners plus BOARD_BORDER) hides p from eye."""
        ex, ey = self.ex, self.ey
        n = (
            ex[1] * ey[2] - ex[2] * ey[1],
            ex[2] * ey[0] - ex[0] * ey[2],
            ex[0] * ey[1] - ex[1] * ey[0],
        )
        d = tuple(p[k] - eye[k] for k in range(3))
        den = sum(n[k] * d[k] for k in range(3))
        if abs(den) < 1e-12:
            return False
        s = sum(n[k] * (self.origin[k] - eye[k]) for k in range(3)) / den
        if not 1e-9 < s < 1.0 - 1e-9:
            return False
        q = tuple(eye[k] + s * d[k] - self.origin[k] for k in range(3))
        a = sum(q[k] * ex[k] for k in range(3))
        b = sum(q[k] * ey[k] for k in range(3))
        m = BOARD_BORDER
        return (
            -m <= a <= (self.nx - 1) * self.square + m
            and -m <= b <= (self.ny - 1) * self.square + m
        )


def _room_of(world: World, position: Vec3) -> int | None:
    for r, room in enumerate(world.rooms):
        x0, y0 = room.origin
        if x0 <= position[0] <= x0 + room.size[0] and y0 <= position[1] <= y0 + room.size[1]:
            return r
    return None


def _room_boards(world: World, r: int) -> list[_Board]:
    """Board A flat at TABLE_HEIGHT and board B upright above it, both centred on room r's
    centre. B's plane runs along X or along Y, whichever is seen least obliquely by the room's
    worst-placed camera (X for the four corner cameras; Y once a camera looks from the middle
    of a long wall, which would see a board along X edge-on). B is printed on both faces, as
    the cameras stand on both sides of it."""
    room = world.rooms[r]
    cx, cy = room.centre
    suffix = "" if r == 0 else str(r + 1)
    nx, ny, sq = BOARD_A
    a = _Board(
        "A" + suffix,
        (cx - (nx - 1) * sq / 2, cy - (ny - 1) * sq / 2, TABLE_HEIGHT),
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        nx,
        ny,
        sq,
    )
    cams = [c.camera.position for c in world.nodes if c.camera is not None]
    cams = [c for c in cams if _room_of(world, c) == r]

    def worst_sine(axis: tuple[float, float]) -> float:
        """The smallest |sin| of the angle between the board's plane and a camera's sight."""
        out = 1.0
        for c in cams:
            dx, dy = cx - c[0], cy - c[1]
            h = math.hypot(dx, dy)
            if h > 1e-9:
                out = min(out, abs(axis[0] * dy - axis[1] * dx) / h)
        return out

    along = max(((1.0, 0.0), (0.0, 1.0)), key=worst_sine)
    nx, ny, sq = BOARD_B
    w = (nx - 1) * sq
    b = _Board(
        "B" + suffix,
        (cx - along[0] * w / 2, cy - along[1] * w / 2, BOARD_B_BOTTOM),
        (along[0], along[1], 0.0),
        (0.0, 0.0, 1.0),
        nx,
        ny,
        sq,
    )
    return [a, b]


def calibration_observations(world: World, seed: int, noise_px: float = 0.3) -> dict[str, Any]:
    """OBS.json (docs/cameras.md): two boards per room, seen by every camera of the room.

    Each camera observes the boards of its own room only (walls hide the others): a corner
    is seen when it projects inside the image and no board hides it (`_Board.blocks`), with
    Gaussian noise of `noise_px` per coordinate. With the defaults every camera of
    paper-room1, paper-room2 and paper-two-rooms sees all 48 corners of both its boards.
    """
    rng = random.Random(f"wmsn-emulator:{seed}:obs")
    per_room = [_room_boards(world, r) for r in range(len(world.rooms))]
    boards = [b for rb in per_room for b in rb]
    board_points = {b.name: b.points() for b in boards}
    cameras = []
    for cfg in world.nodes:
        cam = cfg.camera
        if cam is None:
            continue
        r = _room_of(world, cam.position)
        observations = []
        for b in per_room[r] if r is not None else []:
            pix: list[list[float] | None] = []
            for q in board_points[b.name]:
                p = (q[0], q[1], q[2])
                uv = cam.project(p)
                inside = uv is not None and 0 <= uv[0] < cam.width and 0 <= uv[1] < cam.height
                hidden = any(o is not b and o.blocks(cam.position, p) for o in per_room[r or 0])
                if uv is None or not inside or hidden:
                    pix.append(None)
                else:
                    pix.append([uv[0] + rng.gauss(0, noise_px), uv[1] + rng.gauss(0, noise_px)])
            if any(q is not None for q in pix):
                observations.append({"board": b.name, "pixels": pix})
        cameras.append(
            {
                "id": cfg.node_id,
                "image_size": [cam.width, cam.height],
                "intrinsics": intrinsics_json(cam),
                "observations": observations,
            }
        )
    return {
        "boards": [{"name": b.name, "points": board_points[b.name]} for b in boards],
        "cameras": cameras,
    }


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
