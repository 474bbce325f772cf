"""Compiled kernels against the code they replaced: RobotTracker's Kalman step against the
former numpy formulas (kept here as the reference: the same states, gate decisions and resets
on a noisy track with jumps, gaps and an out-of-order measurement), and the robust kernel's
DLT start against dlt.triangulate_dlt."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from gateway.geometry.camera import CameraModel
from gateway.geometry.tracking import RobotTracker, TrackedState


class NumpyTracker(RobotTracker):
    """RobotTracker with the former numpy prediction and update."""

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        assert self._x is not None
        dt = max(t - self._t, 0.0)
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        q = self.accel_std**2
        Q = np.zeros((6, 6))
        Q[:3, :3] = np.eye(3) * q * dt**3 / 3.0
        Q[:3, 3:] = Q[3:, :3] = np.eye(3) * q * dt**2 / 2.0
        Q[3:, 3:] = np.eye(3) * q * dt
        return F @ self._x, F @ self._P @ F.T + Q

    def update(self, t: float, position: ArrayLike, covariance: ArrayLike) -> TrackedState:
        z = np.asarray(position, dtype=np.float64).reshape(3).copy()
        R = self._measurement_cov(covariance)
        if self._x is None:
            self._start(t, z, R)
            return self._state(t, z, True, True, 0.0)
        if t < self._t:
            return self._state(self._t, z, False, False, float("inf"))
        x_pred, P_pred = self.predict(t)
        S = P_pred[:3, :3] + R
        innov = z - x_pred[:3]
        d2 = float(innov @ np.linalg.solve(S, innov))
        dt = t - self._t
        jump = float(np.linalg.norm(z - self._x[:3]))
        too_fast = jump > self.max_speed * dt + 3.0 * float(np.sqrt(np.trace(R)))
        if d2 > self.gate_chi2 or too_fast:
            self._rejected += 1
            if self._rejected >= self.reset_after:
                self._start(t, z, R)
                return self._state(t, z, True, True, d2)
            return self._state(t, z, False, False, d2, x_pred, P_pred)
        K = P_pred[:, :3] @ np.linalg.inv(S)
        self._x = x_pred + K @ innov
        IKH = np.eye(6)
        IKH[:, :3] -= K
        self._P = IKH @ P_pred @ IKH.T + K @ R @ K.T
        self._t = t
        self._rejected = 0
        return self._state(t, z, True, False, d2)


def test_compiled_kalman_step_matches_the_numpy_formulas() -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.2, 0.6, 400))
    t[150:153] += 5.0  # a gap
    t[200] = t[199] - 0.1  # out of order
    truth = np.stack([np.sin(0.1 * t), np.cos(0.07 * t), 0.3 + 0.0 * t], axis=1)
    z = truth + rng.normal(0, 0.01, truth.shape)
    z[60] += 2.0  # one jump (gated out)
    z[300:305] += 1.5  # a lasting jump (reset)
    new, old = RobotTracker(), NumpyTracker()
    n_rejected = n_reset = 0
    for k in range(len(t)):
        cov = np.diag(rng.uniform(1e-5, 4e-4, 3))
        a, b = new.update(t[k], z[k], cov), old.update(t[k], z[k], cov)
        assert (a.accepted, a.reset, a.t) == (b.accepted, b.reset, b.t)
        assert np.allclose(a.position, b.position, rtol=0, atol=1e-12)
        assert np.allclose(a.velocity, b.velocity, rtol=0, atol=1e-10)
        assert np.allclose(a.covariance, b.covariance, rtol=1e-9, atol=1e-18)
        assert np.isclose(a.mahalanobis2, b.mahalanobis2, rtol=1e-9)
        n_rejected += not a.accepted
        n_reset += a.reset
    xp, Pp = new.predict(t[-1] + 0.7)
    xq, Pq = old.predict(t[-1] + 0.7)
    assert np.allclose(xp, xq, rtol=0, atol=1e-12) and np.allclose(Pp, Pq, rtol=1e-12)
    assert n_rejected >= 3 and n_reset >= 2  # the gate and the reset were exercised


def test_kernel_dlt_by_jacobi_matches_the_svd_dlt() -> None:
    """The robust kernel's DLT start (Jacobi eigenvector of the 4 x 4 normal matrix) against
    dlt.triangulate_dlt (LAPACK SVD) on noisy views and view subsets."""
    from geom_scene import points_in_room, room_cameras

    from gateway.geometry import robust_kernel
    from gateway.geometry.camera import CameraArray
    from gateway.geometry.dlt import triangulate_dlt

    rng = np.random.default_rng(0)
    cams = CameraArray(room_cameras())
    X = points_in_room(rng, 200)
    pix = np.stack([c.project(X) for c in cams.cameras]) + rng.normal(0, 1.0, (4, 200, 2))
    xn = cams.undistort(pix)
    subsets = [np.ones(4, bool), np.array([1, 1, 0, 0], bool), np.array([0, 1, 1, 1], bool)]
    worst = 0.0
    for n in range(200):
        for used in subsets:
            ref = triangulate_dlt(cams.Mn, np.where(used[:, None, None], xn[:, n : n + 1], np.nan))
            new = robust_kernel._dlt(cams.Mn, np.ascontiguousarray(xn[:, n]), used)
            worst = max(worst, float(np.max(np.abs(new - ref[0]))))
    assert worst < 1e-9


def _linear_point_reference(
    cams: list[CameraModel], pixels: list[tuple[float, ...]]
) -> tuple[np.ndarray, float] | None:
    """The former per-camera numpy code of the block selector's DLT and reprojection check."""
    rows = []
    for cam, px in zip(cams, pixels, strict=True):
        xn = cam.undistort(np.array([px], dtype=np.float64))[0]
        P = cam.normalized_projection
        rows.append(xn[0] * P[2] - P[0])
        rows.append(xn[1] * P[2] - P[1])
    h = np.linalg.svd(np.array(rows))[2][-1]
    if abs(h[3]) < 1e-12:
        return None
    X = h[:3] / h[3]
    worst = 0.0
    for cam, px in zip(cams, pixels, strict=True):
        if float(cam.depth(X[None, :])[0]) <= 0.0:
            return None
        uv = cam.project(X[None, :])[0]
        worst = max(worst, float(np.hypot(uv[0] - px[0], uv[1] - px[1])))
    return X, worst


