"""Compiled (numba) kernel of ``robust`` triangulation: one loop over points, scalar code per view.

What it is for: the pipeline fuses one group of 2-8 views at a time, and array code on
arrays that small costs its per-call overhead (about 900 numpy calls a group), not its
arithmetic. This module is the same algorithm as scalar loops compiled by numba
(``njit(cache=True)``: compiled once per machine, kept in ``__pycache__``), so one group
costs tens of microseconds.

The algorithm (the module note of triangulation.py says why): per point, undistort every
available view (Newton's method on eq. 2-3 to 1e-9, as camera.py), then for each outlier
level (0 to `max_outliers` views left out) and each candidate subset of that size (in
combination order): the DLT start on normalized coordinates (the right singular vector of
the smallest singular value), Levenberg-Marquardt with iteratively reweighted residuals on
the pixel reprojection error (soft-L1, Huber or linear loss, damping lam * trace(H) / 3,
lam from 1e-3, times 0.3 on a better cost and 10 on a worse one, stopping before a step of
at most `xtol` (1 + |X|) metres or after `iterations` steps); the candidate of least rms
(the first on ties, a view behind its camera makes it infinite) is the level's; the full set
is kept unless a subset fits within `outlier_px` and has less than half the full set's rms.
The covariance is pixel_sigma^2 (J^T J)^-1 of the used views (the pseudo-inverse when J^T J
is near singular).

Guarantees: the results equal the former per-view numpy code to 0.01 mm
(tests/geometry/test_fusion_reference.py); deterministic. Camera parameters come as the
stacked arrays of `CameraArray` (A = Kn R, b = Kn t, Mn = Kn [R | t], fc, cc, alpha and the
distortion coefficients in the order of camera._coefficients, shape (9, V)).

Entry points: `robust_points` (N points), `robust_group` (one group's views as rows of
pixel, time and neighbour key frame: motion compensation, then `robust_points`, in one
call, since the call itself costs microseconds), `dlt_max_reprojection` (the block
selector's linear check) and `consistent_points` (that check for every combination of a
group's blocks, the same arithmetic per combination, so the same bits).

What it does not do: no input checking (triangulation.py does it), no Python objects.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

LOSS_CODES = {"soft_l1": 0, "huber": 1, "linear": 2}

_UNDISTORT_MAX_ITER = 20
_UNDISTORT_TOL = 1e-9

# not nogil: a call of a few microseconds that releases the GIL hands it to any other
# thread that wants it (the store's writer) and waits up to a switch interval to get it back
_jit = numba.njit(cache=True)


@_jit
def _distort(x: float, y: float, co: FloatArray, v: int) -> tuple[float, ...]:
    """Eq. 2-3 at normalized (x, y) for camera v: xd, yd, d xd/dx, d xd/dy (= d yd/dx),
    d yd/dy; co (9, V) as camera._coefficients orders them."""
    k1, k2, k3, p1, p2 = co[0, v], co[1, v], co[2, v], co[3, v], co[4, v]
    k2_2, k3_3, p1_2, p2_2 = co[5, v], co[6, v], co[7, v], co[8, v]
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dr = k1 + r2 * (k2_2 + k3_3 * r2)
    a = p2_2 * x
    b = p1_2 * y
    rs = radial + (a + b)
    xd = x * rs + p2 * r2
    yd = y * rs + p1 * r2
    j_xx = rs + 2.0 * (xx * dr + a)
    j_xy = 2.0 * (xy * dr) + (p1_2 * x + p2_2 * y)
    j_yy = rs + 2.0 * (yy * dr + b)
    return xd, yd, j_xx, j_xy, j_yy


@_jit
def undistort_view(
    u: float, w: float, fc: FloatArray, cc: FloatArray, alpha: FloatArray, co: FloatArray, v: int
) -> tuple[float, float]:
    """Pixel (u, w) of camera v -> undistorted normalized (x, y); NaN stays NaN."""
    yd = (w - cc[1, v]) / fc[1, v]
    xd = (u - cc[0, v]) / fc[0, v] - alpha[v] * yd
    x, y = xd, yd
    for _ in range(_UNDISTORT_MAX_ITER):
        fx, fy, a, b, d = _distort(x, y, co, v)
        ex, ey = fx - xd, fy - yd
        det = a * d - b * b
        sx = (d * ex - b * ey) / det
        sy = (a * ey - b * ex) / det
        x -= sx
        y -= sy
        if not (max(abs(sx), abs(sy)) > _UNDISTORT_TOL):
            break
    return x, y


@_jit
def project_view(
    X: FloatArray,
    A: FloatArray,
    b: FloatArray,
    fc: FloatArray,
    cc: FloatArray,
    alpha: FloatArray,
    co: FloatArray,
    v: int,
    pix: FloatArray,
    J: FloatArray,
) -> float:
    """World point X (3,) into camera v: writes pixels pix (2,) and d pixel / d X J (2, 3)
    (px per metre); returns the depth Zc."""
    q0 = A[v, 0, 0] * X[0] + A[v, 0, 1] * X[1] + A[v, 0, 2] * X[2] + b[v, 0]
    q1 = A[v, 1, 0] * X[0] + A[v, 1, 1] * X[1] + A[v, 1, 2] * X[2] + b[v, 1]
    q2 = A[v, 2, 0] * X[0] + A[v, 2, 1] * X[1] + A[v, 2, 2] * X[2] + b[v, 2]
    iz = 1.0 / q2
    x = q0 * iz
    y = q1 * iz
    xd, yd, j_xx, j_xy, j_yy = _distort(x, y, co, v)
    fx, fy, al = fc[0, v], fc[1, v], alpha[v]
    pix[0] = fx * (xd + al * yd) + cc[0, v]
    pix[1] = fy * yd + cc[1, v]
    du_dx = fx * (j_xx + al * j_xy) * iz
    du_dy = fx * (j_xy + al * j_yy) * iz
    dv_dx = fy * j_xy * iz
    dv_dy = fy * j_yy * iz
    du_dz = -(du_dx * x + du_dy * y)
    dv_dz = -(dv_dx * x + dv_dy * y)
    for k in range(3):
        J[0, k] = du_dx * A[v, 0, k] + du_dy * A[v, 1, k] + du_dz * A[v, 2, k]
        J[1, k] = dv_dx * A[v, 0, k] + dv_dy * A[v, 1, k] + dv_dz * A[v, 2, k]
    depth: float = q2
    return depth


@_jit
def _solve3(H: FloatArray, g: FloatArray, out: FloatArray) -> bool:
    """H (3, 3) out = g by Gaussian elimination with partial pivoting; False (out = nan) when
    |det H| <= 1e-300."""
    M = np.empty((3, 4))
    for i in range(3):
        for j in range(3):
            M[i, j] = H[i, j]
        M[i, 3] = g[i]
    det = 1.0
    for c in range(3):
        p = c
        for i in range(c + 1, 3):
            if abs(M[i, c]) > abs(M[p, c]):
                p = i
        if p != c:
            det = -det
            for j in range(4):
                M[c, j], M[p, j] = M[p, j], M[c, j]
        det *= M[c, c]
        if M[c, c] == 0.0:
            break
        for i in range(c + 1, 3):
            f = M[i, c] / M[c, c]
            for j in range(c, 4):
                M[i, j] -= f * M[c, j]
    if not (abs(det) > 1e-300):
        out[:] = np.nan
        return False
    for i in range(2, -1, -1):
        s = M[i, 3]
        for j in range(i + 1, 3):
            s -= M[i, j] * out[j]
        out[i] = s / M[i, i]
    return True


@_jit
def _cost(
    X: FloatArray,
    A: FloatArray,
    b: FloatArray,
    fc: FloatArray,
    cc: FloatArray,
    alpha: FloatArray,
    co: FloatArray,
    pixels: FloatArray,
    n: int,
    used: NDArray[np.bool_],
    loss: int,
    inv_f2: float,
    H: FloatArray,
    g: FloatArray,
    r: FloatArray,
    J: FloatArray,
    depth: FloatArray,
) -> float:
    """Robust cost at X of point n's used views; writes the IRLS normal equations H (3, 3),
    g (3,) and the residuals r (V, 2), Jacobians J (V, 2, 3), depths (V,) (unused views:
    0, 0, +inf). A non-finite coordinate of X is taken as 0."""
    Xs = np.empty(3)
    for k in range(3):
        Xs[k] = X[k] if math.isfinite(X[k]) else 0.0
    H[:] = 0.0
    g[:] = 0.0
    c = 0.0
    pix = np.empty(2)
    for v in range(used.shape[0]):
        if not used[v]:
            r[v] = 0.0
            J[v] = 0.0
            depth[v] = np.inf
            continue
        depth[v] = project_view(Xs, A, b, fc, cc, alpha, co, v, pix, J[v])
        r[v, 0] = pix[0] - pixels[v, n, 0]
        r[v, 1] = pix[1] - pixels[v, n, 1]
        s = (r[v, 0] * r[v, 0] + r[v, 1] * r[v, 1]) * inv_f2
        if loss == 0:
            root = math.sqrt(1.0 + s)
            rho, w = 2.0 * (root - 1.0), 1.0 / root
        elif loss == 1:
            if s > 1.0:
                root = math.sqrt(s)
                rho, w = 2.0 * root - 1.0, 1.0 / root
            else:
                rho, w = s, 1.0
        else:
            rho, w = s, 1.0
        c += rho
        for i in range(2):
            for a_ in range(3):
                wj = w * J[v, i, a_]
                g[a_] += wj * r[v, i]
                for b_ in range(3):
                    H[a_, b_] += wj * J[v, i, b_]
    return c


@_jit
def refine_point(
    X0: FloatArray,
    A: FloatArray,
    b: FloatArray,
    fc: FloatArray,
    cc: FloatArray,
    alpha: FloatArray,
    co: FloatArray,
    pixels: FloatArray,
    n: int,
    used: NDArray[np.bool_],
    loss: int,
    f_scale_px: float,
    iterations: int,
    xtol: float,
    r: FloatArray,
    J: FloatArray,
    depth: FloatArray,
) -> FloatArray:
    """Levenberg-Marquardt (module note) of point n from X0 (3,) over its used views (V,) of
    pixels (V, N, 2); returns X (3,) and leaves r, J, depth as `_cost` writes them at X."""
    V = used.shape[0]
    X = X0.copy()
    ok = math.isfinite(X[0]) and math.isfinite(X[1]) and math.isfinite(X[2])
    lam = 1e-3
    inv_f2 = 1.0 / (f_scale_px * f_scale_px)
    H, g = np.empty((3, 3)), np.empty(3)
    Hn, gn = np.empty((3, 3)), np.empty(3)
    rn, Jn, dn = np.empty((V, 2)), np.empty((V, 2, 3)), np.empty(V)
    Hd, step, Xn = np.empty((3, 3)), np.empty(3), np.empty(3)
    c = _cost(X, A, b, fc, cc, alpha, co, pixels, n, used, loss, inv_f2, H, g, r, J, depth)
    for _ in range(iterations):
        if not ok:
            break
        scale = (H[0, 0] + H[1, 1] + H[2, 2]) / 3.0
        Hd[:] = H
        for k in range(3):
            Hd[k, k] += lam * scale
        if not _solve3(Hd, -g, step):
            break
        norm_step = math.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2)
        norm_X = math.sqrt(X[0] ** 2 + X[1] ** 2 + X[2] ** 2)
        if norm_step <= xtol * (1.0 + norm_X):
            break
        for k in range(3):
            Xn[k] = X[k] + step[k]
        cn = _cost(Xn, A, b, fc, cc, alpha, co, pixels, n, used, loss, inv_f2, Hn, gn, rn, Jn, dn)
        if cn <= c:
            X[:] = Xn
            c = cn
            H[:] = Hn
            g[:] = gn
            r[:] = rn
            J[:] = Jn
            depth[:] = dn
            lam *= 0.3
        else:
            lam *= 10.0
    return X


@_jit
def _dlt(Mn: FloatArray, xn: FloatArray, used: NDArray[np.bool_]) -> FloatArray:
    """`_dlt_homogeneous` divided by its fourth coordinate -> (3,)."""
    h = _dlt_homogeneous(Mn, xn, used)
    out = np.empty(3)
    for j in range(3):
        out[j] = h[j] / h[3]
    return out


@_jit
def _dlt_homogeneous(Mn: FloatArray, xn: FloatArray, used: NDArray[np.bool_]) -> FloatArray:
    """DLT of the used views' normalized coordinates xn (V, 2) with Mn (V, 3, 4) -> the unit
    homogeneous point (4,), as dlt.triangulate_dlt_homogeneous up to sign: the right singular
    vector of the smallest singular value of the rows x Mn[2] - Mn[0], y Mn[2] - Mn[1],
    computed as the eigenvector of the smallest eigenvalue of their 4 x 4 normal matrix by
    cyclic Jacobi rotations (accurate for symmetric matrices, and no LAPACK call)."""
    S = np.zeros((4, 4))
    row = np.empty(4)
    for v in range(used.shape[0]):
        if not used[v]:
            continue
        for i in range(2):
            for j in range(4):
                row[j] = xn[v, i] * Mn[v, 2, j] - Mn[v, i, j]
            for a_ in range(4):
                for b_ in range(4):
                    S[a_, b_] += row[a_] * row[b_]
    E = np.eye(4)
    for _ in range(30):
        off = 0.0
        diag = 0.0
        for p in range(4):
            diag += S[p, p] * S[p, p]
            for q in range(p + 1, 4):
                off += S[p, q] * S[p, q]
        if not off > 1e-34 * diag:
            break
        for p in range(3):
            for q in range(p + 1, 4):
                if S[p, q] == 0.0:
                    continue
                theta = (S[q, q] - S[p, p]) / (2.0 * S[p, q])
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                for k in range(4):  # S <- J^T S J, columns then rows
                    skp, skq = S[k, p], S[k, q]
                    S[k, p] = c * skp - sn * skq
                    S[k, q] = sn * skp + c * skq
                for k in range(4):
                    spk, sqk = S[p, k], S[q, k]
                    S[p, k] = c * spk - sn * sqk
                    S[q, k] = sn * spk + c * sqk
                for k in range(4):
                    ekp, ekq = E[k, p], E[k, q]
                    E[k, p] = c * ekp - sn * ekq
                    E[k, q] = sn * ekp + c * ekq
    m = 0
    for k in range(1, 4):
        if S[k, k] < S[m, m]:
            m = k
    out = np.empty(4)  # unit, as the SVD's
    for j in range(4):
        out[j] = E[j, m]
    return out


@_jit
def robust_points(
    A: FloatArray,
    b: FloatArray,
    Mn: FloatArray,
    fc: FloatArray,
    cc: FloatArray,
    alpha: FloatArray,
    co: FloatArray,
    pixels: FloatArray,
    loss: int,
    f_scale_px: float,
    outlier_px: float,
    max_outliers: int,
    pixel_sigma: float,
    iterations: int,
    xtol: float,
) -> tuple[FloatArray, NDArray[np.bool_], FloatArray, FloatArray]:
    """``robust`` for N points of V views (module note). pixels (V, N, 2), NaN where a view
    did not see a point; a point seen in fewer than two views gives nan. Returns positions (N, 3),
    views used (N, V), reprojection rms (N,) px (nan where no position) and covariance
    (N, 3, 3) m^2."""
    V, N = pixels.shape[0], pixels.shape[1]
    X_out = np.full((N, 3), np.nan)
    used_out = np.zeros((N, V), dtype=np.bool_)
    rms_out = np.full(N, np.nan)
    cov_out = np.zeros((N, 3, 3))
    xn = np.empty((V, 2))
    r, J, depth = np.empty((V, 2)), np.empty((V, 2, 3)), np.empty(V)
    best_r, best_J = np.zeros((V, 2)), np.zeros((V, 2, 3))
    lvl_r, lvl_J = np.zeros((V, 2)), np.zeros((V, 2, 3))
    best_X, lvl_X = np.empty(3), np.empty(3)
    cand = np.zeros(V, dtype=np.bool_)
    best_used = np.zeros(V, dtype=np.bool_)
    lvl_used = np.zeros(V, dtype=np.bool_)
    views = np.empty(V, dtype=np.int64)
    comb = np.empty(V, dtype=np.int64)
    for n in range(N):
        m = 0
        for v in range(V):
            if math.isfinite(pixels[v, n, 0]) and math.isfinite(pixels[v, n, 1]):
                views[m] = v
                m += 1
                xn[v, 0], xn[v, 1] = undistort_view(
                    pixels[v, n, 0], pixels[v, n, 1], fc, cc, alpha, co, v
                )
        best_X[:] = np.nan
        best_used[:] = False
        best_r[:] = 0.0
        best_J[:] = 0.0
        full_rms = np.inf
        for drop in range(max_outliers + 1):
            size = m - drop
            if size < 2:
                break
            lvl_rms = np.inf
            lvl_X[:] = np.nan
            lvl_used[:] = False
            lvl_r[:] = 0.0
            lvl_J[:] = 0.0
            for i in range(size):  # the first combination of `size` of the m views
                comb[i] = i
            while True:
                cand[:] = False
                for i in range(size):
                    cand[views[comb[i]]] = True
                X0 = _dlt(Mn, xn, cand)
                X = refine_point(
                    X0, A, b, fc, cc, alpha, co, pixels, n, cand, loss, f_scale_px,
                    iterations, xtol, r, J, depth,
                )  # fmt: skip
                rms = np.inf
                front = True
                for v in range(V):
                    if not depth[v] > 0.0:  # NaN too
                        front = False
                if front and math.isfinite(X[0] + X[1] + X[2]):
                    ss = 0.0
                    for v in range(V):
                        ss += r[v, 0] * r[v, 0] + r[v, 1] * r[v, 1]
                    rms = math.sqrt(ss / size)
                if rms < lvl_rms:
                    lvl_rms = rms
                    lvl_X[:] = X
                    lvl_used[:] = cand
                    lvl_r[:] = r
                    lvl_J[:] = J
                # the next combination in lexicographic order, or done
                i = size - 1
                while i >= 0 and comb[i] == m - size + i:
                    i -= 1
                if i < 0:
                    break
                comb[i] += 1
                for j in range(i + 1, size):
                    comb[j] = comb[j - 1] + 1
            if drop == 0:
                full_rms = lvl_rms
            accept = lvl_rms <= outlier_px and (drop == 0 or lvl_rms < 0.5 * full_rms)
            if accept or drop == 0:
                best_X[:] = lvl_X
                best_used[:] = lvl_used
                best_r[:] = lvl_r
                best_J[:] = lvl_J
            if accept:
                break
        X_out[n] = best_X
        used_out[n] = best_used
        H = np.zeros((3, 3))
        ss = 0.0
        k = 0
        for v in range(V):
            if best_used[v]:
                k += 1
                ss += best_r[v, 0] * best_r[v, 0] + best_r[v, 1] * best_r[v, 1]
                for i in range(2):
                    for a_ in range(3):
                        for b_ in range(3):
                            H[a_, b_] += best_J[v, i, a_] * best_J[v, i, b_]
        if math.isfinite(best_X[0] + best_X[1] + best_X[2]):
            rms_out[n] = math.sqrt(ss / k)
        cov_out[n] = pixel_sigma**2 * covariance_inverse(H)
    return X_out, used_out, rms_out, cov_out


@_jit
def robust_group(
    A: FloatArray,
    b: FloatArray,
    Mn: FloatArray,
    fc: FloatArray,
    cc: FloatArray,
    alpha: FloatArray,
    co: FloatArray,
    views: FloatArray,
    t_group: float,
    compensate: bool,
    loss: int,
    f_scale_px: float,
    outlier_px: float,
    max_outliers: int,
    pixel_sigma: float,
    iterations: int,
    xtol: float,
) -> tuple[FloatArray, NDArray[np.bool_], float, FloatArray]:
    """One group's point by ``robust``: its V views (V, 6) as rows (u, v px, t s,
    neighbour u, v px, neighbour t s; NaN for no neighbour), moved to t_group first when
    `compensate` (`compensate_views`, at most one key-frame interval), then `robust_points`
    of that one point. Returns position (3,), views used (V,), rms px and covariance (3, 3)."""
    V = views.shape[0]
    pixels = np.empty((V, 1, 2))
    for v in range(V):
        pixels[v, 0, 0], pixels[v, 0, 1] = views[v, 0], views[v, 1]
    if compensate:
        moved = compensate_views(
            views[:, 0:2], views[:, 2], views[:, 3:5], views[:, 5], np.full(V, t_group), 1.0
        )
        for v in range(V):
            pixels[v, 0, 0], pixels[v, 0, 1] = moved[v, 0], moved[v, 1]
    X, used, rms, cov = robust_points(
        A, b, Mn, fc, cc, alpha, co, pixels, loss, f_scale_px, outlier_px, max_outliers,
        pixel_sigma, iterations, xtol,
    )  # fmt: skip
    return X[0], used[0], rms[0], cov[0]


@_jit
def covariance_inverse(H: FloatArray) -> FloatArray:
    """(J^T J)^-1 of H = J^T J (3, 3, symmetric): the inverse by cofactors, or the
    pseudo-inverse when |det H| is at most 1e-9 (trace(H) / 3)^3."""
    c00 = H[1, 1] * H[2, 2] - H[1, 2] * H[2, 1]
    c01 = H[1, 2] * H[2, 0] - H[1, 0] * H[2, 2]
    c02 = H[1, 0] * H[2, 1] - H[1, 1] * H[2, 0]
    det = H[0, 0] * c00 + H[0, 1] * c01 + H[0, 2] * c02
    scale = (H[0, 0] + H[1, 1] + H[2, 2]) / 3.0
    if not abs(det) > 1e-9 * scale**3:
        out: FloatArray = np.linalg.pinv(H)  # type: ignore[assignment]
        return out
    inv = np.empty((3, 3))
    inv[0, 0] = c00 / det
    inv[1, 0] = c01 / det
    inv[2, 0] = c02 / det
    inv[0, 1] = (H[0, 2] * H[2, 1] - H[0, 1] * H[2, 2]) / det
    inv[1, 1] = (H[0, 0] * H[2, 2] - H[0, 2] * H[2, 0]) / det
    inv[2, 1] = (H[0, 1] * H[2, 0] - H[0, 0] * H[2, 1]) / det
    inv[0, 2] = (H[0, 1] * H[1, 2] - H[0, 2] * H[1, 1]) / det
    inv[1, 2] = (H[0, 2] * H[1, 0] - H[0, 0] * H[1, 2]) / det
    inv[2, 2] = (H[0, 0] * H[1, 1] - H[0, 1] * H[1, 0]) / det
    return inv


@_jit
def refine_points(
    A: FloatArray,
    b: FloatArray,
    fc: FloatArray,
    cc: FloatArray,
    alpha: FloatArray,
    co: FloatArray,
    pixels: FloatArray,
    used: NDArray[np.bool_],
    X0: FloatArray,
    loss: int,
    f_scale_px: float,
    iterations: int,
    xtol: float,
) -> FloatArray:
    """`refine_point` for each of N points: pixels (V, N, 2), used (N, V), X0 (N, 3) -> (N, 3)."""
    V, N = pixels.shape[0], pixels.shape[1]
    out = np.empty((N, 3))
    r, J, depth = np.empty((V, 2)), np.empty((V, 2, 3)), np.empty(V)
    for n in range(N):
        out[n] = refine_point(
            X0[n], A, b, fc, cc, alpha, co, pixels, n, used[n], loss, f_scale_px,
            iterations, xtol, r, J, depth,
        )  # fmt: skip
    return out


@_jit
def compensate_views(
    pixels: FloatArray,
    t: FloatArray,
    neighbour_pixels: FloatArray,
    neighbour_t: FloatArray,
    t_group: FloatArray,
    max_fraction: float,
) -> FloatArray:
    """Motion compensation of K pixels (K, 2) sampled at t (K,) towards their neighbour key
    frames (K, 2) at neighbour_t (K,), to t_group (K,): p + f (p_n - p) with f = (t_group - t)
    / (t_n - t) clipped to [-max_fraction, max_fraction]; a non-finite f or neighbour pixel
    leaves p unchanged (triangulation.compensate_motion's note)."""
    out = pixels.copy()
    for k in range(pixels.shape[0]):
        dt = neighbour_t[k] - t[k]
        frac = (t_group[k] - t[k]) / dt if dt != 0.0 else math.nan
        nu, nv = neighbour_pixels[k, 0], neighbour_pixels[k, 1]
        if math.isfinite(frac) and math.isfinite(nu) and math.isfinite(nv):
            frac = min(max(frac, -max_fraction), max_fraction)
            out[k, 0] = pixels[k, 0] + frac * (nu - pixels[k, 0])
            out[k, 1] = pixels[k, 1] + frac * (nv - pixels[k, 1])
    return out


@_jit
def _checked_dlt(
    A: FloatArray,
    b: FloatArray,
    Mn: FloatArray,
    fc: FloatArray,
    cc: FloatArray,
    alpha: FloatArray,
    co: FloatArray,
    pixels: FloatArray,
    xn: FloatArray,
    used: NDArray[np.bool_],
    X: FloatArray,
) -> tuple[float, bool]:
    """The DLT point of the used views (pixels (V, 2) and their undistorted normalized
    coordinates xn (V, 2)) written to X (3,), its largest reprojection error (px) over the
    used views, in view order, and whether it is usable (`dlt_max_reprojection`)."""
    h = _dlt_homogeneous(Mn, xn, used)
    if abs(h[3]) < 1e-12:
        X[:] = np.nan
        return np.inf, False
    for j in range(3):
        X[j] = h[j] / h[3]
    pix, J = np.empty(2), np.empty((2, 3))
    worst = 0.0
    for v in range(used.shape[0]):
        if not used[v]:
            continue
        if not project_view(X, A, b, fc, cc, alpha, co, v, pix, J) > 0.0:
            return np.inf, False
        worst = max(worst, math.hypot(pix[0] - pixels[v, 0], pix[1] - pixels[v, 1]))
    return worst, True


@_jit
def dlt_max_reprojection(
    A: FloatArray,
    b: FloatArray,
    Mn: FloatArray,
    fc: FloatArray,
    cc: FloatArray,
    alpha: FloatArray,
    co: FloatArray,
    pixels: FloatArray,
) -> tuple[FloatArray, float, bool]:
    """The DLT point (3,) of V views' pixels (V, 2), its largest reprojection error (px), and
    whether it is usable: False when the homogeneous solution's fourth coordinate is below
    1e-12 in magnitude or the point is not in front of every camera."""
    V = pixels.shape[0]
    xn = np.empty((V, 2))
    for v in range(V):
        xn[v, 0], xn[v, 1] = undistort_view(pixels[v, 0], pixels[v, 1], fc, cc, alpha, co, v)
    X = np.empty(3)
    worst, ok = _checked_dlt(A, b, Mn, fc, cc, alpha, co, pixels, xn, np.ones(V, np.bool_), X)
    return X, worst, ok


@_jit
def consistent_points(
    A: FloatArray,
    b: FloatArray,
    Mn: FloatArray,
    fc: FloatArray,
    cc: FloatArray,
    alpha: FloatArray,
    co: FloatArray,
    blocks: FloatArray,
    counts: NDArray[np.int64],
    max_reproj_px: float,
) -> tuple[FloatArray, FloatArray, NDArray[np.int64]]:
    """`dlt_max_reprojection` of every combination of one block or none per view that uses
    at least two views, in the order of itertools.product over each view's options (its
    blocks, then none; the last view fastest): V views' block centres blocks (V, B, 2) px,
    view v having counts[v] of them. Returns the usable combinations whose largest
    reprojection error is not above max_reproj_px: points (C, 3), errors (C,) px and the
    combinations (C, V), the block of each view or -1 for none. The same arithmetic as
    `dlt_max_reprojection` on the used views alone, so the same bits."""
    V = blocks.shape[0]
    xn_all = np.empty((V, blocks.shape[1], 2))
    total = 1
    for v in range(V):
        total *= counts[v] + 1
        for k in range(counts[v]):
            xn_all[v, k, 0], xn_all[v, k, 1] = undistort_view(
                blocks[v, k, 0], blocks[v, k, 1], fc, cc, alpha, co, v
            )
    X_out = np.empty((total, 3))
    err_out = np.empty(total)
    combo_out = np.empty((total, V), dtype=np.int64)
    digit = np.zeros(V, dtype=np.int64)
    used = np.zeros(V, dtype=np.bool_)
    pix, xn, X = np.zeros((V, 2)), np.zeros((V, 2)), np.empty(3)
    c = 0
    for _ in range(total):
        n = 0
        for v in range(V):
            used[v] = digit[v] < counts[v]
            if used[v]:
                n += 1
                k = digit[v]
                pix[v, 0], pix[v, 1] = blocks[v, k, 0], blocks[v, k, 1]
                xn[v, 0], xn[v, 1] = xn_all[v, k, 0], xn_all[v, k, 1]
        if n >= 2:
            worst, ok = _checked_dlt(A, b, Mn, fc, cc, alpha, co, pix, xn, used, X)
            if ok and not worst > max_reproj_px:
                X_out[c] = X
                err_out[c] = worst
                for v in range(V):
                    combo_out[c, v] = digit[v] if used[v] else -1
                c += 1
        v = V - 1  # the next combination: the last view's option first
        while v >= 0:
            digit[v] += 1
            if digit[v] <= counts[v]:
                break
            digit[v] = 0
            v -= 1
    return X_out[:c], err_out[:c], combo_out[:c]
