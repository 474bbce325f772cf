"""The camera model against OpenCV: projection, undistortion, decomposition."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from geom_scene import PIXY_SIZE, random_camera

from gateway.geometry.camera import CameraModel, decompose_projection_matrix

TARGET = np.array([0.0, 0.0, 0.5])
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-15)


def _points_in_view(rng: np.random.Generator, cam: CameraModel, n: int) -> np.ndarray:
    """World points whose pixels fall inside the PIXY image (where the model is used)."""
    X = TARGET + rng.uniform(-1.0, 1.0, size=(20 * n, 3))
    pix = cam.project(X)
    inside = (
        (cam.depth(X) > 0.3)
        & (pix[:, 0] >= 0)
        & (pix[:, 0] < PIXY_SIZE[0])
        & (pix[:, 1] >= 0)
        & (pix[:, 1] < PIXY_SIZE[1])
    )
    points: np.ndarray = X[inside][:n]
    return points


@pytest.mark.parametrize("seed", range(10))
def test_project_agrees_with_cv2_project_points(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cam = random_camera(rng, TARGET)
    X = _points_in_view(rng, cam, 300)
    assert len(X) == 300
    rvec, _ = cv2.Rodrigues(cam.R)
    ref, _ = cv2.projectPoints(X, rvec, cam.t, cam.K, cam.dist_coeffs)
    assert np.max(np.abs(cam.project(X) - ref[:, 0])) < 1e-6


@pytest.mark.parametrize("seed", range(10))
def test_undistort_agrees_with_cv2_undistort_points(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    cam = random_camera(rng, TARGET)
    pix = np.column_stack([rng.uniform(0, 320, 500), rng.uniform(0, 200, 500)])
    ref = cv2.undistortPoints(
        pix.reshape(-1, 1, 2), cam.K, cam.dist_coeffs, criteria=UNDISTORT_CRITERIA
    )
    assert np.max(np.abs(cam.undistort(pix) - ref[:, 0])) < 1e-6


def test_undistort_inverts_project_with_skew() -> None:
    rng = np.random.default_rng(7)
    cam = random_camera(rng, TARGET, skew=True)
    assert cam.alpha_c != 0.0
    X = _points_in_view(rng, cam, 200)
    Xc = cam.world_to_camera(X)
    assert np.max(np.abs(cam.undistort(cam.project(X)) - Xc[:, :2] / Xc[:, 2:])) < 1e-10


def test_eq_4_with_skew_by_hand() -> None:
    cam = CameraModel(
        (300.0, 290.0),
        (150.0, 95.0),
        0.02,
        (0.1, -0.05, 0.001, 0.002, 0.01),
        np.eye(3),
        np.zeros(3),
    )
    x, y = 0.2, -0.1
    r2 = x * x + y * y
    radial = 1 + 0.1 * r2 - 0.05 * r2**2 + 0.01 * r2**3
    xd = radial * x + 2 * 0.001 * x * y + 0.002 * (r2 + 2 * x * x)
    yd = radial * y + 0.001 * (r2 + 2 * y * y) + 2 * 0.002 * x * y
    expected = (300.0 * (xd + 0.02 * yd) + 150.0, 290.0 * yd + 95.0)
    assert cam.project([[x * 2.0, y * 2.0, 2.0]])[0] == pytest.approx(expected, abs=1e-12)


def test_project_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(3)
    cam = random_camera(rng, TARGET, skew=True)
    X = _points_in_view(rng, cam, 50)
    _, J = cam.project_with_jacobian(X)
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        num = (cam.project(X + e) - cam.project(X - e)) / (2 * h)
        assert np.max(np.abs(J[:, :, i] - num)) < 1e-4


def test_from_projection_matrix_recovers_camera_at_any_scale_and_sign() -> None:
    rng = np.random.default_rng(11)
    cam = random_camera(rng, TARGET, skew=True)
    for scale in (1.0, -3.7, 1e-3):
        back = CameraModel.from_projection_matrix(scale * cam.P, kc=cam.kc)
        assert np.allclose(back.K, cam.K, atol=1e-9)
        assert np.allclose(back.R, cam.R, atol=1e-12)
        assert np.allclose(back.t, cam.t, atol=1e-12)
        assert back.kc == cam.kc


def test_decomposition_agrees_with_cv2() -> None:
    rng = np.random.default_rng(12)
    cam = random_camera(rng, TARGET)
    K, R, t = decompose_projection_matrix(cam.P)
    K_cv, R_cv, C_cv, *_ = cv2.decomposeProjectionMatrix(cam.P)
    assert np.allclose(K, K_cv / K_cv[2, 2], atol=1e-9)
    assert np.allclose(R, R_cv, atol=1e-12)
    assert np.allclose(-R.T @ t, C_cv[:3, 0] / C_cv[3, 0], atol=1e-12)


def test_normalized_projection_matrix_has_m34_one_and_maps_to_normalized() -> None:
    rng = np.random.default_rng(13)
    cam = random_camera(rng, TARGET)
    X = _points_in_view(rng, cam, 20)
    M = cam.M
    assert M[2, 3] == 1.0
    h = np.hstack([X, np.ones((20, 1))]) @ M.T
    Xc = cam.world_to_camera(X)
    assert np.allclose(h[:, :2] / h[:, 2:], Xc[:, :2] / Xc[:, 2:], atol=1e-13)


def test_rays_pass_through_the_points() -> None:
    rng = np.random.default_rng(14)
    cam = random_camera(rng, TARGET)
    X = _points_in_view(rng, cam, 100)
    d = cam.rays(cam.project(X))
    off = X - cam.center
    assert np.max(np.linalg.norm(np.cross(off, d), axis=1)) < 1e-9


def test_rejects_a_matrix_that_is_not_a_rotation() -> None:
    with pytest.raises(ValueError, match="rotation"):
        CameraModel(
            (300.0, 300.0), (160.0, 100.0), 0.0, (0.0,) * 5, np.diag([1.0, 1.0, -1.0]), np.zeros(3)
        )


def test_looking_at_puts_the_target_on_the_principal_point_with_the_image_upright() -> None:
    center, target = np.array([0.15, 4.35, 2.3]), np.array([1.8, 2.25, 0.7])
    cam = CameraModel.looking_at(
        center, target, (277.0, 279.0), (161.0, 99.0), (-0.2, 0.05, 0, 0, 0)
    )
    assert np.allclose(cam.center, center, atol=1e-12)
    assert np.allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-12) and np.linalg.det(cam.R) > 0
    assert abs(cam.R[0, 2]) < 1e-12  # image x is horizontal
    assert np.allclose(cam.project(target[None]), [[161.0, 99.0]], atol=1e-9)
    above = cam.project((target + np.array([0.0, 0.0, 0.3]))[None])[0]
    assert above[1] < 99.0  # world up is image up


def _with_kn(cam: CameraModel, Kn: np.ndarray) -> CameraModel:
    return CameraModel(cam.fc, cam.cc, cam.alpha_c, cam.kc, cam.R, cam.t, cam.image_size, Kn)


KN = np.array([[1.04, -0.03, 0.02], [0.0, 0.97, -0.01], [0.0, 0.0, 1.0]])


def test_a_camera_with_kn_projects_through_the_general_matrix_kn_rt() -> None:
    rng = np.random.default_rng(15)
    rigid = random_camera(rng, TARGET, skew=True)
    cam = _with_kn(rigid, KN)
    X = _points_in_view(rng, rigid, 50)
    Mn = KN @ np.hstack([rigid.R, rigid.t[:, None]])
    h = np.hstack([X, np.ones((len(X), 1))]) @ Mn.T
    xn = h[:, :2] / h[:, 2:]
    assert np.allclose(cam.project(X), rigid.normalized_to_pixels(xn), atol=1e-12)
    assert np.allclose(cam.undistort(cam.project(X)), xn, atol=1e-12)
    assert np.allclose(cam.M, Mn / Mn[2, 3], atol=1e-14)
    assert np.allclose(cam.P, rigid.K @ Mn, atol=1e-9)
    # Kn changes neither the centre (the null space of M) nor the depth
    assert np.allclose(Mn @ np.append(cam.center, 1.0), 0.0, atol=1e-12)
    assert np.allclose(cam.depth(X), rigid.depth(X), atol=1e-15)
    d = cam.rays(cam.project(X))
    assert np.max(np.linalg.norm(np.cross(X - cam.center, d), axis=1)) < 1e-9


def test_a_camera_with_kn_has_the_jacobian_of_its_projection() -> None:
    rng = np.random.default_rng(16)
    rigid = random_camera(rng, TARGET, skew=True)
    cam = _with_kn(rigid, KN)
    X = _points_in_view(rng, rigid, 50)
    pix, J = cam.project_with_jacobian(X)
    assert np.allclose(pix, cam.project(X), atol=1e-12)
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        num = (cam.project(X + e) - cam.project(X - e)) / (2 * h)
        assert np.max(np.abs(J[:, :, i] - num)) < 1e-4


def test_kn_must_be_upper_triangular_with_a_unit_corner() -> None:
    cam = random_camera(np.random.default_rng(17), TARGET)
    with pytest.raises(ValueError, match="upper triangular"):
        _with_kn(cam, np.array([[1.0, 0.0, 0.0], [0.1, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    with pytest.raises(ValueError, match="upper triangular"):
        _with_kn(cam, np.diag([1.0, 1.0, 2.0]))
    assert _with_kn(cam, np.eye(3)).Kn is None  # the identity is a rigid camera


def test_a_joined_camera_array_is_the_constructed_one_bit_for_bit() -> None:
    """camera_array joins each camera's own CameraArray: every array of it equals that of
    CameraArray(cameras), for view sets of random cameras (skew, a normalising Kn or none) in
    random order."""
    import dataclasses

    from gateway.geometry.camera import CameraArray
    from gateway.geometry.triangulation import camera_array

    rng = np.random.default_rng(5)
    target = np.array([3.0, 2.5, 0.5])
    cams = [random_camera(rng, target, skew=bool(k % 2)) for k in range(8)]
    Kn = np.array([[1.0, 0.01, 0.02], [0.0, 1.02, -0.01], [0.0, 0.0, 1.0]])
    cams[2], cams[5] = (dataclasses.replace(cams[k], Kn=Kn) for k in (2, 5))
    assert cams[2].Kn is not None and cams[0].Kn is None
    for _ in range(40):
        views = tuple(cams[k] for k in rng.permutation(8)[: int(rng.integers(1, 9))])
        joined, built = camera_array(views), CameraArray(views)
        assert joined.cameras == built.cameras
        for name in ("A", "M", "Mn", "alpha", "b", "cc", "centers", "coefficients", "fc", "kc"):
            a, b = getattr(joined, name), getattr(built, name)
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), name
        for name in ("A", "Mn", "alpha", "b", "cc", "coefficients", "fc"):  # the kernels'
            assert getattr(joined, name).flags.c_contiguous, name
        assert np.array_equal(joined.ray_map, built.ray_map)
        for a, b in zip(joined.co + joined.co_points, built.co + built.co_points, strict=True):
            assert a.shape == b.shape and np.array_equal(a, b)