def test_linear_point_matches_the_per_camera_code() -> None:
    from geom_scene import points_in_room, room_cameras

    from gateway.geometry.triangulation import camera_array, linear_point

    rng = np.random.default_rng(4)
    cams = room_cameras()
    X = points_in_room(rng, 120)
    pix = np.stack([c.project(X) for c in cams]) + rng.normal(0, 1.0, (4, 120, 2))
    pix[0, :30] += rng.normal(0, 40.0, (30, 2))  # inconsistent views
    pix[1, 30:40] = [[-5000.0, 100.0]]  # rays that meet behind a camera or nowhere
    n_none = 0
    for n in range(120):
        for sub in ([0, 1, 2, 3], [0, 1], [1, 3], [0, 2, 3]):
            cs, px = [cams[i] for i in sub], [tuple(pix[i, n]) for i in sub]
            old, new = _linear_point_reference(cs, px), linear_point(camera_array(tuple(cs)), px)
            assert (old is None) == (new is None)
            if old is None or new is None:
                n_none += 1
                continue
            assert np.max(np.abs(new[0] - old[0])) < 1e-9
            assert abs(new[1] - old[1]) <= 1e-6 * max(1.0, old[1])
    assert n_none > 0


def test_consistent_combinations_are_linear_point_of_each_combination() -> None:
    import itertools

    from geom_scene import points_in_room, room_cameras

    from gateway.geometry.triangulation import (
        camera_array,
        consistent_combinations,
        linear_point,
    )

    rng = np.random.default_rng(9)
    cams = room_cameras()
    array = camera_array(tuple(cams))
    X = points_in_room(rng, 40)
    kept = dropped = 0
    for n in range(0, 40, 2):  # views of two points, some blobs moved, some views of one
        counts = rng.integers(1, 4, len(cams))
        blocks = np.full((len(cams), 3, 2), np.nan)
        for v, c in enumerate(cams):
            for k in range(counts[v]):
                blocks[v, k] = c.project(X[n + k % 2][None])[0] + rng.normal(0, 1.0, 2)
            if rng.random() < 0.3:
                blocks[v, counts[v] - 1] += rng.normal(0, 40.0, 2)
        blocks[0, 0] = (-5000.0, 100.0) if n % 8 == 0 else blocks[0, 0]
        Xs, err, combos = consistent_combinations(array, blocks, counts, 8.0)
        expected = []
        options = [[*range(int(k)), -1] for k in counts]
        for combo in itertools.product(*options):
            used = [v for v, k in enumerate(combo) if k >= 0]
            if len(used) < 2:
                continue
            res = linear_point(
                camera_array(tuple(cams[v] for v in used)),
                [(float(blocks[v, combo[v], 0]), float(blocks[v, combo[v], 1])) for v in used],
            )
            if res is None or res[1] > 8.0:
                dropped += 1
                continue
            expected.append((combo, res))
        assert [tuple(c) for c in combos.tolist()] == [c for c, _ in expected]
        for k, (_, (Xe, ee)) in enumerate(expected):
            assert Xs[k].tolist() == Xe.tolist() and float(err[k]) == ee  # bit for bit
        kept += len(expected)
    assert kept > 100 and dropped > 100
