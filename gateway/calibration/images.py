"""Intrinsics, distortion and board observations from the corners found in chessboard images.

The maths behind `wmsn-gateway calibrate images` (docs/cameras.md, "Calibration from images");
the command finds the corners (OpenCV) and reads the files, nothing here does I/O or needs
OpenCV. Per camera, the input is a list of `BoardView`s: the inner-corner pixels of one
chessboard image, in the detector's order (row by row), already on the PIXY's 320 x 200 grid.
A view is either of a board at its documented place in the world (BOARDS.json; the paper's
collaborative calibration: every camera of a room sees the same boards, so their corners
have world coordinates), or of a board held by hand anywhere (it constrains only the
intrinsics and the distortion, as the views of Bouguet's toolbox do).

What `calibrate_from_views` does:

1. A start for the focal length from the hand-held views' homographies (Zhang's two
   orthogonality constraints, principal point at the image centre, square pixels); without
   hand-held views the PIXY's nominal 60 degree field of view.
2. The corner order of each placed board: a chessboard of nx x ny inner corners is symmetric
   under a half turn, and one printed on both faces is seen mirrored from behind, so the
   detector's first corner can be any of the four outer corners. Each order gives a planar
   pose (the camera centre it implies); the orders kept are those whose centres agree best
   across the camera's placed boards (at least two are needed for that; with only one the
   order is ambiguous and the camera is refused).
3. One Levenberg-Marquardt fit (scipy.optimize.least_squares) of the pixel reprojection error
   over fc, cc, k1, k2, p1, p2 (k3 and the skew stay 0), the camera's world pose (shared by
   the placed boards) and one pose per hand-held view.

It returns the intrinsics and the placed boards' corner pixels in the boards' point order,
which is what OBS.json holds; `calibrate cameras` then computes the pose from them. A hand-held
view whose corners fit worse than 0.5 px and 5 x the median view (a misdetected frame) is
left out and the fit repeated once, with a warning naming the file; placed views are never
left out. Single outlying corners within a view are not detected.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gateway.calibration.cameras import (
    CalibrationError,
    Intrinsics,
    _homography,
    planar_pose,
    reprojection_rms_px,
)
from gateway.geometry.camera import CameraModel

FloatArray = NDArray[np.float64]

PIXY_IMAGE_SIZE = (320, 200)
PIXY_HFOV_DEG = 60.0
OUTLIER_VIEW_PX = 0.5  # a hand-held view fitting worse than this and
OUTLIER_VIEW_FACTOR = 5.0  # this many times the median view is left out


class BoardsFileError(ValueError):
    """BOARDS.json is malformed; the message says where."""


@dataclass(frozen=True, slots=True)
class Board:
    """A chessboard of nx x ny inner corners with `square` metres between them; when placed,
    its first corner `origin` and the unit vectors `ex` (along a row) and `ey` (a column)."""

    name: str
    nx: int
    ny: int
    square: float
    origin: tuple[float, float, float]
    ex: tuple[float, float, float]
    ey: tuple[float, float, float]
    faces: int = 1

    def plane_points(self) -> FloatArray:
        """(nx ny, 3) corners in the board's own frame (z = 0), row by row, metres."""
        i, j = np.meshgrid(np.arange(self.nx), np.arange(self.ny))
        return np.stack(
            [i.reshape(-1) * self.square, j.reshape(-1) * self.square, np.zeros(i.size)], axis=1
        )

    def world_points(self) -> FloatArray:
        """(nx ny, 3) corners in the world, row by row (OBS.json's point order), metres."""
        p = self.plane_points()
        out: FloatArray = (
            np.array(self.origin) + np.outer(p[:, 0], self.ex) + np.outer(p[:, 1], self.ey)
        )
        return out

    def orders(self) -> list[NDArray[np.intp]]:
        """The four corner orders a detector can report for this board (index arrays into
        the row-by-row order): as is, half turn, and the two mirror images."""
        idx = np.arange(self.nx * self.ny).reshape(self.ny, self.nx)
        flips = (idx, idx[::-1, ::-1], idx[:, ::-1], idx[::-1, :])
        return [f.reshape(-1) for f in flips]

    def outer_square_black(self, point: int) -> bool:
        """Whether the square diagonally outside corner `point` (one of the four outer corners)
        is black: the square outside the first corner is black, colours alternate."""
        i, j = point % self.nx, point // self.nx
        return ((-1 if i == 0 else self.nx - 1) + (-1 if j == 0 else self.ny - 1)) % 2 == 0


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise BoardsFileError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _vec3(v: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3:
        raise BoardsFileError(f"{where}: expected [x, y, z], got {v!r}")
    return (_num(v[0], f"{where}[0]"), _num(v[1], f"{where}[1]"), _num(v[2], f"{where}[2]"))


def parse_boards(data: Any, name: str = "BOARDS.json") -> dict[str, Board]:
    """Validate a parsed BOARDS.json (docs/cameras.md) -> {board name: Board}."""
    if not isinstance(data, dict) or not isinstance(data.get("boards"), list):
        raise BoardsFileError(f"{name}: expected an object with a 'boards' list")
    out: dict[str, Board] = {}
    for k, b in enumerate(data["boards"]):
        where = f"{name}: boards[{k}]"
        if not isinstance(b, dict):
            raise BoardsFileError(f"{where}: expected an object")
        bname = b.get("name")
        if not isinstance(bname, str) or not bname or "-" in bname:
            raise BoardsFileError(
                f"{where}.name: expected a non-empty name without '-', got {bname!r}"
            )
        if bname in out:
            raise BoardsFileError(f"{where}.name: board {bname!r} is defined twice")
        corners = b.get("corners")
        if (
            not isinstance(corners, list)
            or len(corners) != 2
            or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 2 for c in corners)
        ):
            raise BoardsFileError(
                f"{where}.corners: expected [nx, ny] integers >= 2, got {corners!r}"
            )
        square = _num(b.get("square"), f"{where}.square")
        if square <= 0:
            raise BoardsFileError(f"{where}.square: must be positive, got {square}")
        origin = _vec3(b.get("origin"), f"{where}.origin")
        ex = np.array(_vec3(b.get("ex"), f"{where}.ex"))
        ey = np.array(_vec3(b.get("ey"), f"{where}.ey"))
        if abs(np.linalg.norm(ex) - 1) > 1e-6 or abs(np.linalg.norm(ey) - 1) > 1e-6:
            raise BoardsFileError(f"{where}: ex and ey must be unit vectors")
        if abs(float(ex @ ey)) > 1e-6:
            raise BoardsFileError(f"{where}: ex and ey must be perpendicular")
        faces = b.get("faces", 1)
        if faces not in (1, 2) or isinstance(faces, bool):
            raise BoardsFileError(f"{where}.faces: expected 1 or 2, got {faces!r}")
        out[bname] = Board(
            bname,
            corners[0],
            corners[1],
            square,
            origin,
            (float(ex[0]), float(ex[1]), float(ex[2])),
            (float(ey[0]), float(ey[1]), float(ey[2])),
            faces,
        )
    return out


