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
   in order (the walk comes first). Their mean coordinates are the marks' observations.
3. Relative poses: the essential matrix of the camera pair with the most common samples
   (normalised 8-point algorithm with RANSAC, the decomposition with the most points in
   front), points triangulated; every further camera is chained to the registered camera it
   shares most samples with: its essential matrix gives the rotation and the translation's
   direction, the scale comes from the points already triangulated (linear least squares).
4. Bundle adjustment: scipy.optimize.least_squares over every camera's pose (the first's
   fixed; focal length and k1 optionally free) and every sample's 3D point, pixel residuals,
   a sparse Jacobian (jac_sparsity) and a soft-L1 loss (scale 1.5 px).
5. The world frame: the marks' triangulated positions are mapped onto POINTS.json by a
   similarity (Umeyama: scale, rotation, translation), which fixes the scale and the frame.

Guarantees: a camera that shares fewer than 8 samples with the registered cameras is refused
with a sentence naming it; the report gives each camera's reprojection RMS, the marks'
residuals (mm) after the similarity and the part of the room each camera pair saw (the
bounding box of their common points). Not handled: more than one moving signature at once
(the caller picks the signature), a wand moved during a hold.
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
    (C, 3) t, focal scale (C,) and k1 (C,) over the base intrinsics."""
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
    return np.stack([fc[:, 0] * xd + cc[:, 0], fc[:, 1] * yd + cc[:, 1]], axis=1)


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
    multi = [s for s in samples if sum(c in col for c in s.pixels) >= 2]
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
    # 4. bundle adjustment: camera a's pose fixed
    free = [k for k in range(C) if k != a]
    n_cam = 6 + int(free_focal) + int(free_k1)

    def unpack(p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        rv = np.zeros((C, 3))
        tt = np.zeros((C, 3))
        fs = np.ones(C)
        k1 = np.array([bm.kc[0] for bm in base])
        q = p[: len(free) * n_cam].reshape(len(free), n_cam)
        rv[free], tt[free] = q[:, 0:3], q[:, 3:6]
        j = 6
        if free_focal:
            fs[free] = q[:, j]
            j += 1
        if free_k1:
            k1[free] = q[:, j]
        rv[a] = Rotation.from_matrix(Rs[a]).as_rotvec()
        tt[a] = ts[a]
        pts = p[len(free) * n_cam :].reshape(N, 3)
        return rv, tt, fs, k1, pts

    p0 = []
    for k in free:
        row = [*Rotation.from_matrix(Rs[k]).as_rotvec(), *ts[k]]
        if free_focal:
            row.append(1.0)
        if free_k1:
            row.append(base[k].kc[0])
        p0 += row
    p0a = np.concatenate([np.array(p0), X.reshape(-1)])

    def residuals(p: FloatArray) -> FloatArray:
        rv, tt, fs, k1, pts = unpack(p)
        return (_project(rv, tt, fs, k1, base, c_idx, pts[s_idx]) - px).reshape(-1)

    M = len(px)
    J = scipy.sparse.lil_matrix((2 * M, len(p0a)), dtype=int)
    pos = {k: i for i, k in enumerate(free)}
    for m in range(M):
        k = int(c_idx[m])
        if k in pos:
            J[2 * m : 2 * m + 2, pos[k] * n_cam : (pos[k] + 1) * n_cam] = 1
        J[
            2 * m : 2 * m + 2,
            len(free) * n_cam + 3 * s_idx[m] : len(free) * n_cam + 3 * s_idx[m] + 3,
        ] = 1
    sol = scipy.optimize.least_squares(
        residuals,
        p0a,
        jac_sparsity=J,
        loss="soft_l1",
        f_scale=LOSS_SCALE_PX,
        x_scale="jac",
        method="trf",
    )
    rv, tt, fs, k1, pts = unpack(sol.x)
    res = sol.fun.reshape(-1, 2)
    # 5. world frame from the marks: still runs over every sample (one view is enough there)
    runs = still_segments(samples, still_px, still_s)
    runs = [q for q in runs if len({c for i in q for c in samples[i].pixels if c in col}) >= 2]
    if len(runs) < len(marks):
        raise CalibrationError(
            f"found {len(runs)} still segments of the helmet seen by two cameras (held within "
            f"{still_px} px for {still_s} s), but POINTS.json has {len(marks)} points"
        )
    runs = runs[-len(marks) :]
    rec_list = []
    for run in runs:
        Ps, xs = [], []
        for cid, k in col.items():
            inner = (
                run[1:-1] if len(run) >= 5 else run
            )  # the ends may catch the wand arriving or leaving
            px_k = [samples[i].pixels[cid] for i in inner if cid in samples[i].pixels]
            if not px_k:
                continue
            cam_k = CameraModel(
                (base[k].fc[0] * fs[k], base[k].fc[1] * fs[k]),
                base[k].cc,
                base[k].alpha_c,
                (float(k1[k]), *base[k].kc[1:]),
                Rotation.from_rotvec(rv[k]).as_matrix(),
                tt[k],
            )
            Ps.append(cam_k.Rt)
            xs.append(cam_k.undistort(np.median(np.array(px_k), axis=0)).reshape(2))
        rec_list.append(triangulate_views(Ps, xs))
    rec = np.array(rec_list)
    sw, Rw, Tw = umeyama(rec, marks)
    cams: dict[int, CameraModel] = {}
    rms: dict[int, float] = {}
    counts: dict[int, int] = {}
    for k, cid in enumerate(ids):
        Rk = Rotation.from_rotvec(rv[k]).as_matrix()
        R_new = Rk @ Rw.T
        t_new = sw * tt[k] - R_new @ Tw
        bm = base[k]
        kc = (float(k1[k]), *bm.kc[1:])
        fc = (bm.fc[0] * float(fs[k]), bm.fc[1] * float(fs[k]))
        cams[cid] = CameraModel(fc, bm.cc, bm.alpha_c, kc, R_new, t_new, bm.image_size)
        sel = c_idx == k
        rms[cid] = (
            float(np.sqrt(np.mean(np.sum(res[sel] ** 2, axis=1)))) if sel.any() else float("nan")
        )
        counts[cid] = int(sel.sum())
    world_pts = sw * pts @ Rw.T + Tw
    mark_res = [
        float(1000 * np.linalg.norm(sw * Rw @ rec[i] + Tw - marks[i])) for i in range(len(marks))
    ]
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
