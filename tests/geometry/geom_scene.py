"""Synthetic cameras and scenes for the geometry tests (PIXY-like: 320 x 200, ~60 deg)."""

from __future__ import annotations

import numpy as np

from gateway.geometry.camera import CameraModel

PIXY_SIZE = (320, 200)
PIXY_F = 160.0 / np.tan(np.radians(30.0))  # 60 degree horizontal field of view


def look_at(center: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World->camera R, t for a camera at `center` looking at `target`, image y down."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def random_camera(rng: np.random.Generator, target: np.ndarray, skew: bool = False) -> CameraModel:
    direction = rng.normal(size=3)
    direction[2] = abs(direction[2]) + 0.3
    center = target + 3.0 * direction / np.linalg.norm(direction)
    R, t = look_at(center, target + rng.normal(0, 0.2, 3))
    f = PIXY_F * rng.uniform(0.9, 1.1)
    return CameraModel(
        fc=(f, f * rng.uniform(0.98, 1.02)),
        cc=(160 + rng.normal(0, 4), 100 + rng.normal(0, 4)),
        alpha_c=rng.uniform(-0.01, 0.01) if skew else 0.0,
        kc=(
            rng.uniform(-0.3, 0.1),
            rng.uniform(-0.1, 0.1),
            rng.uniform(-0.002, 0.002),
            rng.uniform(-0.002, 0.002),
            rng.uniform(-0.03, 0.03),
        ),
        R=R,
        t=t,
        image_size=PIXY_SIZE,
    )


def room_cameras(distortion: bool = True) -> list[CameraModel]:
    """Four PIXY cameras in the corners of a 6 x 5 m room, 2.6 m up, looking at the centre."""
    target = np.array([3.0, 2.5, 0.4])
    kcs = [
        (-0.21, 0.05, 0.001, -0.0008, 0.0),
        (-0.18, 0.03, -0.0005, 0.0011, 0.0),
        (-0.25, 0.07, 0.0007, 0.0004, 0.0),
        (-0.2, 0.04, -0.001, -0.0006, 0.0),
    ]
    cams = []
    for (cx, cy), kc in zip([(0.1, 0.1), (5.9, 0.1), (5.9, 4.9), (0.1, 4.9)], kcs, strict=True):
        R, t = look_at(np.array([cx, cy, 2.6]), target)
        cams.append(
            CameraModel(
                fc=(PIXY_F, PIXY_F * 1.01),
                cc=(161.0, 99.0),
                alpha_c=0.0,
                kc=kc if distortion else (0.0, 0.0, 0.0, 0.0, 0.0),
                R=R,
                t=t,
                image_size=PIXY_SIZE,
            )
        )
    return cams


def points_in_room(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform([2.0, 1.5, 0.2], [4.0, 3.5, 0.9], size=(n, 3))
