"""The fusion methods as they were before the batched camera model and refinement: a
straightforward per-camera, per-view reference (fixed-point undistortion to 1e-14, one
projection call per camera per iteration), kept only so that tests can check that the fast
path gives the same positions (tests/geometry/test_fusion_reference.py)."""

# ruff: noqa
# mypy: ignore-errors

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from gateway.geometry.camera import CameraModel
from gateway.geometry.triangulation import TriangulationResult

FloatArray = np.ndarray
BoolArray = np.ndarray
RLS_P1 = 10.0


def undistort(cam: CameraModel, pixels) -> FloatArray:
    xd = cam.pixels_to_distorted(pixels)
    k1, k2, p1, p2, k3 = cam.kc
    if k1 == k2 == p1 == p2 == k3 == 0.0:
        return xd
    x = xd.copy()
    finite = np.all(np.isfinite(xd), axis=1)
    for _ in range(100):
        xx, yy = x[:, 0], x[:, 1]
        r2 = xx * xx + yy * yy
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * xx * yy + p2 * (r2 + 2.0 * xx * xx)
        dy = p1 * (r2 + 2.0 * yy * yy) + 2.0 * p2 * xx * yy
        new = np.stack([(xd[:, 0] - dx) / radial, (xd[:, 1] - dy) / radial], axis=1)
        step = float(np.max(np.abs(new[finite] - x[finite]), initial=0.0))
        x = new
        if not step > 1e-14:
            break
    return x


def project_with_jacobian(self, points) -> tuple[FloatArray, FloatArray]:
    """points: (N, 3) -> pixels (N, 2) and d pixel / d point (N, 2, 3) in px per metre."""
    Xc = _normalized_homogeneous(self, points)
    z = Xc[:, 2]
    x = Xc[:, 0] / z
    y = Xc[:, 1] / z
    k1, k2, p1, p2, k3 = self.kc
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial_dr2 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    # d(xd, yd) / d(x, y): (N, 2, 2)
    Jd = np.empty((len(z), 2, 2))
    Jd[:, 0, 0] = radial + 2.0 * x * x * dradial_dr2 + 2.0 * p1 * y + 6.0 * p2 * x
    Jd[:, 0, 1] = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
    Jd[:, 1, 0] = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
    Jd[:, 1, 1] = radial + 2.0 * y * y * dradial_dr2 + 6.0 * p1 * y + 2.0 * p2 * x
    # d(x, y) / d Xc: (N, 2, 3)
    Jn = np.zeros((len(z), 2, 3))
    Jn[:, 0, 0] = 1.0 / z
    Jn[:, 1, 1] = 1.0 / z
    Jn[:, 0, 2] = -x / z
    Jn[:, 1, 2] = -y / z
    A = self._K[:2, :2]
    J = A @ Jd @ Jn @ (self.R if self.Kn is None else self.Kn @ self.R)
    pix = np.stack(
        [self.fc[0] * (xd + self.alpha_c * yd) + self.cc[0], self.fc[1] * yd + self.cc[1]],
        axis=1,
    )
    return pix, J


def _normalized_homogeneous(cam, points):
    Xc = cam.world_to_camera(points)
    return Xc if cam.Kn is None else Xc @ cam.Kn.T


def triangulate_dlt(projections, coords):
    x = np.asarray(coords, dtype=np.float64)
    V, N = x.shape[0], x.shape[1]
    A = np.zeros((N, 2 * V, 4))
    for v, P in enumerate(projections):
        Pm = np.asarray(P, dtype=np.float64)
        ok = np.all(np.isfinite(x[v]), axis=1)
        xv = np.where(ok[:, None], x[v], 0.0)
        A[:, 2 * v] = xv[:, 0:1] * Pm[2] - Pm[0]
        A[:, 2 * v + 1] = xv[:, 1:2] * Pm[2] - Pm[1]
        A[~ok, 2 * v : 2 * v + 2] = 0.0
    _, _, vt = np.linalg.svd(A)
    Xh = vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xh[:, :3] / Xh[:, 3:4]