@dataclass(frozen=True, slots=True, eq=False)
class BoardView:
    """The corners found in one image: pixels (nx ny, 2) on the PIXY grid in the detector's
    order; `placed` when the board stood at its BOARDS.json place; `source` names the image."""

    board: str
    placed: bool
    pixels: FloatArray
    source: str
    first_black: bool | None = None  # whether the square outside the first corner looked black


@dataclass(frozen=True, slots=True, eq=False)
class ImagesCalibration:
    """One camera's result: intrinsics, the fit's RMS (px), each view's RMS, the placed boards'
    pixels in their world point order, and warnings."""

    camera_id: int
    image_size: tuple[int, int]
    intrinsics: Intrinsics
    rms_px: float
    view_rms_px: dict[str, float]
    placed_pixels: dict[str, FloatArray]
    camera: CameraModel | None
    warnings: tuple[str, ...] = field(default=())


def _focal_start(views: list[tuple[Board, FloatArray]], size: tuple[int, int]) -> float:
    """f (px) from the homographies of planar views: h1.h2 = 0 and |h1| = |h2| in K^-1 H with
    K = diag(f, f, 1) about the image centre (Zhang), least squares in 1/f^2."""
    c = np.array([(size[0] - 1) / 2.0, (size[1] - 1) / 2.0])
    num = den = 0.0
    for board, pix in views:
        H = _homography(board.plane_points()[:, :2], pix - c)
        h1, h2 = H[:, 0], H[:, 1]
        for a, b in (
            (h1[0] * h2[0] + h1[1] * h2[1], h1[2] * h2[2]),
            (h1[0] ** 2 + h1[1] ** 2 - h2[0] ** 2 - h2[1] ** 2, h1[2] ** 2 - h2[2] ** 2),
        ):
            num += a * b
            den += a * a
    nominal = (size[0] / 2.0) / math.tan(math.radians(PIXY_HFOV_DEG) / 2.0)
    if den <= 0 or -num / den <= 0:
        return nominal
    f = 1.0 / math.sqrt(-num / den)
    return f if 0.3 * nominal < f < 3.0 * nominal else nominal


