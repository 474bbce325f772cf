"""Wand calibration: camera poses from the views of one helmet walked through the room.

The maths behind `wmsn-gateway calibrate wand` (docs/cameras.md, "Wand calibration"); no I/O.
Input: `WandSample`s, one per synchronised view group of the helmet's signature (the
pipeline's groups: decode, time sync and clustering are the gateway's own), each with the
helmet's pixel in every camera that saw it; each camera's intrinsics and distortion (from
CAMERAS.json, or the PIXY's nominal ones); and the positions of three or more floor marks
the helmet was held still on, in the order they were visited.

Steps:

1. Pixels -> undistorted normalized coordinates with each camera's distortion.
2. Still segments: runs of samples where every camera's pixel stays within `still_px` of
   the run's first sample for at least `still_s`; the last len(points) runs are the marks,
   in order (the walk comes first); a run's samples but its first and last are the mark's.
3. Relative poses: the essential matrix of the camera pair with the most common samples
   (normalised 8-point algorithm with RANSAC, the decomposition with the most points in
   front), points triangulated; every further camera is chained to the registered camera it
   shares most samples with: its essential matrix gives the rotation and the translation's
   direction, the scale comes from the points already triangulated (linear least squares).
4. Bundle adjustment: scipy.optimize.least_squares over every camera's pose (the first's
   fixed; focal length and k1 optionally free) and every sample's 3D point, pixel residuals,
   a sparse Jacobian (jac_sparsity) and a soft-L1 loss (scale 1.5 px).
5. A first world frame: the marks triangulated from their median pixels are mapped onto
   POINTS.json by a similarity (Umeyama: scale, rotation, translation).
6. The world-frame adjustment, the same bundle adjustment with every camera's pose free and
   the marks fixed at their POINTS.json positions: each view of a mark during its hold is a
   residual of that known point (a hold seen by one camera at a time counts too), the walk's
   samples keep their own points. Scale and frame then come from every pixel of the holds
   weighted as the walk's pixels are (maximum likelihood under the same pixel noise), not
   from four triangulated points weighted alike whatever their views' geometry.

`cut_sphere_pixel` gives the helmet's pixel from a box the image border cut on one side
(the caller's choice: `calibrate wand` uses it for every such box).

Guarantees: a camera that shares fewer than 8 samples with the registered cameras is refused
with a sentence naming it; the report gives each camera's reprojection RMS (walk and marks),
the marks' distances (mm) from POINTS.json when triangulated with the calibrated cameras,
and the part of the room each camera pair saw (the bounding box of their common points).
Not handled: more than one moving signature at once (the caller picks the signature), a
wand moved during a hold; POINTS.json is taken as exact (an error in a measured mark goes
into the poses).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.optimize
import scipy.sparse
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gateway.calibration.cameras import CalibrationError
from gateway.geometry.camera import CameraModel

FloatArray = NDArray[np.float64]

MIN_COMMON = 8
RANSAC_ITERATIONS = 500
LOSS_SCALE_PX = 1.5


@dataclass(frozen=True, slots=True)
class WandSample:
    """The helmet at instant t (s): {camera id: pixel (u, v)}."""

    t: float
    pixels: Mapping[int, tuple[float, float]]


@dataclass(frozen=True, slots=True, eq=False)
class WandResult:
    """Calibrated cameras (world frame of POINTS.json) and the report."""

    cameras: dict[int, CameraModel]
    rms_px: dict[int, float]
    n_points: dict[int, int]
    mark_residuals_mm: list[float]
    mark_times: list[tuple[float, float]]
    pair_coverage: dict[tuple[int, int], tuple[FloatArray, FloatArray, int]]
    points: FloatArray  # (N, 3) the samples' positions in the world
    warnings: tuple[str, ...]


# -- two-view geometry ---------------------------------------------------------------------------


def essential_8point(x1: FloatArray, x2: FloatArray) -> FloatArray:
    """E (3, 3) with x2h^T E x1h = 0 from N >= 8 normalized pairs (N, 2) (Hartley-normalised
    8-point, projected onto the essential manifold: singular values (1, 1, 0))."""

    def norm(p: FloatArray) -> FloatArray:
        c = p.mean(axis=0)
        d = float(np.mean(np.linalg.norm(p - c, axis=1))) or 1.0
        s = math.sqrt(2.0) / d
        return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])

    T1, T2 = norm(x1), norm(x2)
    a = np.hstack([x1, np.ones((len(x1), 1))]) @ T1.T
    b = np.hstack([x2, np.ones((len(x2), 1))]) @ T2.T
    A = np.einsum("ni,nj->nij", b, a).reshape(len(a), 9)
    _, _, vt = np.linalg.svd(A)
    F = vt[-1].reshape(3, 3)
    E = T2.T @ F @ T1
    U, _, Vt = np.linalg.svd(E)
    out: FloatArray = U @ np.diag([1.0, 1.0, 0.0]) @ Vt
    return out


def _sampson(E: FloatArray, x1: FloatArray, x2: FloatArray) -> FloatArray:
    a = np.hstack([x1, np.ones((len(x1), 1))])
    b = np.hstack([x2, np.ones((len(x2), 1))])
    Ea, Etb = a @ E.T, b @ E
    num = np.sum(b * Ea, axis=1) ** 2
    den = Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2
    out: FloatArray = num / np.maximum(den, 1e-300)
    return out


def triangulate_pair(P1: FloatArray, P2: FloatArray, x1: FloatArray, x2: FloatArray) -> FloatArray:
    """Linear (DLT) triangulation of N normalized pairs with (3, 4) normalized projections."""
    A = np.stack(
        [
            x1[:, 0:1] * P1[2] - P1[0],
            x1[:, 1:2] * P1[2] - P1[1],
            x2[:, 0:1] * P2[2] - P2[0],
            x2[:, 1:2] * P2[2] - P2[1],
        ],
        axis=1,
    )
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1]
    out: FloatArray = X[:, :3] / X[:, 3:4]
    return out


def relative_pose(
    x1: FloatArray, x2: FloatArray, threshold: float, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """(R, t unit, inliers): camera 2's pose relative to camera 1 (X2 = R X1 + t) from N
    normalized pairs, RANSAC over the 8-point algorithm (Sampson distance below
    `threshold`^2), then the decomposition of E with the most points in front of both."""
    n = len(x1)
    best: NDArray[np.bool_] = np.ones(n, dtype=bool)
    best_count = -1
    for _ in range(RANSAC_ITERATIONS if n > 8 else 1):
        pick = rng.choice(n, size=8, replace=False) if n > 8 else np.arange(n)
        E = essential_8point(x1[pick], x2[pick])
        inl = _sampson(E, x1, x2) < threshold**2
        if int(inl.sum()) > best_count:
            best, best_count = inl, int(inl.sum())
    E = essential_8point(x1[best], x2[best])
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    choice: tuple[int, FloatArray, FloatArray] | None = None
    for R in (U @ W @ Vt, U @ W.T @ Vt):
        for t in (U[:, 2], -U[:, 2]):
            P2 = np.hstack([R, t[:, None]])
            X = triangulate_pair(P1, P2, x1[best], x2[best])
            front = int(np.sum((X[:, 2] > 0) & ((X @ R.T + t)[:, 2] > 0)))
            if choice is None or front > choice[0]:
                choice = (front, R, t)
    assert choice is not None
    return choice[1], choice[2], best


def umeyama(src: FloatArray, dst: FloatArray) -> tuple[float, FloatArray, FloatArray]:
    """(s, R, T) minimising |dst - (s R src + T)|^2 over N >= 3 points (N, 3) (Umeyama 1991,
    a proper rotation)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    var = float(np.mean(np.sum(a * a, axis=1)))
    s = float(np.trace(np.diag(S) @ D)) / var
    return s, R, md - s * R @ ms


