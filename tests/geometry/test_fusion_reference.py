"""The fast fusion (batched camera model, Newton undistortion, batched LM, incremental track
window) against the straightforward reference it replaced (fusion_reference.py): every
method's positions within 0.01 mm, on synthetic views with outliers and missing views and on
the groups of a small emulated paper-room1 capture replayed through the whole pipeline."""

from __future__ import annotations

from pathlib import Path

import fusion_reference as ref
import numpy as np
import pytest
from geom_scene import points_in_room, random_camera, room_cameras

import gateway.core.fusion as fusion_module
import gateway.geometry.triangulation as triangulation
from gateway.calibration.camera_files import load_cameras
from gateway.cli import main
from gateway.core.events import PoseEstimated
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.geometry.camera import CameraArray, CameraModel
from gateway.geometry.triangulation import METHODS, Method, triangulate_points
from gateway.io.capture import read_capture
from gateway.io.replay import CaptureFeeder

TOL_M = 1e-5  # 0.01 mm


def _noisy_views(seed: int, n: int) -> tuple[list[CameraModel], np.ndarray]:
    rng = np.random.default_rng(seed)
    cams = room_cameras()
    X = points_in_room(rng, n)
    pix = np.stack([c.project(X) for c in cams]) + rng.normal(0, 0.8, (len(cams), n, 2))
    pix[0, : n // 5] += rng.normal(0, 25.0, (n // 5, 2))  # outliers in one view
    pix[1, n // 5 : n // 3] = np.nan  # missing views
    pix[2, n // 4 : n // 3 + 5] = np.nan
    pix[3, n - 10 :] = np.nan
    pix[2, n - 5 :] = np.nan  # a few points in one view only
    pix[1, n - 3 :] = np.nan
    return cams, pix


@pytest.mark.parametrize("method", METHODS)
def test_batched_methods_match_the_reference_within_0_01_mm(method: Method) -> None:
    cams, pix = _noisy_views(5, 240)
    new = triangulate_points(pix, cams, method)
    old = ref.triangulate_points(pix, cams, method)
    assert np.array_equal(np.isnan(new.positions), np.isnan(old.positions))
    assert np.array_equal(new.views_used, old.views_used)
    ok = np.all(np.isfinite(old.positions), axis=1)
    assert ok.sum() > 200
    assert np.max(np.abs(new.positions[ok] - old.positions[ok])) <= TOL_M
    assert np.allclose(new.reproj_rms_px[ok], old.reproj_rms_px[ok], rtol=1e-6, atol=1e-6)
    assert np.allclose(new.covariance[ok], old.covariance[ok], rtol=1e-6, atol=1e-12)


def test_newton_undistortion_matches_the_fixed_point_reference() -> None:
    rng = np.random.default_rng(2)
    target = np.array([3.0, 2.5, 0.5])
    cams = [random_camera(rng, target, skew=True) for _ in range(6)]
    u, v = np.meshgrid(np.linspace(0, 319, 33), np.linspace(0, 199, 21))
    pixels = np.column_stack([u.ravel(), v.ravel()])
    stacked = CameraArray(cams).undistort(np.broadcast_to(pixels, (6, len(pixels), 2)))
    converged = 0
    for k, cam in enumerate(cams):
        old = ref.undistort(cam, pixels)
        # where the model folds over (the corners of the strongest random lenses) neither
        # iteration converges (module note of camera.py): compare where the reference did
        ok = np.max(np.abs(cam.distort(old) - cam.pixels_to_distorted(pixels)), axis=1) < 1e-12
        converged += ok.sum()
        assert np.max(np.abs(cam.undistort(pixels)[ok] - old[ok])) < 1e-9
        assert np.max(np.abs(stacked[k][ok] - old[ok])) < 1e-9
    assert converged > 0.99 * 6 * len(pixels)


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("fusion_ref")
    files = {"cap": d / "run.wcap", "obs": d / "obs.json"}
    files |= {"refined": d / "refined.json", "paper": d / "paper.json"}
    args = ["emulate", "--scenario", "paper-room1", "--fast", "--duration", "40", "--seed", "7"]
    args += [
        "--sync",
        "fine",
        "--capture",
        str(files["cap"]),
        "--calibration-obs",
        str(files["obs"]),
    ]
    assert main(args) == 0
    for how in ("refined", "paper"):
        out = ["--out", str(files[how]), "--method", how]
        assert main(["calibrate", "cameras", str(files["obs"]), *out]) == 0
    return files


def _poses(files: dict[str, Path], cameras: str, method: Method) -> list[PoseEstimated]:
    config = PipelineConfig.for_mode(
        "fine", generate_beacons=False, cameras=load_cameras(files[cameras]), method=method
    )
    events = CaptureFeeder(Pipeline(config), 2).replay(read_capture(files["cap"]).records)
    return [e for e in events if isinstance(e, PoseEstimated)]


@pytest.mark.parametrize(
    ("cameras", "method"),
    [("refined", m) for m in METHODS] + [("paper", m) for m in ("ls", "rls", "ta", "taa")],
)
def test_replayed_poses_match_the_reference_within_0_01_mm(
    capture: dict[str, Path], monkeypatch: pytest.MonkeyPatch, cameras: str, method: Method
) -> None:
    new = _poses(capture, cameras, method)
    monkeypatch.setattr(triangulation, "triangulate_points", ref.triangulate_points)
    monkeypatch.setattr(fusion_module, "triangulate_views", ref.triangulate_views)
    monkeypatch.setattr(fusion_module, "_Track", ref.Track)
    old = _poses(capture, cameras, method)
    assert len(old) >= 40
    assert [(p.robot, p.index, p.views, p.accepted) for p in new] == [
        (p.robot, p.index, p.views, p.accepted) for p in old
    ]
    pos = np.array([[p.position, p.tracked] for p in new]) - [[p.position, p.tracked] for p in old]
    assert np.max(np.abs(pos)) <= TOL_M