def _pack(cam: CameraModel) -> FloatArray:
    return np.concatenate([Rotation.from_matrix(cam.R).as_rotvec(), cam.t])


def _resolve_orders(
    who: str, base: CameraModel, placed: list[tuple[Board, BoardView]]
) -> list[NDArray[np.intp]]:
    """For each placed view, the corner order (see module note) that matches the colour of
    the square outside the first corner, puts the camera in front of a one-sided board, and
    whose planar poses agree best across the boards (smallest spread of camera centres)."""
    options: list[list[tuple[NDArray[np.intp], FloatArray]]] = []
    for board, view in placed:
        world = board.world_points()
        xn = base.undistort(view.pixels)
        normal = np.cross(board.ex, board.ey)
        opts = []
        for order in board.orders():
            # detector corner k is board point order[k]
            if (
                view.first_black is not None
                and board.outer_square_black(int(order[0])) != view.first_black
            ):
                continue
            R, t = planar_pose(world[order], xn)
            centre = -R.T @ t
            if board.faces == 1 and float((centre - np.array(board.origin)) @ normal) <= 0:
                continue
            opts.append((order, centre))
        if not opts:
            raise CalibrationError(
                f"{who}: {view.source}: no corner order of board {board.name!r} fits its "
                "colours and printed face"
            )
        options.append(opts)
    best: tuple[float, list[NDArray[np.intp]]] | None = None
    for combo in np.ndindex(*(len(o) for o in options)):
        centres = np.array([options[v][c][1] for v, c in enumerate(combo)])
        spread = float(np.sum((centres - centres.mean(axis=0)) ** 2))
        if best is None or spread < best[0]:
            best = (spread, [options[v][c][0] for v, c in enumerate(combo)])
    assert best is not None
    return best[1]


