"""`wmsn-gateway calibrate images DIR --out OBS.json`: board observations from PixyMon frames.

DIR holds BOARDS.json (the boards and their places, docs/cameras.md) and one folder per camera,
`cam<ID>` (or just `<ID>`), of PNG or BMP frames (320 x 200 or the PIXY's full 640 x 400):
`<BOARD>.png` is board BOARD at its place, `<BOARD>-<anything>.png` the same board held by hand
anywhere (for the intrinsics). Corners are found with OpenCV (the optional `vision` extra,
imported here only), brought to the 320 x 200 grid the PIXY's blocks use, and handed to
`gateway.calibration.images`; the result is OBS.json with each camera's intrinsics, for
`calibrate cameras`. One line per camera: views used, the fit's RMS and the intrinsics.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from gateway.calibration.cameras import CalibrationError
from gateway.calibration.images import (
    PIXY_IMAGE_SIZE,
    BoardsFileError,
    BoardView,
    calibrate_from_views,
    observations_document,
    parse_boards,
)
from gateway.commands import CommandError

IMAGE_SUFFIXES = (".png", ".bmp")
_CAMERA_DIR = re.compile(r"^(?:cam)?(\d+)$", re.IGNORECASE)


def register_images(calib_sub: Any) -> None:
    p: argparse.ArgumentParser = calib_sub.add_parser(
        "images",
        help="OBS.json with intrinsics from chessboard images saved by PixyMon (needs OpenCV)",
        description="Find chessboard corners in each camera's images and write OBS.json.",
    )
    p.add_argument("dir", metavar="DIR", type=Path, help="folder with cam<ID>/ image folders")
    p.add_argument(
        "--boards",
        metavar="BOARDS.json",
        type=Path,
        help="board placement (default DIR/BOARDS.json)",
    )
    p.add_argument("--out", metavar="OBS.json", type=Path, required=True, help="where to write")
    p.set_defaults(func=run)


def _cv2() -> Any:
    try:
        import cv2
    except ImportError:
        raise CommandError(
            "calibrate images needs OpenCV: pip install 'wmsn-gateway[vision]' "
            "(or opencv-python-headless)"
        ) from None
    return cv2


def find_corners(cv2: Any, path: Path, nx: int, ny: int) -> tuple[np.ndarray | None, bool | None]:
    """Corner pixels (nx ny, 2) in the detector's order on the 320 x 200 grid, or None when
    the board is not found; and whether the square diagonally outside the first corner is
    darker than its neighbour outside the first row (the board's colours fix its orientation). Raises CommandError for an unreadable
    image or a size that is not the PIXY's."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CommandError(f"{path}: cannot read the image (PNG or BMP expected)")
    h, w = img.shape[:2]
    s = w // PIXY_IMAGE_SIZE[0]
    if s not in (1, 2) or (w, h) != (s * PIXY_IMAGE_SIZE[0], s * PIXY_IMAGE_SIZE[1]):
        raise CommandError(f"{path}: image is {w} x {h}; a PIXY frame is 320 x 200 or 640 x 400")
    # the classic detector with cornerSubPix localises corners best (about 0.04 px on the
    # emulator's frames, the sector-based detector 0.1 px); the latter finds boards the
    # former misses (small, oblique), and its corners are refined the same way
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, corners = cv2.findChessboardCorners(img, (nx, ny), flags)
    if not ok:
        ok, corners = cv2.findChessboardCornersSB(img, (nx, ny), cv2.CALIB_CB_EXHAUSTIVE)
        if not ok:
            return None, None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    win = 2 * s - 1
    corners = cv2.cornerSubPix(
        img, np.ascontiguousarray(corners, dtype=np.float32), (win, win), (-1, -1), crit
    )
    pix = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    # the square diagonally outside the first corner, and its neighbour outside the first row
    # (adjacent squares have opposite colours; diagonal ones the same)
    c0, right, down = pix[0], pix[1] - pix[0], pix[nx] - pix[0]
    outside = c0 - 0.5 * right - 0.5 * down
    beside = c0 + 0.5 * right - 0.5 * down

    def grey(p: np.ndarray) -> float:
        u = min(max(round(float(p[0])), 0), w - 1)
        v = min(max(round(float(p[1])), 0), h - 1)
        return float(img[v, u])

    first_black = grey(outside) < grey(beside)
    return (pix - (s - 1) / 2.0) / s, first_black  # pixel centres of the 320 x 200 grid


def run(args: argparse.Namespace) -> int:
    cv2 = _cv2()
    root: Path = args.dir
    if not root.is_dir():
        raise CommandError(f"{root}: not a folder")
    boards_path = args.boards or root / "BOARDS.json"
    try:
        data = json.loads(boards_path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CommandError(f"cannot read {boards_path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise CommandError(f"{boards_path.name}: not valid JSON at line {exc.lineno}") from None
    try:
        boards = parse_boards(data, boards_path.name)
    except BoardsFileError as exc:
        raise CommandError(str(exc)) from None
    cams = sorted(
        (int(m.group(1)), d)
        for d in root.iterdir()
        if d.is_dir() and (m := _CAMERA_DIR.match(d.name))
    )
    if not cams:
        raise CommandError(f"{root}: no camera folders (cam<ID>/ or <ID>/)")
    results = []
    for cid, d in cams:
        views: list[BoardView] = []
        missed: list[str] = []
        for f in sorted(d.iterdir()):
            if f.suffix.lower() not in IMAGE_SUFFIXES:
                continue
            name, _, extra = f.stem.partition("-")
            if name not in boards:
                raise CommandError(f"{f}: no board named {name!r} in {boards_path.name}")
            b = boards[name]
            pix, first_black = find_corners(cv2, f, b.nx, b.ny)
            if pix is None:
                missed.append(f"{f.name}: no {b.nx} x {b.ny} chessboard found")
                continue
            views.append(BoardView(name, not extra, pix, f.name, first_black))
        for miss in missed:
            print(f"  warning: camera {cid}: {miss}", file=sys.stderr)
        try:
            r = calibrate_from_views(cid, views, boards)
        except CalibrationError as exc:
            raise CommandError(str(exc)) from None
        results.append(r)
        i = r.intrinsics
        print(
            f"camera {cid}: {len(r.view_rms_px)} views ({sum(v.placed for v in views)} placed), "
            f"rms {r.rms_px:.3f} px, fc ({i.fc[0]:.1f}, {i.fc[1]:.1f}), cc ({i.cc[0]:.1f}, "
            f"{i.cc[1]:.1f}), kc ({', '.join(f'{k:.4f}' for k in i.kc)})"
        )
        for w in r.warnings:
            print(f"  warning: camera {cid}: {w}", file=sys.stderr)
    try:
        args.out.write_text(json.dumps(observations_document(results, boards), indent=1) + "\n")
    except OSError as exc:
        raise CommandError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    print(f"wrote {len(results)} cameras to {args.out}")
    return 0
