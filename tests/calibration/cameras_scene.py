"""Synthetic calibration scenes: PIXY cameras (320 x 200, 60 deg) and two boards."""

from __future__ import annotations

import numpy as np

from gateway.calibration.cameras import CameraObservations, Intrinsics
from gateway.geometry.camera import CameraModel

SIZE = (320, 200)
F = 160.0 / np.tan(np.radians(30.0))


def look_at(center: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ center


def grid(nx: int, ny: int, step: float) -> np.ndarray:
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1).reshape(-1, 2)
    return g * step


def boards(scale: float = 1.0) -> dict[str, np.ndarray]:
    """Two boards at the room centre: A on the floor, B on a 0.8 m table beside it."""
    a = grid(9, 7, 0.15 * scale)
    b = grid(7, 5, 0.12 * scale)
    return {
        "A": np.column_stack([2.4 + a[:, 0], 1.9 + a[:, 1], np.zeros(len(a))]),
        "B": np.column_stack([2.6 + b[:, 0], 2.3 + b[:, 1], np.full(len(b), 0.8)]),
    }


def camera(center: tuple[float, float, float], kc: tuple[float, ...]) -> CameraModel:
    R, t = look_at(np.array(center), np.array([3.0, 2.4, 0.3]))
    return CameraModel((F, F * 1.01), (161.0, 99.0), 0.0, kc, R, t, SIZE)  # type: ignore[arg-type]


ROOM_CAMERAS = {
    1: camera((0.1, 0.1, 2.6), (-0.21, 0.05, 0.001, -0.0008, 0.0)),
    2: camera((5.9, 0.1, 2.5), (-0.18, 0.03, -0.0005, 0.0011, 0.0)),
    3: camera((5.9, 4.9, 2.6), (-0.25, 0.07, 0.0007, 0.0004, 0.0)),
    4: camera((0.1, 4.9, 2.4), (-0.2, 0.04, -0.001, -0.0006, 0.0)),
}


def intrinsics_of(cam: CameraModel) -> Intrinsics:
    return Intrinsics(cam.fc, cam.cc, cam.alpha_c, cam.kc)


def observe(
    cid: int,
    cam: CameraModel,
    board_points: dict[str, np.ndarray],
    rng: np.random.Generator | None = None,
    noise_px: float = 0.0,
    with_intrinsics: bool = True,
) -> CameraObservations:
    """The board points inside the image, with Gaussian pixel noise (std per coordinate)."""
    world, pixels, names = [], [], []
    for name, pts in board_points.items():
        pix = cam.project(pts)
        inside = (pix[:, 0] >= 0) & (pix[:, 0] < SIZE[0]) & (pix[:, 1] >= 0) & (pix[:, 1] < SIZE[1])
        world.append(pts[inside])
        pixels.append(pix[inside])
        names += [name] * int(inside.sum())
    px = np.vstack(pixels)
    if rng is not None:
        px = px + rng.normal(0.0, noise_px, px.shape)
    return CameraObservations(
        camera_id=cid,
        image_size=SIZE,
        world=np.vstack(world),
        pixels=px,
        boards=tuple(names),
        intrinsics=intrinsics_of(cam) if with_intrinsics else None,
    )
