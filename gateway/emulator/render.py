"""What a PIXY would see of a calibration board: grey-level images, written as PNG.

For `calibrate images` tests and benches (docs/cameras.md, "Calibration from images"): the
frames PixyMon would save of the paper's boards at their documented places (beacons.py,
`_room_boards`), and of a board held by hand at random poses in front of each camera (the
views that constrain the intrinsics and the distortion, as in Bouguet's toolbox).

Rendering uses the emulator's own camera (camera.py), never gateway.geometry: for every pixel
sample the distorted normalized coordinates are undistorted here (fixed-point iteration), the
ray is intersected with the board's plane and the chessboard's colour looked up. Each pixel
averages `supersample` x `supersample` samples (area sampling), then the image gets a
Gaussian blur (the PIXY's lens and demosaicing) and Gaussian noise, and is quantised to 8
bits. Pixel centres are at integer coordinates (OpenCV's convention); a 640 x 400 frame is
the 320 x 200 camera with fx, fy doubled and cx' = 2 cx + 0.5.

The boards are those of OBS.json (beacons.py) with one more inner corner per row (9 x 6,
same centre): with nx + ny odd a half turn swaps the board's colours, which is how
`calibrate images` tells the board's orientation. The flat board is printed on one face,
the upright one on both (BOARDS.json `faces`). The printed board: `nx` x `ny` inner corners (the corner points of OBS.json), one full
square beyond them on every side ((nx + 1) x (ny + 1) squares), then a white margin of
`margin` squares. Only one board is drawn per image (the user photographs one board at a
time), on a uniform background; no lighting, shadows or other objects.
"""

from __future__ import annotations

import functools
import json
import math
import random
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.ndimage
from numpy.typing import NDArray

from gateway.emulator.camera import CameraModel, Vec3

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class BoardPlacement:
    """A chessboard in the world: first inner corner `origin`, unit vectors `ex` (along a row
    of nx corners) and `ey` (along a column of ny corners), square side in metres."""

    name: str
    origin: Vec3
    ex: Vec3
    ey: Vec3
    nx: int
    ny: int
    square: float
    faces: int = 1  # 2: printed on both faces

    def points(self) -> list[list[float]]:
        """(nx * ny) inner corners, row by row (j outer), metres: OBS.json's point order."""
        return [
            [self.origin[k] + (i * self.ex[k] + j * self.ey[k]) * self.square for k in range(3)]
            for j in range(self.ny)
            for i in range(self.nx)
        ]

    def json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "corners": [self.nx, self.ny],
            "square": self.square,
            "origin": list(self.origin),
            "ex": list(self.ex),
            "ey": list(self.ey),
            "faces": self.faces,
        }


@dataclass(frozen=True, slots=True)
class ImageModel:
    """How the frame is degraded: blur sigma and noise sigma in (output) pixels / grey levels."""

    scale: int = 2  # 2: the PIXY's full 640 x 400 (the default), 1: 320 x 200
    supersample: int = 3
    blur_px: float = 0.7
    noise_grey: float = 2.0
    background: float = 110.0
    black: float = 35.0
    white: float = 215.0
    margin: float = 0.6  # white margin around the pattern, in squares


def _undistort(cam: CameraModel, xd: FloatArray, yd: FloatArray) -> tuple[FloatArray, FloatArray]:
    k1, k2, p1, p2, k3 = cam.kc
    x, y = xd.copy(), yd.copy()
    for _ in range(50):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        nx_, ny_ = (xd - dx) / radial, (yd - dy) / radial
        step = max(float(np.max(np.abs(nx_ - x))), float(np.max(np.abs(ny_ - y))))
        x, y = nx_, ny_
        if step < 1e-9:
            break
    return x, y


def _gauss_blur(img: FloatArray, sigma: float) -> FloatArray:
    if sigma <= 0:
        return img
    out: FloatArray = scipy.ndimage.gaussian_filter(img, sigma, mode="nearest")
    return out


