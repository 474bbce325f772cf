"""Fusion methods: exactness on noise-free views, the paper's equations, OpenCV, robustness."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
from geom_scene import points_in_room, room_cameras

from gateway.geometry.camera import CameraModel
from gateway.geometry.dlt import triangulate_dlt
from gateway.geometry.triangulation import (
    METHODS,
    Method,
    ViewObservation,
    compensate_motion,
    triangulate,
    triangulate_points,
)

CAMERAS = room_cameras()
CAMERA_MAP = {i + 1: cam for i, cam in enumerate(CAMERAS)}


def _views(X: np.ndarray, cameras: list[CameraModel] = CAMERAS) -> np.ndarray:
    return np.stack([cam.project(X) for cam in cameras])


@pytest.mark.parametrize("method", METHODS)
def test_noise_free_views_give_the_points_to_1e_9(method: Method) -> None:
    X = points_in_room(np.random.default_rng(0), 200)
    res = triangulate_points(_views(X), CAMERAS, method)
    assert np.max(np.abs(res.positions - X)) < 1e-9
    assert np.max(res.reproj_rms_px) < 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_noise_free_group_with_missing_views(method: Method) -> None:
    X = points_in_room(np.random.default_rng(1), 20)
    pix = _views(X)
    for n, views in enumerate([(1, 2), (2, 4), (1, 3, 4), (1, 2, 3, 4)] * 5):
        obs = [ViewObservation(c, pix[c - 1, n], t=0.0) for c in views]
        est = triangulate(obs, CAMERA_MAP, method)
        assert est is not None
        assert np.max(np.abs(est.position - X[n])) < 1e-9
        assert est.method == method
        assert set(est.views_used) <= set(views)
        assert len(est.views_used) == (2 if method == "ta" else len(views))


def _eq_12_13_by_hand(cams: list[CameraModel], xn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Direct transcription of eq. 12-13 for one point: xn (V, 2) normalized coordinates."""
    A, B = [], []
    for cam, (x, y) in zip(cams, xn, strict=True):
        m = cam.M
        A.append([m[0, 0] - m[2, 0] * x, m[0, 1] - m[2, 1] * x, m[0, 2] - m[2, 2] * x])
        A.append([m[1, 0] - m[2, 0] * y, m[1, 1] - m[2, 1] * y, m[1, 2] - m[2, 2] * y])
        B += [x - m[0, 3], y - m[1, 3]]
    return np.array(A), np.array(B)


def _eq_14_by_hand(cams: list[CameraModel], xn: np.ndarray) -> np.ndarray:
    A_w, B_w = _eq_12_13_by_hand(cams, xn)
    X: np.ndarray = np.linalg.inv(A_w.T @ A_w) @ A_w.T @ B_w
    return X


def test_ls_equals_a_direct_solve_of_eq_12_to_14() -> None:
    rng = np.random.default_rng(2)
    X = points_in_room(rng, 50)
    pix = _views(X) + rng.normal(0, 1.5, (4, 50, 2))
    res = triangulate_points(pix, CAMERAS, "ls")
    for n in range(50):
        xn = np.array([cam.undistort(pix[v, n : n + 1])[0] for v, cam in enumerate(CAMERAS)])
        assert np.allclose(res.positions[n], _eq_14_by_hand(CAMERAS, xn), atol=1e-12, rtol=0)


def test_rls_follows_eq_15_to_18_row_by_row() -> None:
    rng = np.random.default_rng(3)
    X = points_in_room(rng, 10)
    pix = _views(X) + rng.normal(0, 1.5, (4, 10, 2))
    res = triangulate_points(pix, CAMERAS, "rls")
    for n in range(10):
        xn = np.array([cam.undistort(pix[v, n : n + 1])[0] for v, cam in enumerate(CAMERAS)])
        rows, rhs = _eq_12_13_by_hand(CAMERAS, xn)
        p = _eq_14_by_hand(CAMERAS, xn)  # P_w(1), eq. 14
        P = 10.0 * np.eye(3)  # P(1) = 10 I
        for k in range(2, len(rows) + 2):  # k = 2 .. rn + 1
            h = rows[k - 2]  # eq. 18: h(k) = A_w(k - 1, :)
            K = P @ h / (h @ P @ h + 1.0)  # eq. 16
            p = p + K * (rhs[k - 2] - h @ p)  # eq. 15
            P = (np.eye(3) - np.outer(K, h)) @ P  # eq. 17
        assert np.allclose(res.positions[n], p, atol=1e-12, rtol=0)


