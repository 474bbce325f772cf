"""`calibrate cameras ... --figure room.png`: the figure is written, and the field of view it
draws is the image's: points along each edge ray project, with OpenCV, onto the middle of
that image edge."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from report_rooms import Room

from gateway.calibration.camera_files import load_cameras
from gateway.cli import main
from gateway.report.calibration import edge_rays


def test_calibrate_cameras_draws_the_room(room1: Room, tmp_path: Path) -> None:
    cams, fig = tmp_path / "cams.json", tmp_path / "room.png"
    assert (
        main(["calibrate", "cameras", str(room1.obs), "--out", str(cams), "--figure", str(fig)])
        == 0
    )
    data = fig.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    # The cameras file is what it is without --figure.
    plain = tmp_path / "plain.json"
    assert main(["calibrate", "cameras", str(room1.obs), "--out", str(plain)]) == 0
    assert json.loads(plain.read_text()) == json.loads(cams.read_text())


def test_edge_rays_bound_the_image(room1: Room) -> None:
    for cam in load_cameras(room1.cameras).values():
        assert cam.image_size is not None
        w, h = cam.image_size
        rays = edge_rays(cam, (w, h))
        pts = cam.center + 2.0 * rays
        rvec, _ = cv2.Rodrigues(np.asarray(cam.R))
        px, _ = cv2.projectPoints(pts, rvec, np.asarray(cam.t), cam.K, np.asarray(cam.kc))
        want = np.array([[0, h / 2], [w, h / 2], [w / 2, 0], [w / 2, h]])
        assert np.allclose(px.reshape(-1, 2), want, atol=1e-3)
        # The viewing direction lies between the left and right rays.
        d = cam.viewing_direction
        assert np.dot(np.cross(rays[0], d), np.cross(d, rays[1])) > 0