def calibrate_from_views(
    camera_id: int,
    views: list[BoardView],
    boards: dict[str, Board],
    image_size: tuple[int, int] = PIXY_IMAGE_SIZE,
) -> ImagesCalibration:
    """Intrinsics and distortion of one camera from its board views (module note, steps 1-3).

    Raises CalibrationError naming the camera when the views cannot determine it: an unknown
    board, a view with the wrong number of corners, fewer than two placed boards."""
    who = f"camera {camera_id}"
    for v in views:
        if v.board not in boards:
            raise CalibrationError(f"{who}: {v.source}: no board named {v.board!r} in BOARDS.json")
        b = boards[v.board]
        if v.pixels.shape != (b.nx * b.ny, 2):
            raise CalibrationError(
                f"{who}: {v.source}: {len(v.pixels)} corners but board {v.board!r} has {b.nx * b.ny}"
            )
    placed_views = [(boards[v.board], v) for v in views if v.placed]
    placed = [(b, v.pixels) for b, v in placed_views]
    hand = [(boards[v.board], v.pixels) for v in views if not v.placed]
    if len({b.name for b, _ in placed}) < 2:
        raise CalibrationError(
            f"{who}: images of at least two placed boards are needed (the corner order of a "
            f"chessboard is ambiguous, and one plane does not fix the pose with the intrinsics), "
            f"got {len(placed)}"
        )
    f0 = _focal_start(hand, image_size) if hand else _focal_start([], image_size)
    c0 = ((image_size[0] - 1) / 2.0, (image_size[1] - 1) / 2.0)
    base = CameraModel((f0, f0), c0, 0.0, (0.0,) * 5, np.eye(3), np.zeros(3), image_size)
    orders = _resolve_orders(who, base, placed_views)
    world = np.vstack([b.world_points()[o] for (b, _), o in zip(placed, orders, strict=True)])
    wpix = np.vstack([p for _, p in placed])
    R0, t0 = planar_pose(world[: len(placed[0][1])], base.undistort(placed[0][1]))
    starts = [_pack(base.with_extrinsics(R0, t0))]
    for b, pix in hand:
        R, t = planar_pose(b.plane_points(), base.undistort(pix))
        starts.append(_pack(base.with_extrinsics(R, t)))
    p0 = np.concatenate([[f0, f0, c0[0], c0[1], 0.0, 0.0, 0.0, 0.0], *starts])
    groups = [(world, wpix)] + [(b.plane_points(), pix) for b, pix in hand]

    def cameras(p: FloatArray) -> list[CameraModel]:
        out = []
        for k in range(len(groups)):
            q = p[8 + 6 * k : 14 + 6 * k]
            out.append(
                CameraModel(
                    (p[0], p[1]),
                    (p[2], p[3]),
                    0.0,
                    (p[4], p[5], p[6], p[7], 0.0),
                    Rotation.from_rotvec(q[:3]).as_matrix(),
                    q[3:],
                    image_size,
                )
            )
        return out

    def residuals(p: FloatArray) -> FloatArray:
        if p[0] <= 0 or p[1] <= 0:
            return np.full(sum(2 * len(g[0]) for g in groups), 1e3)
        return np.concatenate(
            [(c.project(X) - x).reshape(-1) for c, (X, x) in zip(cameras(p), groups, strict=True)]
        )

    sol = scipy.optimize.least_squares(residuals, p0, method="lm", x_scale="jac")
    cams = cameras(sol.x)
    cam = cams[0]
    intr = Intrinsics(cam.fc, cam.cc, 0.0, cam.kc)
    view_rms = {}
    vi = 0
    placed_pix: dict[str, FloatArray] = {}
    offsets = 0
    for v in views:
        if v.placed:
            b = boards[v.board]
            n = b.nx * b.ny
            o = orders[vi]
            vi += 1
            view_rms[v.source] = reprojection_rms_px(cam, world[offsets : offsets + n], v.pixels)
            offsets += n
            ordered = np.empty_like(v.pixels)
            ordered[o] = v.pixels  # detector corner k is board point o[k]
            placed_pix[v.board] = ordered
    for (b, pix), c, v in zip(hand, cams[1:], [v for v in views if not v.placed], strict=True):
        view_rms[v.source] = reprojection_rms_px(c, b.plane_points(), pix)
    rms = float(np.sqrt(np.mean(sol.fun.reshape(-1, 2) ** 2) * 2))
    typical = float(np.median(list(view_rms.values())))
    bad = {
        v.source
        for v in views
        if not v.placed and view_rms[v.source] > max(OUTLIER_VIEW_PX, OUTLIER_VIEW_FACTOR * typical)
    }
    if bad:  # a misdetected hand-held frame: fit again without it, once
        again = calibrate_from_views(
            camera_id, [v for v in views if v.source not in bad], boards, image_size
        )
        dropped = tuple(
            f"{src}: left out, its corners fit {view_rms[src]:.2f} px (the others "
            f"{typical:.2f} px): probably misdetected"
            for src in sorted(bad)
        )
        return dataclasses.replace(again, warnings=dropped + again.warnings)
    warnings = []
    if not hand:
        warnings.append("no hand-held views: intrinsics and distortion from the placed boards only")
    if rms > 1.0:
        warnings.append(f"reprojection RMS {rms:.2f} px is above 1 px")
    return ImagesCalibration(
        camera_id, image_size, intr, rms, view_rms, placed_pix, cam, tuple(warnings)
    )


def observations_document(
    results: list[ImagesCalibration], boards: dict[str, Board]
) -> dict[str, Any]:
    """OBS.json (docs/cameras.md) of the cameras' placed boards, with their intrinsics."""
    used = sorted({b for r in results for b in r.placed_pixels})
    return {
        "boards": [{"name": n, "points": boards[n].world_points().tolist()} for n in used],
        "cameras": [
            {
                "id": r.camera_id,
                "image_size": list(r.image_size),
                "intrinsics": {
                    "fc": list(r.intrinsics.fc),
                    "cc": list(r.intrinsics.cc),
                    "alpha_c": r.intrinsics.alpha_c,
                    "kc": list(r.intrinsics.kc),
                },
                "observations": [
                    {"board": n, "pixels": px.tolist()} for n, px in sorted(r.placed_pixels.items())
                ],
            }
            for r in sorted(results, key=lambda r: r.camera_id)
        ],
    }