def test_two_view_dlt_equals_cv2_triangulate_points() -> None:
    rng = np.random.default_rng(4)
    cams = room_cameras(distortion=False)[:2]
    X = points_in_room(rng, 100)
    pix = _views(X, cams) + rng.normal(0, 2.0, (2, 100, 2))
    ours = triangulate_dlt([c.P for c in cams], pix)
    h = cv2.triangulatePoints(cams[0].P, cams[1].P, pix[0].T.copy(), pix[1].T.copy())
    ref = (h[:3] / h[3]).T
    assert np.max(np.abs(ours - ref)) < 1e-9
    assert np.max(np.abs(ours - X)) > 1e-3  # the noise is really there


def test_ta_is_the_midpoint_of_the_first_two_rays_and_taa_the_mean_over_pairs() -> None:
    rng = np.random.default_rng(5)
    X = points_in_room(rng, 30)
    pix = _views(X) + rng.normal(0, 1.5, (4, 30, 2))

    def midpoint(a: int, b: int, n: int) -> np.ndarray:
        ca, cb = CAMERAS[a], CAMERAS[b]
        da, db = ca.rays(pix[a, n : n + 1])[0], cb.rays(pix[b, n : n + 1])[0]
        (s, u), *_ = np.linalg.lstsq(np.column_stack([da, -db]), cb.center - ca.center)
        mid: np.ndarray = 0.5 * (ca.center + s * da + cb.center + u * db)
        return mid

    ta = triangulate_points(pix, CAMERAS, "ta").positions
    taa = triangulate_points(pix, CAMERAS, "taa").positions
    for n in range(30):
        assert np.allclose(ta[n], midpoint(0, 1, n), atol=1e-12)
        mean = np.mean([midpoint(a, b, n) for a, b in itertools.combinations(range(4), 2)], 0)
        assert np.allclose(taa[n], mean, atol=1e-12)


def test_robust_drops_an_outlier_view_and_beats_ls() -> None:
    rng = np.random.default_rng(6)
    X = points_in_room(rng, 200)
    pix = _views(X) + rng.normal(0, 0.5, (4, 200, 2))
    bad = rng.integers(0, 4, 200)
    pix[bad, np.arange(200)] += rng.choice([-1, 1], (200, 2)) * rng.uniform(15, 40, (200, 2))
    robust = triangulate_points(pix, CAMERAS, "robust")
    ls = triangulate_points(pix, CAMERAS, "ls")
    assert not np.any(robust.views_used[np.arange(200), bad])
    assert np.all(robust.views_used.sum(axis=1) == 3)
    err_robust = np.linalg.norm(robust.positions - X, axis=1)
    err_ls = np.linalg.norm(ls.positions - X, axis=1)
    assert np.mean(err_robust) < 0.2 * np.mean(err_ls)


def test_robust_keeps_every_view_when_none_is_an_outlier() -> None:
    rng = np.random.default_rng(7)
    X = points_in_room(rng, 200)
    pix = _views(X) + rng.normal(0, 1.0, (4, 200, 2))
    res = triangulate_points(pix, CAMERAS, "robust")
    assert np.all(res.views_used)


@pytest.mark.slow
def test_covariance_matches_the_spread_of_the_estimates() -> None:
    rng = np.random.default_rng(8)
    X = np.tile([[3.0, 2.5, 0.5]], (4000, 1))
    sigma = 0.8
    pix = _views(X) + rng.normal(0, sigma, (4, 4000, 2))
    res = triangulate_points(pix, CAMERAS, "robust", pixel_sigma=sigma, loss="linear")
    empirical = np.cov((res.positions - X).T)
    predicted = res.covariance[0]
    # 4000 samples: the variances agree to a few percent.
    assert np.allclose(np.diag(empirical), np.diag(predicted), rtol=0.1)


def test_triangulate_needs_two_known_cameras() -> None:
    X = np.array([[3.0, 2.5, 0.5]])
    pix = _views(X)
    assert triangulate([ViewObservation(1, pix[0, 0], 0.0)], CAMERA_MAP) is None
    unknown = [ViewObservation(1, pix[0, 0], 0.0), ViewObservation(9, pix[1, 0], 0.0)]
    assert triangulate(unknown, CAMERA_MAP) is None
    est = triangulate([*unknown, ViewObservation(2, pix[1, 0], 0.0)], CAMERA_MAP)
    assert est is not None
    assert est.views_used == (1, 2)