# -- blobs cut by the image border ---------------------------------------------------------------

SILHOUETTE_SAMPLES = 96


def _sphere_box(camera: CameraModel, q: FloatArray) -> FloatArray:
    """(u_min, v_min, u_max, v_max) pixels of the image of a sphere whose centre lies along
    normalized direction (q[0], q[1], 1) and which subtends the half-angle atan(q[2]): the
    distorted image of its silhouette cone."""
    d = np.array([q[0], q[1], 1.0])
    d /= np.linalg.norm(d)
    e1 = np.cross(d, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    a = math.atan(abs(float(q[2])))
    phi = np.linspace(0.0, 2.0 * math.pi, SILHOUETTE_SAMPLES, endpoint=False)
    rim = math.cos(a) * d + math.sin(a) * (np.outer(np.cos(phi), e1) + np.outer(np.sin(phi), e2))
    px = camera.normalized_to_pixels(rim[:, :2] / rim[:, 2:3])
    return np.array([px[:, 0].min(), px[:, 1].min(), px[:, 0].max(), px[:, 1].max()])


def cut_sphere_pixel(
    camera: CameraModel, box: tuple[float, float, float, float], cut: tuple[bool, bool, bool, bool]
) -> tuple[float, float]:
    """The pixel (u, v) of a sphere's centre from its image box (u_min, v_min, u_max, v_max)
    when the image border cut one side of it (cut: left, top, right, bottom; exactly one
    true). The three uncut edges fix the sphere's direction and angular size: the box of its
    silhouette cone through the camera's lens distortion is fitted to them (Gauss-Newton), and
    the centre's direction is projected. A border box's centre re-centred by half the other
    axis' extent, as if the image were a circle, is off by a few tenths of a pixel outwards
    at the borders of a lens with barrel distortion; this is not."""
    b = np.asarray(box, dtype=np.float64)
    keep = np.array([not c for c in cut])
    if int(keep.sum()) != 3:
        raise ValueError("cut_sphere_pixel needs exactly one cut side")
    # start: the box re-centred as a circle of the uncut axis' extent
    w, h = b[2] - b[0], b[3] - b[1]
    u, v = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
    if cut[0]:
        u = b[2] - h / 2
    elif cut[2]:
        u = b[0] + h / 2
    elif cut[1]:
        v = b[3] - w / 2
    else:
        v = b[1] + w / 2
    x0 = camera.undistort(np.array([[u, v]])).reshape(2)
    q = np.array([x0[0], x0[1], max(w, h) / (camera.fc[0] + camera.fc[1])])
    for _ in range(8):
        r = (_sphere_box(camera, q) - b)[keep]
        Jm = np.empty((3, 3))
        for j in range(3):
            dq = np.zeros(3)
            dq[j] = 1e-6
            Jm[:, j] = ((_sphere_box(camera, q + dq) - _sphere_box(camera, q - dq))[keep]) / 2e-6
        step = np.linalg.lstsq(Jm, -r, rcond=None)[0]
        q = q + step
        if float(np.max(np.abs(step[:2]))) * camera.fc[0] < 1e-4:
            break
    out = camera.normalized_to_pixels(q[None, :2]).reshape(2)
    return float(out[0]), float(out[1])


# -- still segments ------------------------------------------------------------------------------


def still_segments(
    samples: Sequence[WandSample], still_px: float = 4.0, still_s: float = 2.0
) -> list[list[int]]:
    """Runs of sample indices during which every camera's pixel stays within still_px of its
    first pixel in the run (a sample of other cameras only neither breaks nor proves a run; a
    gap of more than still_s between samples ends it), lasting >= still_s."""
    runs: list[list[int]] = []
    i = 0
    n = len(samples)
    while i < n:
        ref = dict(samples[i].pixels)
        j = i + 1
        while j < n and samples[j].t - samples[j - 1].t <= still_s:
            p = samples[j].pixels
            if any(
                math.hypot(p[c][0] - ref[c][0], p[c][1] - ref[c][1]) > still_px
                for c in p
                if c in ref
            ):
                break
            for c in p:
                ref.setdefault(c, p[c])
            j += 1
        if samples[j - 1].t - samples[i].t >= still_s:
            runs.append(list(range(i, j)))
            i = j
        else:
            i += 1
    return runs


def triangulate_views(P: list[FloatArray], x: list[FloatArray]) -> FloatArray:
    """One point (3,) from >= 2 normalized projections (3, 4) and coordinates (2,) (DLT)."""
    A = np.vstack(
        [
            np.stack([xi[0] * Pi[2] - Pi[0], xi[1] * Pi[2] - Pi[1]])
            for Pi, xi in zip(P, x, strict=True)
        ]
    )
    _, _, vt = np.linalg.svd(A)
    out: FloatArray = vt[-1, :3] / vt[-1, 3]
    return out


# -- the calibration -----------------------------------------------------------------------------


def _project(
    rv: FloatArray,
    t: FloatArray,
    f_scale: FloatArray,
    k1: FloatArray,
    base: list[CameraModel],
    cam_idx: NDArray[np.intp],
    X: FloatArray,
) -> FloatArray:
    """Pixels (M, 2) of points X (M, 3) in cameras cam_idx (M,) with poses (C, 3) rotvecs and
    (C, 3) t, focal scale (C,) and k1 (C,) over the base intrinsics (skew alpha_c included,
    as CameraModel.project)."""
    R = Rotation.from_rotvec(rv).as_matrix()[cam_idx]
    Xc = np.einsum("mij,mj->mi", R, X) + t[cam_idx]
    x = Xc[:, 0] / Xc[:, 2]
    y = Xc[:, 1] / Xc[:, 2]
    kc = np.array([b.kc for b in base])[cam_idx]
    fc = np.array([b.fc for b in base])[cam_idx] * f_scale[cam_idx, None]
    cc = np.array([b.cc for b in base])[cam_idx]
    r2 = x * x + y * y
    k1m = k1[cam_idx]
    radial = 1.0 + r2 * (k1m + r2 * (kc[:, 1] + r2 * kc[:, 4]))
    p1, p2 = kc[:, 2], kc[:, 3]
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    alpha = np.array([b.alpha_c for b in base])[cam_idx]
    return np.stack([fc[:, 0] * (xd + alpha * yd) + cc[:, 0], fc[:, 1] * yd + cc[:, 1]], axis=1)


def _models(
    base: list[CameraModel],
    rv: FloatArray,
    t: FloatArray,
    f_scale: FloatArray,
    k1: FloatArray,
) -> list[CameraModel]:
    """CameraModels of poses (C, 3) rotvecs and (C, 3) t with focal scale and k1 (C,)."""
    return [
        CameraModel(
            (b.fc[0] * float(f_scale[k]), b.fc[1] * float(f_scale[k])),
            b.cc,
            b.alpha_c,
            (float(k1[k]), *b.kc[1:]),
            Rotation.from_rotvec(rv[k]).as_matrix(),
            t[k],
            b.image_size,
        )
        for k, b in enumerate(base)
    ]


def _triangulate_marks(
    holds: list[list[int]],
    samples: Sequence[WandSample],
    col: Mapping[int, int],
    models: list[CameraModel],
) -> FloatArray:
    """(K, 3): each hold's point, triangulated from every camera's median pixel over it."""
    out = []
    for hold in holds:
        Ps, xs = [], []
        for cid, k in col.items():
            px_k = [samples[i].pixels[cid] for i in hold if cid in samples[i].pixels]
            if px_k:
                Ps.append(models[k].Rt)
                xs.append(models[k].undistort(np.median(np.array(px_k), axis=0)).reshape(2))
        out.append(triangulate_views(Ps, xs))
    return np.array(out)


def _bundle_adjust(
    base: list[CameraModel],
    start: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    free: list[int],
    cam_idx: NDArray[np.intp],
    point_idx: NDArray[np.intp],
    px: FloatArray,
    points: FloatArray,
    fixed: FloatArray,
    *,
    free_focal: bool,
    free_k1: bool,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Pixel-reprojection bundle adjustment (soft-L1 at LOSS_SCALE_PX, sparse Jacobian).

    start: poses (C, 3) rotvecs, (C, 3) t, focal scale (C,), k1 (C,); cameras `free` are
    adjusted (with focal scale and k1 when asked), the others kept. Observation m: camera
    cam_idx[m] sees point point_idx[m] at pixel px[m]; points [0, N) are `points` (N, 3),
    adjusted, points [N, N + K) are `fixed` (K, 3), kept. Returns the adjusted rotvecs, t,
    focal scales, k1, points (N, 3) and the pixel residuals (M, 2)."""
    rv0, t0, fs0, k10 = (np.array(v, dtype=np.float64) for v in start)
    N = len(points)
    n_cam = 6 + int(free_focal) + int(free_k1)
    all_pts = np.vstack([points, fixed]) if len(fixed) else np.array(points)

    def unpack(p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        rv, tt, fs, k1 = rv0.copy(), t0.copy(), fs0.copy(), k10.copy()
        q = p[: len(free) * n_cam].reshape(len(free), n_cam)
        rv[free], tt[free] = q[:, 0:3], q[:, 3:6]
        j = 6
        if free_focal:
            fs[free] = q[:, j]
            j += 1
        if free_k1:
            k1[free] = q[:, j]
        pts = all_pts.copy()
        pts[:N] = p[len(free) * n_cam :].reshape(N, 3)
        return rv, tt, fs, k1, pts

    cols = [rv0[free], t0[free]]
    if free_focal:
        cols.append(fs0[free, None])
    if free_k1:
        cols.append(k10[free, None])
    p0 = np.concatenate([np.hstack(cols).reshape(-1), np.asarray(points).reshape(-1)])

    def residuals(p: FloatArray) -> FloatArray:
        rv, tt, fs, k1, pts = unpack(p)
        return (_project(rv, tt, fs, k1, base, cam_idx, pts[point_idx]) - px).reshape(-1)

    M = len(px)
    J = scipy.sparse.lil_matrix((2 * M, len(p0)), dtype=int)
    pos = {k: i for i, k in enumerate(free)}
    off = len(free) * n_cam
    for m in range(M):
        k, i = int(cam_idx[m]), int(point_idx[m])
        if k in pos:
            J[2 * m : 2 * m + 2, pos[k] * n_cam : (pos[k] + 1) * n_cam] = 1
        if i < N:
            J[2 * m : 2 * m + 2, off + 3 * i : off + 3 * i + 3] = 1
    sol = scipy.optimize.least_squares(
        residuals,
        p0,
        jac_sparsity=J,
        loss="soft_l1",
        f_scale=LOSS_SCALE_PX,
        x_scale="jac",
        method="trf",
    )
    rv, tt, fs, k1, pts = unpack(sol.x)
    return rv, tt, fs, k1, pts[:N], sol.fun.reshape(-1, 2)


def calibrate_wand(
    samples: Sequence[WandSample],
    intrinsics: Mapping[int, CameraModel],
    marks: FloatArray,
    *,
    free_focal: bool = False,
    free_k1: bool = False,
    still_px: float = 4.0,
    still_s: float = 2.0,
    seed: int = 0,
) -> WandResult:
    """Camera poses in the frame of `marks` (K, 3) metres from the wand samples; intrinsics:
    {camera id: CameraModel} whose fc, cc, kc are used (their poses are ignored)."""
    marks = np.asarray(marks, dtype=np.float64).reshape(-1, 3)
    if len(marks) < 3:
        raise CalibrationError(f"at least 3 floor points are needed, got {len(marks)}")
    ids = sorted({c for s in samples for c in s.pixels if c in intrinsics})
    if len(ids) < 2:
        raise CalibrationError("the helmet was seen by fewer than two cameras with intrinsics")
    col = {c: k for k, c in enumerate(ids)}
    base = [intrinsics[c] for c in ids]
    multi_idx = [i for i, s in enumerate(samples) if sum(c in col for c in s.pixels) >= 2]
    multi = [samples[i] for i in multi_idx]
    N, C = len(multi), len(ids)
    # observations: (sample, camera, pixel, normalized)
    obs_s, obs_c, obs_px = [], [], []
    for i, s in enumerate(multi):
        for c, p in s.pixels.items():
            if c in col:
                obs_s.append(i)
                obs_c.append(col[c])
                obs_px.append(p)
    s_idx = np.array(obs_s, dtype=np.intp)
    c_idx = np.array(obs_c, dtype=np.intp)
    px = np.array(obs_px, dtype=np.float64).reshape(-1, 2)
    xn = np.empty_like(px)
    for k in range(C):
        sel = c_idx == k
        xn[sel] = base[k].undistort(px[sel])
    table = np.full((N, C, 2), np.nan)
    table[s_idx, c_idx] = xn
    seen = ~np.isnan(table[:, :, 0])
    rng = np.random.default_rng(seed)
    thr = 3.0 / float(np.mean([b.fc[0] for b in base]))
    # 3. the base pair, then chaining
    common = seen.T.astype(int) @ seen.astype(int)
    np.fill_diagonal(common, 0)
    a, b = (int(v) for v in np.unravel_index(int(np.argmax(common)), common.shape))
    if common[a, b] < MIN_COMMON:
        raise CalibrationError(f"no two cameras share {MIN_COMMON} views of the helmet")
    Rs: dict[int, FloatArray] = {int(a): np.eye(3)}
    ts: dict[int, FloatArray] = {int(a): np.zeros(3)}
    both = seen[:, a] & seen[:, b]
    R, t, _ = relative_pose(table[both, a], table[both, b], thr, rng)
    Rs[int(b)], ts[int(b)] = R, t
    X = np.full((N, 3), np.nan)
    X[both] = triangulate_pair(
        np.hstack([np.eye(3), np.zeros((3, 1))]),
        np.hstack([R, t[:, None]]),
        table[both, a],
        table[both, b],
    )
    while len(Rs) < C:
        todo = [k for k in range(C) if k not in Rs]
        score = [
            (int(max(np.sum(seen[:, k] & seen[:, r] & ~np.isnan(X[:, 0])) for r in Rs)), k)
            for k in todo
        ]
        n_common, k = max(score)
        if n_common < MIN_COMMON:
            raise CalibrationError(
                f"camera {ids[k]} shares fewer than {MIN_COMMON} views of the helmet with the "
                "cameras calibrated so far"
            )
        r = max(Rs, key=lambda q: int(np.sum(seen[:, k] & seen[:, q] & ~np.isnan(X[:, 0]))))
        pair = seen[:, k] & seen[:, r]
        Rrel, trel, _ = relative_pose(table[pair, r], table[pair, k], thr, rng)
        known = pair & ~np.isnan(X[:, 0])
        Y = (X[known] @ Rs[r].T + ts[r]) @ Rrel.T  # camera r's points, turned into camera k's axes
        xh = np.hstack([table[known, k], np.ones((int(known.sum()), 1))])
        A = np.cross(xh, trel).reshape(-1)
        B = -np.cross(xh, Y).reshape(-1)
        scale = float(A @ B / (A @ A))
        Rs[k] = Rrel @ Rs[r]
        ts[k] = Rrel @ ts[r] + scale * trel
        # triangulate the samples this camera adds
        new = seen[:, k] & seen[:, r] & np.isnan(X[:, 0])
        if new.any():
            X[new] = triangulate_pair(
                np.hstack([Rs[r], ts[r][:, None]]),
                np.hstack([Rs[k], ts[k][:, None]]),
                table[new, r],
                table[new, k],
            )
    # samples still without a point (seen by two cameras neither of which pairs above)
    for i in (int(v) for v in np.flatnonzero(np.isnan(X[:, 0]))):
        cs = np.flatnonzero(seen[i])
        X[i] = triangulate_pair(
            np.hstack([Rs[cs[0]], ts[cs[0]][:, None]])[None][0],
            np.hstack([Rs[cs[1]], ts[cs[1]][:, None]]),
            table[i : i + 1, cs[0]],
            table[i : i + 1, cs[1]],
        )[0]
    # 4. bundle adjustment in the chain's frame: camera a's pose fixed
    rv0 = np.array([Rotation.from_matrix(Rs[k]).as_rotvec() for k in range(C)])
    t0 = np.array([ts[k] for k in range(C)])
    rv, tt, fs, k1, pts, res = _bundle_adjust(
        base,
        (rv0, t0, np.ones(C), np.array([bm.kc[0] for bm in base])),
        [k for k in range(C) if k != a],
        c_idx,
        s_idx,
        px,
        X,
        np.empty((0, 3)),
        free_focal=free_focal,
        free_k1=free_k1,
    )
    # 5. world frame from the marks: still runs over every sample (one view is enough there)
    runs = still_segments(samples, still_px, still_s)
    runs = [q for q in runs if len({c for i in q for c in samples[i].pixels if c in col}) >= 2]
    if len(runs) < len(marks):
        raise CalibrationError(
            f"found {len(runs)} still segments of the helmet seen by two cameras (held within "
            f"{still_px} px for {still_s} s), but POINTS.json has {len(marks)} points"
        )
    runs = runs[-len(marks) :]
    # the ends of a run may catch the wand arriving or leaving
    holds = [run[1:-1] if len(run) >= 5 else run for run in runs]
    rec = _triangulate_marks(holds, samples, col, _models(base, rv, tt, fs, k1))
    sw, Rw, Tw = umeyama(rec, marks)
    # 6. the world-frame adjustment: every pose free, the marks fixed at POINTS.json
    hold_of = {i: m for m, hold in enumerate(holds) for i in hold}
    walk = [j for j, i in enumerate(multi_idx) if i not in hold_of]
    walk_col = {i: j for j, i in enumerate(walk)}
    w_c, w_p, w_px = [], [], []
    for m in range(len(c_idx)):
        j = walk_col.get(int(s_idx[m]))
        if j is not None:
            w_c.append(int(c_idx[m]))
            w_p.append(j)
            w_px.append(px[m])
    for i, m in hold_of.items():
        for cid, pix in samples[i].pixels.items():
            if cid in col:
                w_c.append(col[cid])
                w_p.append(len(walk) + m)
                w_px.append(pix)
    R_world = [
        Rotation.from_matrix(Rotation.from_rotvec(rv[k]).as_matrix() @ Rw.T) for k in range(C)
    ]
    rv1 = np.array([r.as_rotvec() for r in R_world])
    t1 = np.array([sw * tt[k] - R_world[k].as_matrix() @ Tw for k in range(C)])
    wc_idx = np.array(w_c, dtype=np.intp)
    rv, tt, fs, k1, walk_pts, res = _bundle_adjust(
        base,
        (rv1, t1, fs, k1),
        list(range(C)),
        wc_idx,
        np.array(w_p, dtype=np.intp),
        np.array(w_px, dtype=np.float64).reshape(-1, 2),
        (sw * pts @ Rw.T + Tw)[walk],
        marks,
        free_focal=free_focal,
        free_k1=free_k1,
    )
    models = _models(base, rv, tt, fs, k1)
    cams: dict[int, CameraModel] = {}
    rms: dict[int, float] = {}
    counts: dict[int, int] = {}
    for k, cid in enumerate(ids):
        cams[cid] = models[k]
        sel = wc_idx == k
        rms[cid] = (
            float(np.sqrt(np.mean(np.sum(res[sel] ** 2, axis=1)))) if sel.any() else float("nan")
        )
        counts[cid] = int(sel.sum())
    world_pts = np.empty((N, 3))
    world_pts[walk] = walk_pts
    for j, i in enumerate(multi_idx):
        if i in hold_of:
            world_pts[j] = marks[hold_of[i]]
    rec = _triangulate_marks(holds, samples, col, models)
    mark_res = [float(1000 * np.linalg.norm(rec[i] - marks[i])) for i in range(len(marks))]
    coverage: dict[tuple[int, int], tuple[FloatArray, FloatArray, int]] = {}
    for i in range(C):
        for j in range(i + 1, C):
            m = seen[:, i] & seen[:, j]
            if m.any():
                coverage[(ids[i], ids[j])] = (
                    world_pts[m].min(axis=0),
                    world_pts[m].max(axis=0),
                    int(m.sum()),
                )
    warnings = []
    for cid in ids:
        if rms[cid] > 1.5:
            warnings.append(f"camera {cid}: reprojection RMS {rms[cid]:.2f} px is above 1.5 px")
    if max(mark_res) > 20.0:
        warnings.append(f"a floor point is {max(mark_res):.0f} mm from its POINTS.json position")
    return WandResult(
        cams,
        rms,
        counts,
        mark_res,
        [(samples[q[0]].t, samples[q[-1]].t) for q in runs],
        coverage,
        world_pts,
        tuple(warnings),
    )