def _normalized_views(cameras: Sequence[CameraModel], pixels: FloatArray) -> FloatArray:
    """(V, N, 2) pixels -> (V, N, 2) undistorted normalized coordinates (nan stays nan)."""
    return np.stack([undistort(cam, pixels[v]) for v, cam in enumerate(cameras)])


def ls_system(Ms: Sequence[ArrayLike], xn: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """A_w (N, 2V, 3) and B_w (N, 2V) of eq. 12-13 for V views of N points.

    Ms: V normalized projection matrices with m34 = 1; xn: (V, N, 2) normalized coordinates.
    Views whose coordinates are NaN give zero rows (they drop out of eq. 14 and 15).
    """
    x = np.asarray(xn, dtype=np.float64)
    V, N = x.shape[0], x.shape[1]
    A = np.zeros((N, 2 * V, 3))
    B = np.zeros((N, 2 * V))
    for v, M in enumerate(Ms):
        m = np.asarray(M, dtype=np.float64)
        ok = np.all(np.isfinite(x[v]), axis=1)
        xv = np.where(ok[:, None], x[v], 0.0)
        for row in range(2):
            A[:, 2 * v + row] = m[row, :3] - xv[:, row : row + 1] * m[2, :3]  # eq. 12
            B[:, 2 * v + row] = xv[:, row] * m[2, 3] - m[row, 3]  # eq. 13 (m34 = 1)
        A[~ok, 2 * v : 2 * v + 2] = 0.0
        B[~ok, 2 * v : 2 * v + 2] = 0.0
    return A, B


def solve_ls(A: FloatArray, B: FloatArray) -> FloatArray:
    """Eq. 14, batched: (A^T A)^-1 A^T B for A (N, R, 3), B (N, R) -> (N, 3); nan if singular."""
    AtA = np.einsum("nri,nrj->nij", A, A)
    AtB = np.einsum("nri,nr->ni", A, B)
    out = np.full((A.shape[0], 3), np.nan)
    ok = np.abs(np.linalg.det(AtA)) > 1e-300
    if np.any(ok):
        out[ok] = np.linalg.solve(AtA[ok], AtB[ok][..., None])[..., 0]
    return out


def solve_rls(A: FloatArray, B: FloatArray, p1: float = RLS_P1) -> FloatArray:
    """Eq. 15-18, batched: start from eq. 14, P(1) = p1 I, one update per row of A_w."""
    x = solve_ls(A, B)
    N = A.shape[0]
    P = np.broadcast_to(p1 * np.eye(3), (N, 3, 3)).copy()
    eye = np.eye(3)
    for k in range(A.shape[1]):
        h = A[:, k]  # eq. 18
        Ph = np.einsum("nij,nj->ni", P, h)
        K = Ph / (np.einsum("ni,ni->n", h, Ph) + 1.0)[:, None]  # eq. 16
        x = x + K * (B[:, k] - np.einsum("ni,ni->n", h, x))[:, None]  # eq. 15
        P = np.einsum("nij,njk->nik", eye - np.einsum("ni,nj->nij", K, h), P)  # eq. 17
    return x


def midpoint_two_views(
    center_a: FloatArray, rays_a: FloatArray, center_b: FloatArray, rays_b: FloatArray
) -> FloatArray:
    """Midpoint of the common perpendicular of rays c_a + s d_a and c_b + u d_b.

    center_*: (3,); rays_*: (N, 3) directions -> (N, 3); nan for parallel rays.
    """
    w = center_b - center_a
    aa = np.einsum("ni,ni->n", rays_a, rays_a)
    bb = np.einsum("ni,ni->n", rays_b, rays_b)
    ab = np.einsum("ni,ni->n", rays_a, rays_b)
    wa = rays_a @ w
    wb = rays_b @ w
    den = aa * bb - ab * ab
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (wa * bb - wb * ab) / den
        u = (wa * ab - wb * aa) / den
    out: FloatArray = 0.5 * (center_a + s[:, None] * rays_a + center_b + u[:, None] * rays_b)
    return out


def _pairwise_midpoints(
    cameras: Sequence[CameraModel], xn: FloatArray
) -> list[tuple[tuple[int, int], FloatArray]]:
    rays = []
    for v, cam in enumerate(cameras):
        rays.append(cam.directions(xn[v]))
    out = []
    for a, b in itertools.combinations(range(len(cameras)), 2):
        out.append(
            ((a, b), midpoint_two_views(cameras[a].center, rays[a], cameras[b].center, rays[b]))
        )
    return out


# -- robust: LM on reprojection error ---------------------------------------------------------


def _loss_weights(s: FloatArray, loss: Loss) -> tuple[FloatArray, FloatArray]:
    """rho(s) and rho'(s) for s = (r / f_scale)^2, as scipy.optimize.least_squares defines them."""
    if loss == "soft_l1":
        root = np.sqrt(1.0 + s)
        return 2.0 * (root - 1.0), 1.0 / root
    if loss == "huber":
        big = s > 1.0
        root = np.sqrt(np.where(big, s, 1.0))
        return np.where(big, 2.0 * root - 1.0, s), np.where(big, 1.0 / root, 1.0)
    return s, np.ones_like(s)


def _residuals(
    cameras: Sequence[CameraModel], pixels: FloatArray, used: BoolArray, X: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Reprojection residuals r (N, V, 2), Jacobians J (N, V, 2, 3), depths (N, V).
    Unused views get r = 0, J = 0 and depth +inf."""
    N, V = X.shape[0], len(cameras)
    r = np.zeros((N, V, 2))
    J = np.zeros((N, V, 2, 3))
    depth = np.full((N, V), np.inf)
    Xs = np.where(np.isfinite(X), X, 0.0)
    for v, cam in enumerate(cameras):
        pix, Jv = project_with_jacobian(cam, Xs)
        m = used[:, v]
        r[m, v] = pix[m] - pixels[v][m]
        J[m, v] = Jv[m]
        depth[m, v] = cam.depth(Xs[m])
    return r, J, depth


def _rms(r: FloatArray, used: BoolArray) -> FloatArray:
    n = used.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        out: FloatArray = np.sqrt(np.einsum("nvi,nvi->n", r, r) / n)
    return out


def refine_reprojection(
    cameras: Sequence[CameraModel],
    pixels: FloatArray,
    used: BoolArray,
    X0: FloatArray,
    loss: Loss = "soft_l1",
    f_scale_px: float = 2.0,
    iterations: int = 20,
) -> FloatArray:
    """Levenberg-Marquardt with iteratively reweighted residuals on the pixel reprojection
    error of the used views. pixels (V, N, 2), used (N, V), X0 (N, 3) -> (N, 3)."""
    X = X0.copy()
    ok = np.all(np.isfinite(X), axis=1)
    lam = np.full(len(X), 1e-3)

    def cost(Xc: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Robust cost (N,), and residuals and Jacobians scaled by sqrt(rho'), for IRLS."""
        r, J, _ = _residuals(cameras, pixels, used, Xc)
        rho, w = _loss_weights(np.einsum("nvi,nvi->nv", r, r) / f_scale_px**2, loss)
        sw = np.sqrt(w)
        return (rho * used).sum(axis=1), r * sw[..., None], J * sw[..., None, None]

    c, rw, Jw = cost(X)
    eye = np.eye(3)
    for _ in range(iterations):
        H = np.einsum("nvia,nvib->nab", Jw, Jw)
        g = np.einsum("nvia,nvi->na", Jw, rw)
        scale = np.trace(H, axis1=1, axis2=2) / 3.0
        Hd = H + (lam * scale)[:, None, None] * eye
        good = ok & (np.abs(np.linalg.det(Hd)) > 1e-300)
        if not np.any(good):
            break
        step = np.zeros_like(X)
        step[good] = -np.linalg.solve(Hd[good], g[good][..., None])[..., 0]
        Xn = X + step
        cn, rwn, Jwn = cost(Xn)
        better = good & (cn <= c)
        X[better] = Xn[better]
        c = np.where(better, cn, c)
        rw[better] = rwn[better]
        Jw[better] = Jwn[better]
        lam = np.where(better, lam * 0.3, lam * 10.0)
        small = np.linalg.norm(step, axis=1) <= 1e-11 * (1.0 + np.linalg.norm(X, axis=1))
        if np.all(~good | small):
            break
    return X


def _covariance(J: FloatArray, used: BoolArray, pixel_sigma: float) -> FloatArray:
    H = np.einsum("nvia,nvib->nab", J * used[..., None, None], J)
    return np.asarray(pixel_sigma**2 * np.linalg.pinv(H, hermitian=True), dtype=np.float64)


def _robust(
    cameras: Sequence[CameraModel],
    pixels: FloatArray,
    avail: BoolArray,
    loss: Loss,
    f_scale_px: float,
    outlier_px: float,
    max_outliers: int,
) -> tuple[FloatArray, BoolArray]:
    N, V = avail.shape
    xn = _normalized_views(cameras, pixels)
    Rts = [cam.normalized_projection for cam in cameras]
    n_avail = avail.sum(axis=1)
    best_X = np.full((N, 3), np.nan)
    best_used = np.zeros((N, V), dtype=bool)
    decided = np.zeros(N, dtype=bool)
    full_rms = np.full(N, np.inf)
    for drop in range(max_outliers + 1):
        level_X = np.full((N, 3), np.nan)
        level_used = np.zeros((N, V), dtype=bool)
        level_rms = np.full(N, np.inf)
        target = n_avail - drop
        active = ~decided & (target >= 2)
        if not np.any(active):
            break
        for size in np.unique(target[active]):
            for subset in itertools.combinations(range(V), int(size)):
                cols = list(subset)
                pts = active & (target == size) & np.all(avail[:, cols], axis=1)
                if not np.any(pts):
                    continue
                idx = np.flatnonzero(pts)
                sub_pix = pixels[:, idx]
                used = np.zeros((len(idx), V), dtype=bool)
                used[:, cols] = True
                X0 = triangulate_dlt([Rts[c] for c in cols], xn[cols][:, idx])
                X = refine_reprojection(cameras, sub_pix, used, X0, loss, f_scale_px)
                r, _, depth = _residuals(cameras, sub_pix, used, X)
                rms = np.where(np.all(depth > 0, axis=1), _rms(r, used), np.inf)
                rms = np.where(np.all(np.isfinite(X), axis=1), rms, np.inf)
                win = rms < level_rms[idx]
                sel = idx[win]
                level_X[sel] = X[win]
                level_used[sel] = used[win]
                level_rms[sel] = rms[win]
        if drop == 0:
            full_rms = level_rms.copy()
        # A subset replaces the full set only if it fits within outlier_px and clearly better.
        accept = active & (level_rms <= outlier_px) & ((drop == 0) | (level_rms < 0.5 * full_rms))
        take = accept | (active & (drop == 0))
        best_X[take] = level_X[take]
        best_used[take] = level_used[take]
        decided |= accept
    return best_X, best_used


# -- entry points ------------------------------------------------------------------------------


def triangulate_points(
    pixels: ArrayLike,
    cameras: Sequence[CameraModel],
    method: Method = "robust",
    *,
    loss: Loss = "soft_l1",
    f_scale_px: float = 2.0,
    outlier_px: float = 6.0,
    max_outliers: int = 1,
    pixel_sigma: float = 1.0,
) -> TriangulationResult:
    """Triangulate N points seen in V views.

    pixels: (V, N, 2) pixels, NaN where a view did not see a point; cameras: V models.
    Points seen in fewer than two views give nan. No motion compensation here: move the
    pixels first with `compensate_motion` when the views were not sampled at one instant.
    """
    cameras = getattr(cameras, "cameras", cameras)  # a CameraArray: its models
    pix = np.asarray(pixels, dtype=np.float64)
    if pix.ndim != 3 or pix.shape[2] != 2 or pix.shape[0] != len(cameras):
        raise ValueError(f"pixels must be (V={len(cameras)}, N, 2), got {pix.shape}")
    if False:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    V, N = pix.shape[0], pix.shape[1]
    avail = np.all(np.isfinite(pix), axis=2).T  # (N, V)
    enough = avail.sum(axis=1) >= 2
    used = avail & enough[:, None]
    if method == "robust":
        X, used = _robust(cameras, pix, used, loss, f_scale_px, outlier_px, max_outliers)
    else:
        xn = _normalized_views(cameras, np.where(used.T[..., None], pix, np.nan))
        if method in ("ls", "rls"):
            A, B = ls_system([cam.M for cam in cameras], xn)
            X = solve_ls(A, B) if method == "ls" else solve_rls(A, B)
        else:
            pairs = _pairwise_midpoints(cameras, xn)
            X = np.full((N, 3), np.nan)
            if method == "ta":
                used_ta = np.zeros((N, V), dtype=bool)
                for (a, b), Xp in reversed(pairs):  # the first valid pair wins
                    ok = used[:, a] & used[:, b]
                    X[ok] = Xp[ok]
                    used_ta[ok] = False
                    used_ta[ok, a] = True
                    used_ta[ok, b] = True
                used = used_ta
            else:
                total = np.zeros((N, 3))
                count = np.zeros(N)
                for (a, b), Xp in pairs:
                    ok = used[:, a] & used[:, b] & np.all(np.isfinite(Xp), axis=1)
                    total[ok] += Xp[ok]
                    count[ok] += 1
                with np.errstate(invalid="ignore", divide="ignore"):
                    X = np.where(count[:, None] > 0, total / count[:, None], np.nan)
        X = np.where(enough[:, None], X, np.nan)
    r, J, _ = _residuals(cameras, pix, used, X)
    rms = np.where(np.all(np.isfinite(X), axis=1), _rms(r, used), np.nan)
    cov = _covariance(J, used, pixel_sigma)
    return TriangulationResult(positions=X, reproj_rms_px=rms, views_used=used, covariance=cov)


class Track:
    """The robot track window as it was: the checkpoint tracker deep-copied and the whole
    window re-filtered for every measurement."""

    __slots__ = ("checkpoint", "size", "window")

    def __init__(self, size, accel_std):
        from gateway.geometry.tracking import RobotTracker

        self.checkpoint = RobotTracker(accel_std=accel_std)
        self.window = []
        self.size = size

    def update(self, t, index, position, cov):
        import bisect
        import copy

        self.window = [w for w in self.window if w[1] != index]
        late = bool(self.window) and t < self.window[-1][0]
        item = (t, index, tuple(float(c) for c in position), np.array(cov, dtype=np.float64))
        keys = [w[0] for w in self.window]
        self.window.insert(bisect.bisect_right(keys, t), item)
        mine = None
        if len(self.window) > self.size:
            t0, _, p0, c0 = oldest = self.window.pop(0)
            st = self.checkpoint.update(t0, p0, c0)
            if oldest is item:
                mine = st
        tracker = copy.deepcopy(self.checkpoint)
        for w in self.window:
            st = tracker.update(w[0], w[2], w[3])
            if w is item:
                mine = st
        return mine, late


def compensate(views, t_group):
    """The former motion compensation in numpy: each view's pixel moved to t_group along the
    line to its neighbour key frame, the fraction clipped to [-1, 1]; none without one."""
    p, t, pn, tn = views[:, 0:2], views[:, 2], views[:, 3:5], views[:, 5]
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.clip((t_group - t) / (tn - t), -1.0, 1.0)
    ok = np.isfinite(f) & np.all(np.isfinite(pn), axis=1)
    return np.where(ok[:, None], p + f[:, None] * (pn - p), p)


def triangulate_views(
    cameras, camera_ids, views, t_group, method="robust", *, motion_compensation, **kw
):
    """The fusion's per-group entry point (triangulation.triangulate_views) on the reference
    code above."""
    from gateway.geometry.triangulation import PoseEstimate

    pix = compensate(views, t_group) if motion_compensation else views[:, 0:2]
    res = triangulate_points(pix[:, None, :], cameras.cameras, method, **kw)
    X = res.positions[0]
    if not np.all(np.isfinite(X)):
        return None
    used = tuple(c for c, u in zip(camera_ids, res.views_used[0]) if u)
    return PoseEstimate(X, res.covariance[0], float(res.reproj_rms_px[0]), used, method)