def test_compensate_motion_interpolates_to_the_group_instant() -> None:
    p = compensate_motion([[10.0, 20.0]], [1.0], [[20.0, 40.0]], [1.5], 1.1)
    assert np.allclose(p, [[12.0, 24.0]], atol=1e-12)
    # no neighbour: unchanged; far extrapolation: clipped to one key-frame interval
    assert compensate_motion([[10.0, 20.0]], [1.0], [[np.nan, np.nan]], [np.nan], 1.1).tolist() == [
        [10.0, 20.0]
    ]
    assert compensate_motion([[10.0, 20.0]], [1.0], [[20.0, 40.0]], [1.5], 3.0).tolist() == [
        [20.0, 40.0]
    ]


def _circle(t: np.ndarray) -> np.ndarray:
    """A robot's helmet on a 1 m circle at 0.5 m/s around the room centre, 0.5 m up."""
    w = 0.5
    return np.column_stack([3.0 + np.cos(w * t), 2.5 + np.sin(w * t), np.full_like(t, 0.5)])


def _pixy(cam: CameraModel, X: np.ndarray) -> np.ndarray:
    """What a PIXY reports: the blob centre on the integer pixel grid."""
    return np.round(cam.project(X))


@pytest.mark.slow
def test_robust_with_motion_compensation_beats_rls_on_a_moving_target() -> None:
    """Views sampled up to 100 ms apart (coarse sync) with their sampling instants known to
    2 ms (fine sync), integer PIXY pixels, neighbouring key frames 500 ms before or after."""
    rng = np.random.default_rng(9)
    n = 200
    t_group = np.arange(n) * 0.5
    t_true = t_group + rng.uniform(-0.1, 0.1, (4, n))
    t_est = t_true + rng.normal(0, 0.002, (4, n))
    t_next = t_true + np.where(rng.random((4, n)) < 0.5, -0.5, 0.5)
    errors: dict[str, list[float]] = {"robust": [], "rls": [], "ta": []}
    for k in range(n):
        obs = []
        for v, cam in enumerate(CAMERAS):
            here = _pixy(cam, _circle(t_true[v, k : k + 1]))[0]
            there = _pixy(cam, _circle(t_next[v, k : k + 1]))[0]
            dt = t_next[v, k] - t_true[v, k]
            obs.append(ViewObservation(v + 1, here, t_est[v, k], (there, t_est[v, k] + dt)))
        truth = _circle(t_group[k : k + 1])[0]
        for method in errors:
            est = triangulate(obs, CAMERA_MAP, method, t_group=t_group[k])  # type: ignore[arg-type]
            assert est is not None
            errors[method].append(float(np.linalg.norm(est.position - truth)))
    mean = {m: float(np.mean(e)) for m, e in errors.items()}
    assert mean["robust"] < mean["rls"] / 3
    assert mean["rls"] < mean["ta"]


@pytest.mark.parametrize("loss", ["soft_l1", "huber", "linear"])
def test_every_robust_loss_is_exact_on_noise_free_views(loss: str) -> None:
    X = points_in_room(np.random.default_rng(10), 50)
    res = triangulate_points(_views(X), CAMERAS, "robust", loss=loss)  # type: ignore[arg-type]
    assert np.max(np.abs(res.positions - X)) < 1e-9


def test_robust_finds_the_outlier_among_three_views() -> None:
    rng = np.random.default_rng(11)
    X = points_in_room(rng, 100)
    pix = _views(X) + rng.normal(0, 0.3, (4, 100, 2))
    pix[3] = np.nan  # camera 4 saw nothing
    pix[1] += [25.0, -20.0]  # camera 2 is off (a wrong blob)
    res = triangulate_points(pix, CAMERAS, "robust")
    assert np.all(res.views_used == [True, False, True, False])
    # as good as a fit of the two good views alone (cameras 1 and 3 face each other, so
    # depth along their diagonal is weakly constrained: centimetres, not millimetres)
    clean = triangulate_points(pix[[0, 2]], [CAMERAS[0], CAMERAS[2]], "robust")
    assert np.allclose(res.positions, clean.positions, atol=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_noise_free_views_of_general_projection_matrices_give_the_points(method: Method) -> None:
    """Cameras as the paper's calibration returns them (M ~ Kn [R | t], not a rigid pose)."""
    rng = np.random.default_rng(21)
    cams = []
    for cam in CAMERAS:
        Kn = np.eye(3)
        Kn[0, :] += [rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05)]
        Kn[1, 1:] += [rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05)]
        cams.append(
            CameraModel(cam.fc, cam.cc, cam.alpha_c, cam.kc, cam.R, cam.t, cam.image_size, Kn)
        )
    X = points_in_room(rng, 100)
    res = triangulate_points(_views(X, cams), cams, method)
    assert np.max(np.abs(res.positions - X)) < 1e-9