@functools.lru_cache(maxsize=2)
def _normalized_grid(cam: CameraModel, s: int, n: int) -> tuple[FloatArray, FloatArray]:
    """Undistorted normalized coordinates (H n, W n) of every pixel sample (one per camera:
    the undistortion is most of the rendering time)."""
    W, H = cam.width * s, cam.height * s
    fx, fy = cam.fx * s, cam.fy * s
    cx, cy = cam.cx * s + (s - 1) / 2.0, cam.cy * s + (s - 1) / 2.0
    off = (np.arange(n) + 0.5) / n - 0.5
    us = (np.arange(W)[:, None] + off[None, :]).reshape(-1)
    vs = (np.arange(H)[:, None] + off[None, :]).reshape(-1)
    U, V = np.meshgrid(us, vs)
    yd = (V - cy) / fy
    xd = (U - cx) / fx - cam.alpha * yd
    return _undistort(cam, xd, yd)


def render_board(
    cam: CameraModel, board: BoardPlacement, model: ImageModel, rng: random.Random
) -> NDArray[np.uint8]:
    """The grey image (height, width) uint8 of `board` seen by `cam` at model.scale."""
    s = model.scale
    W, H = cam.width * s, cam.height * s
    n = model.supersample
    x, y = _normalized_grid(cam, s, n)
    R = np.array(cam.rotation)  # rows: camera axes in the world
    d = x[..., None] * R[0] + y[..., None] * R[1] + R[2]  # world ray directions
    C = np.array(cam.position)
    o, ex, ey = np.array(board.origin), np.array(board.ex), np.array(board.ey)
    nrm = np.cross(ex, ey)
    den = d @ nrm
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = ((o - C) @ nrm) / den
        q = C + lam[..., None] * d - o
    a = (q @ ex) / board.square
    b = (q @ ey) / board.square
    front = (lam > 0) & np.isfinite(lam)
    m = 1.0 + model.margin
    on_board = front & (a >= -m) & (a <= board.nx - 1 + m) & (b >= -m) & (b <= board.ny - 1 + m)
    in_pattern = (a >= -1) & (a <= board.nx) & (b >= -1) & (b <= board.ny)
    ia = np.floor(np.nan_to_num(a, nan=0.0, posinf=0.0, neginf=0.0))
    ib = np.floor(np.nan_to_num(b, nan=0.0, posinf=0.0, neginf=0.0))
    black = ((ia + ib) % 2 == 0) & in_pattern
    img = np.full(x.shape, model.background)
    img[on_board] = model.white
    img[on_board & black] = model.black
    img = img.reshape(H, n, W, n).mean(axis=(1, 3))
    img = _gauss_blur(img, model.blur_px * s)
    nrng = np.random.default_rng(rng.getrandbits(63))
    img = img + nrng.normal(0.0, model.noise_grey, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def png_bytes(img: NDArray[np.uint8]) -> bytes:
    """An 8-bit greyscale PNG of img (height, width): signature, IHDR, one IDAT, IEND."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    h, w = img.shape
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))  # filter 0 per row
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw, 6))
        + chunk(b"IEND", b"")
    )


def _board_visible(cam: CameraModel, board: BoardPlacement, margin_px: float) -> bool:
    """Every inner corner and the pattern's outer corners project inside the image."""
    pts = board.points()
    sq = board.square
    for du, dv in ((-1, -1), (board.nx, -1), (-1, board.ny), (board.nx, board.ny)):
        pts.append([board.origin[k] + (du * board.ex[k] + dv * board.ey[k]) * sq for k in range(3)])
    for p in pts:
        uv = cam.project((p[0], p[1], p[2]))
        if uv is None:
            return False
        if not (margin_px <= uv[0] <= cam.width - 1 - margin_px):
            return False
        if not (margin_px <= uv[1] <= cam.height - 1 - margin_px):
            return False
    return True


def handheld_poses(
    cam: CameraModel, nx: int, ny: int, square: float, count: int, rng: random.Random
) -> list[BoardPlacement]:
    """`count` poses of a hand-held board in front of `cam`, 1.0-2.2 m away, tilted up to 40
    degrees, spread over the image, each wholly inside the image (drawn until they are)."""
    out: list[BoardPlacement] = []
    R = cam.rotation
    tries = 0
    while len(out) < count and tries < 2000:
        tries += 1
        depth = rng.uniform(1.0, 2.2)
        # aim at a random part of the image, then place the board's centre on that ray
        u, v = rng.uniform(0.15, 0.85) * cam.width, rng.uniform(0.15, 0.85) * cam.height
        xn, yn = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
        centre = [
            cam.position[k] + depth * (xn * R[0][k] + yn * R[1][k] + R[2][k]) for k in range(3)
        ]
        # board axes: the camera's x and y, rotated about random axes by up to 40 degrees
        ax, ay = rng.uniform(-40, 40), rng.uniform(-40, 40)
        roll = rng.uniform(-25, 25)
        Rb = _rot(R[1], math.radians(ax)) @ _rot(R[0], math.radians(ay)) @ _rot(R[2], roll / 57.3)
        ex = Rb @ np.array(R[0])
        ey = Rb @ np.array(R[1])
        w, h = (nx - 1) * square, (ny - 1) * square
        origin = np.array(centre) - ex * w / 2 - ey * h / 2
        b = BoardPlacement(
            "hand",
            (float(origin[0]), float(origin[1]), float(origin[2])),
            (float(ex[0]), float(ex[1]), float(ex[2])),
            (float(ey[0]), float(ey[1]), float(ey[2])),
            nx,
            ny,
            square,
        )
        if _board_visible(cam, b, 4.0):
            out.append(b)
    return out


def _rot(axis: Vec3, angle: float) -> FloatArray:
    a = np.array(axis, dtype=np.float64)
    a /= np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    out: FloatArray = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    return out


def write_calibration_images(
    world: Any, seed: int, out_dir: str | Path, handheld: int = 20, model: ImageModel | None = None
) -> list[Path]:
    """Per camera node, `DIR/cam<id>/<board>.png` for each board of its room at its place and
    `DIR/cam<id>/<board>-hand<k>.png` for `handheld` hand-held views of the room's first
    board; `DIR/BOARDS.json` for the boards' placement. Returns the files written."""
    from gateway.emulator.beacons import _room_boards, _room_of

    model = model or ImageModel()
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    per_room = []
    for room in range(len(world.rooms)):
        placed: list[BoardPlacement] = []
        for b in _room_boards(world, room):
            # one more corner per row, same centre: nx + ny odd, so that the board's colours
            # tell a half turn apart (see the module note)
            o = tuple(b.origin[k] - b.ex[k] * b.square / 2 for k in range(3))
            faces = 1 if b.ey[2] == 0 else 2  # the upright board is printed on both faces
            placed.append(BoardPlacement(b.name, o, b.ex, b.ey, b.nx + 1, b.ny, b.square, faces))  # type: ignore[arg-type]
        per_room.append(placed)
    boards_doc = {"boards": [b.json() for rb in per_room for b in rb]}
    (root / "BOARDS.json").write_text(json.dumps(boards_doc, indent=1) + "\n")
    written.append(root / "BOARDS.json")
    for cfg in world.nodes:
        cam = cfg.camera
        if cam is None:
            continue
        r = _room_of(world, cam.position)
        if r is None:
            continue
        views: list[tuple[str, BoardPlacement]]
        rng = random.Random(f"wmsn-emulator:{seed}:images:{cfg.node_id}")
        d = root / f"cam{cfg.node_id}"
        d.mkdir(exist_ok=True)
        first = per_room[r][0]
        views = [(bp.name, bp) for bp in per_room[r]]
        hand = handheld_poses(cam, first.nx, first.ny, first.square, handheld, rng)
        views += [(f"{first.name}-hand{k + 1}", b) for k, b in enumerate(hand)]
        for stem, bp in views:
            path = d / f"{stem}.png"
            path.write_bytes(png_bytes(render_board(cam, bp, model, rng)))
            written.append(path)
    return written
