"""Camera calibration from two boards: the paper's eq. 5-11 and our refined method."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from cameras_scene import ROOM_CAMERAS, SIZE, F, boards, camera, observe

from gateway.calibration.cameras import (
    CalibrationError,
    CameraObservations,
    calibrate_camera,
    calibrate_cameras,
    planar_pose,
    projection_matrix_ls,
)

BOARDS = boards()


def test_eq_5_to_11_recover_the_normalized_projection_matrix_exactly() -> None:
    for cid, cam in ROOM_CAMERAS.items():
        obs = observe(cid, cam, BOARDS)
        M = projection_matrix_ls(obs.world, cam.undistort(obs.pixels))
        assert M[2, 3] == 1.0
        assert np.allclose(M, cam.M, atol=1e-9, rtol=0)
        cal = calibrate_camera(obs, "paper")
        assert np.allclose(cal.center, cam.center, atol=1e-9)
        assert cal.rms_px < 1e-6


def test_paper_method_without_intrinsics_recovers_the_pixel_projection() -> None:
    cam = camera((0.1, 0.1, 2.6), (0.0,) * 5)
    obs = observe(1, cam, BOARDS, with_intrinsics=False)
    cal = calibrate_camera(obs, "paper")
    assert np.allclose(cal.camera.P / cal.camera.P[2, 3], cam.P / cam.P[2, 3], atol=1e-9)
    assert np.allclose(cal.camera.K, cam.K, atol=1e-6)
    assert np.allclose(cal.center, cam.center, atol=1e-9)


def test_refined_recovers_every_parameter_from_noise_free_boards() -> None:
    """Without intrinsics: fc, cc, (k1, k2, p1, p2) and the pose, from a close camera."""
    cam = camera((1.2, 0.6, 2.0), (-0.22, 0.06, 0.0012, -0.0009, 0.0))
    obs = observe(1, cam, boards(scale=1.3), with_intrinsics=False)
    cal = calibrate_camera(obs)
    assert np.allclose(cal.camera.fc, cam.fc, atol=1e-6)
    assert np.allclose(cal.camera.cc, cam.cc, atol=1e-6)
    assert np.allclose(cal.camera.kc, cam.kc, atol=1e-8)
    assert np.allclose(cal.center, cam.center, atol=1e-8)
    assert cal.rms_px < 1e-6
    assert cal.warnings == ()


@pytest.mark.parametrize("seed", range(3))
def test_centres_as_good_as_solvepnp_with_0_2_px_noise(seed: int) -> None:
    """Must hold 2: centre error within 1.5 x solvePnP's (given the true intrinsics) on the
    same observations, reprojection RMS within 0.3 px."""
    rng = np.random.default_rng(seed)
    for cid, cam in ROOM_CAMERAS.items():
        obs = observe(cid, cam, BOARDS, rng, noise_px=0.2)
        cal = calibrate_camera(obs)
        ok, rvec, tvec = cv2.solvePnP(obs.world, obs.pixels, cam.K, cam.dist_coeffs)
        assert ok
        R, _ = cv2.Rodrigues(rvec)
        err_pnp = np.linalg.norm(-R.T @ tvec[:, 0] - cam.center)
        err_ours = np.linalg.norm(cal.center - cam.center)
        assert err_ours <= 1.5 * err_pnp
        injected = np.sqrt(np.mean(np.sum((obs.pixels - cam.project(obs.world)) ** 2, axis=1)))
        assert cal.rms_px <= 0.3
        assert cal.rms_px <= injected  # the fit is at least as good as the truth
        assert cal.world_error_mm < 10.0


def test_paper_method_is_worse_than_refined_under_noise() -> None:
    rng = np.random.default_rng(5)
    errs: dict[str, list[float]] = {"paper": [], "refined": []}
    for cid, cam in ROOM_CAMERAS.items():
        obs = observe(cid, cam, BOARDS, rng, noise_px=0.5)
        for method in errs:
            cal = calibrate_camera(obs, method)  # type: ignore[arg-type]
            errs[method].append(float(np.linalg.norm(cal.center - cam.center)))
    assert np.mean(errs["refined"]) < np.mean(errs["paper"])


def test_full_estimation_from_distant_boards_warns_that_it_is_poorly_constrained() -> None:
    rng = np.random.default_rng(6)
    cam = ROOM_CAMERAS[1]
    cal = calibrate_camera(observe(1, cam, BOARDS, rng, 0.2, with_intrinsics=False))
    assert any("cover" in w for w in cal.warnings)
    assert any("centre uncertain" in w for w in cal.warnings)
    assert cal.rms_px <= 0.3


def test_report_has_viewing_direction_and_point_count() -> None:
    cals = calibrate_cameras([observe(c, cam, BOARDS) for c, cam in ROOM_CAMERAS.items()])
    assert sorted(cals) == [1, 2, 3, 4]
    for cid, cal in cals.items():
        cam = ROOM_CAMERAS[cid]
        assert np.allclose(cal.viewing_direction, cam.viewing_direction, atol=1e-9)
        assert cal.n_points == 98
        assert cal.boards == ("A", "B")
        assert cal.world_error_mm < 1e-6


def test_one_board_only_is_an_error_naming_the_camera_when_m_must_be_estimated() -> None:
    """The paper's M (11 unknowns) and the intrinsics need two planes; a pose does not."""
    obs = observe(7, ROOM_CAMERAS[1], {"A": BOARDS["A"]})
    with pytest.raises(CalibrationError, match=r"camera 7: .*one plane"):
        calibrate_camera(obs, "paper")
    no_intrinsics = observe(7, ROOM_CAMERAS[1], {"A": BOARDS["A"]}, with_intrinsics=False)
    with pytest.raises(CalibrationError, match=r"camera 7: .*one plane"):
        calibrate_camera(no_intrinsics)


@pytest.mark.parametrize("board", ["A", "B"])
def test_one_board_with_known_intrinsics_gives_the_pose_and_a_warning(board: str) -> None:
    for cid, cam in ROOM_CAMERAS.items():
        cal = calibrate_camera(observe(cid, cam, {board: BOARDS[board]}))
        assert np.allclose(cal.center, cam.center, atol=1e-8)
        assert np.allclose(cal.camera.R, cam.R, atol=1e-9)
        assert any("only one board" in w for w in cal.warnings)


def test_planar_pose_is_exact_on_noise_free_points() -> None:
    for cid, cam in ROOM_CAMERAS.items():
        obs = observe(cid, cam, {"B": BOARDS["B"]})
        R, t = planar_pose(obs.world, cam.undistort(obs.pixels))
        assert np.allclose(R, cam.R, atol=1e-9)
        assert np.allclose(t, cam.t, atol=1e-9)


def test_a_few_points_of_a_second_board_do_not_flip_the_pose() -> None:
    """Most points on one board and 5 nearly collinear points of the other: the linear M
    is ill-conditioned there (the emulator's rooms produced a mirrored camera from it);
    the planar start keeps the fit right."""
    rng = np.random.default_rng(11)
    for cid, cam in ROOM_CAMERAS.items():
        full = observe(cid, cam, BOARDS, rng, noise_px=0.4)
        names = np.array(full.boards)
        keep = np.flatnonzero(names == "B").tolist() + np.flatnonzero(names == "A")[:5].tolist()
        obs = CameraObservations(
            cid,
            full.image_size,
            full.world[keep],
            full.pixels[keep],
            tuple(names[keep]),
            full.intrinsics,
        )
        cal = calibrate_camera(obs)
        ok, rvec, tvec = cv2.solvePnP(obs.world, obs.pixels, cam.K, cam.dist_coeffs)
        assert ok
        R, _ = cv2.Rodrigues(rvec)
        err_pnp = np.linalg.norm(-R.T @ tvec[:, 0] - cam.center)
        assert np.linalg.norm(cal.center - cam.center) <= 1.5 * err_pnp
        assert cal.rms_px < 0.6


def test_too_few_points_is_an_error_naming_the_camera() -> None:
    obs = CameraObservations(3, SIZE, BOARDS["A"][:5], np.zeros((5, 2)), ("A",) * 5)
    with pytest.raises(CalibrationError, match="camera 3: 5 board points"):
        calibrate_camera(obs)


def test_pixy_focal_length_matches_60_degrees() -> None:
    assert 2 * np.degrees(np.arctan(160 / F)) == pytest.approx(60.0)


def test_the_papers_camera_keeps_the_least_squares_m_as_it_is() -> None:
    """Under noise, M of eq. 7 is no rigid pose: the camera carries it exactly (M ~ Kn [R|t])."""
    rng = np.random.default_rng(8)
    for cid, cam in ROOM_CAMERAS.items():
        obs = observe(cid, cam, BOARDS, rng, noise_px=0.5)
        M = projection_matrix_ls(obs.world, cam.undistort(obs.pixels))
        cal = calibrate_camera(obs, "paper")
        assert cal.camera.Kn is not None
        assert np.allclose(cal.camera.M, M, atol=1e-9, rtol=0)
        h = np.hstack([obs.world, np.ones((len(obs.world), 1))]) @ M.T
        pix = cam.normalized_to_pixels(h[:, :2] / h[:, 2:])
        rms = float(np.sqrt(np.mean(np.sum((pix - obs.pixels) ** 2, axis=1))))
        assert cal.rms_px == pytest.approx(rms, rel=1e-9)


def test_a_papers_m_far_from_a_rigid_camera_is_flagged() -> None:
    rng = np.random.default_rng(9)
    cam = ROOM_CAMERAS[1]
    far = observe(1, cam, boards(scale=0.3), rng, noise_px=0.5)  # small boards: M ill-posed
    cal = calibrate_camera(far, "paper")
    assert cal.camera.Kn is not None
    assert any("far from a rigid camera" in w for w in cal.warnings)
    near = calibrate_camera(observe(1, cam, BOARDS), "paper")  # noise-free: M is exact
    assert not any("rigid" in w for w in near.warnings)
