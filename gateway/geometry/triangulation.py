"""Fusion of 2D detections from several views into one 3D position.

Methods (all take pixels, undistort them with each camera's model, eq. 1-4):

- ``ls``: the paper's least squares on normalized coordinates, eq. 12-14, with each camera's
  normalized projection matrix M (m34 = 1).
- ``rls``: the paper's recursive least squares, eq. 15-18: P(1) = 10 I, started from the LS
  estimate, one update per row of A_w (h(k) = A_w(k-1, :), z(k) = B_w(k-1)).
- ``ta``: the paper's baseline, Bouguet's two-view triangulation (midpoint of the common
  perpendicular of the two rays) on the first two views in the order given.
- ``taa``: the mean of ``ta`` over every pair of views.
- ``robust`` (ours, the default): motion compensation (below), a linear DLT start,
  Levenberg-Marquardt on the reprojection error in pixels with a soft-L1 (or Huber) loss, and,
  when the fit over all views is worse than ``outlier_px``, the best subset that leaves out up
  to ``max_outliers`` views (as aniposelib's triangulate_ransac does).

Motion compensation: a view may carry, besides its pixel at its estimated sampling instant t,
the same node's adjacent key frame (pixel, t). The pixel is moved to the group instant
``t_group`` by linear interpolation (or extrapolation, at most one key-frame interval) in
pixel space before solving. By default ``robust`` compensates and the paper's methods do not.

The batch function `triangulate_points` takes (V, N, 2) pixels; NaN pixels mark missing
views. ``robust`` runs as one compiled kernel (gateway.geometry.robust_kernel: numba, scalar
loops over the points, their views and candidate subsets; the LM stops before a step below
REFINE_XTOL_M), because the pipeline fuses one group of a few views at a time and numpy on
arrays that small costs its per-call overhead. The paper's methods stay array code over all
V views and N points at once (`CameraArray`). `triangulate` is the per-group entry point on
`ViewObservation`s; `triangulate_views` is the same on a group's views already as one
(V, 6) array, which the fusion builds once per group (for ``robust`` one compiled call
does the motion compensation and the solve). Both keep the CameraArray of each set of
cameras seen (`camera_array`). The results equal those of the former per-camera, per-view
code to 0.01 mm (tests/geometry/test_fusion_reference.py). `linear_point` is the block
selector's DLT and reprojection check; `consistent_combinations` is that of every
combination of a group's blocks in one compiled call, bit for bit the same.

The covariance of every estimate is first-order: pixel_sigma^2 (J^T J)^-1 with J the
Jacobian of the reprojections (pixels per metre) of the views used; it ignores calibration
and timing errors, so it is optimistic when those dominate.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gateway.geometry import robust_kernel
from gateway.geometry.camera import CameraArray, CameraModel

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# The fusion methods' registry: CLI choices, settings and docs derive from these lines.
Method = Literal["ls", "rls", "ta", "taa", "robust"]
METHODS: tuple[Method, ...] = get_args(Method)
DEFAULT_METHOD: Method = "robust"
MOTION_COMPENSATED: frozenset[Method] = frozenset({"robust"})  # by default (and edges)


def check_method(name: str) -> Method:
    """`name` if it is a fusion method; ValueError naming the methods otherwise."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")
    return name


Loss = Literal["soft_l1", "huber", "linear"]

RLS_P1 = 10.0  # P(1) = 10 I (paper, before eq. 16)


@dataclass(frozen=True, slots=True)
class ViewObservation:
    """One camera's detection of a target in a group.

    pixel: (u, v) in pixels at the estimated sampling instant t (seconds, gateway time).
    neighbour: the same node's adjacent key frame, ((u, v), t), for motion compensation.
    """

    camera_id: int
    pixel: ArrayLike  # stored as a (u, v) tuple of floats
    t: float
    neighbour: tuple[ArrayLike, float] | None = None  # stored as ((u, v), t)

    def __post_init__(self) -> None:
        object.__setattr__(self, "pixel", _pair(self.pixel))
        if self.neighbour is not None:
            npix, nt = self.neighbour
            object.__setattr__(self, "neighbour", (_pair(npix), float(nt)))
        object.__setattr__(self, "t", float(self.t))


def _pair(a: ArrayLike) -> tuple[float, float]:
    """Two coordinates as floats, from a (u, v) pair (the fusion's case, without numpy) or
    anything numpy reshapes to (2,)."""
    if isinstance(a, tuple) and len(a) == 2:
        return float(a[0]), float(a[1])
    u, v = (float(c) for c in np.asarray(a, dtype=np.float64).reshape(2))
    return u, v


@dataclass(frozen=True, slots=True, eq=False)
class PoseEstimate:
    """position (3,) metres; covariance (3, 3) m^2; reproj_rms_px over the views used."""

    position: FloatArray
    covariance: FloatArray
    reproj_rms_px: float
    views_used: tuple[int, ...]
    method: str


@dataclass(frozen=True, slots=True, eq=False)
class TriangulationResult:
    """Batch result: positions (N, 3) (nan where not solvable), reproj_rms_px (N,),
    views_used (N, V) bool, covariance (N, 3, 3)."""

    positions: FloatArray
    reproj_rms_px: FloatArray
    views_used: BoolArray
    covariance: FloatArray = field(repr=False)


# -- motion compensation ---------------------------------------------------------------------


def compensate_motion(
    pixels: ArrayLike,
    t: ArrayLike,
    neighbour_pixels: ArrayLike,
    neighbour_t: ArrayLike,
    t_group: ArrayLike,
    max_fraction: float = 1.0,
) -> FloatArray:
    """Move pixels sampled at t to t_group along the line to the neighbouring key frame.

    pixels, neighbour_pixels: (..., 2); t, neighbour_t, t_group: broadcastable to (...).
    A NaN neighbour or neighbour_t == t leaves the pixel unchanged. The interpolation
    fraction (t_group - t) / (neighbour_t - t) is clipped to [-max_fraction, max_fraction].
    """
    p, pn = np.broadcast_arrays(
        np.asarray(pixels, dtype=np.float64), np.asarray(neighbour_pixels, dtype=np.float64)
    )
    t0, t1, tg = np.broadcast_arrays(
        np.asarray(t, dtype=np.float64),
        np.asarray(neighbour_t, dtype=np.float64),
        np.asarray(t_group, dtype=np.float64),
        p[..., 0],
    )[:3]
    out: FloatArray = robust_kernel.compensate_views(
        np.ascontiguousarray(p).reshape(-1, 2),
        np.ascontiguousarray(t0).ravel(),
        np.ascontiguousarray(pn).reshape(-1, 2),
        np.ascontiguousarray(t1).ravel(),
        np.ascontiguousarray(tg).ravel(),
        float(max_fraction),
    ).reshape(p.shape)
    return out


# -- the paper's linear methods on normalized coordinates --------------------------------------


CameraSet = Sequence[CameraModel] | CameraArray


def _array(cameras: CameraSet) -> CameraArray:
    return cameras if isinstance(cameras, CameraArray) else CameraArray(cameras)


def _normalized_views(cameras: CameraSet, pixels: FloatArray) -> FloatArray:
    """(V, N, 2) pixels -> (V, N, 2) undistorted normalized coordinates (nan stays nan)."""
    return _array(cameras).undistort(pixels)


def ls_system(Ms: Sequence[ArrayLike] | FloatArray, xn: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """A_w (N, 2V, 3) and B_w (N, 2V) of eq. 12-13 for V views of N points.

    Ms: V normalized projection matrices with m34 = 1 (or a (V, 3, 4) array); xn: (V, N, 2)
    normalized coordinates. Views whose coordinates are NaN give zero rows (they drop out of
    eq. 14 and 15).
    """
    x = np.asarray(xn, dtype=np.float64)
    m = np.asarray(Ms, dtype=np.float64).reshape(-1, 3, 4)  # (V, 3, 4)
    V, N = x.shape[0], x.shape[1]
    ok = np.all(np.isfinite(x), axis=2)  # (V, N)
    xv = np.where(ok[..., None], x, 0.0)
    A = m[:, None, :2, :3] - xv[..., None] * m[:, None, 2, None, :3]  # eq. 12, (V, N, 2, 3)
    B = xv * m[:, None, 2, 3, None] - m[:, None, :2, 3]  # eq. 13 (m34 = 1), (V, N, 2)
    A = np.where(ok[..., None, None], A, 0.0)
    B = np.where(ok[..., None], B, 0.0)
    return A.transpose(1, 0, 2, 3).reshape(N, 2 * V, 3), B.transpose(1, 0, 2).reshape(N, 2 * V)


def solve_ls(A: FloatArray, B: FloatArray) -> FloatArray:
    """Eq. 14, batched: (A^T A)^-1 A^T B for A (N, R, 3), B (N, R) -> (N, 3); nan if singular."""
    AtA = np.einsum("nri,nrj->nij", A, A)
    AtB = np.einsum("nri,nr->ni", A, B)
    return _solve3(AtA, AtB)[0]


def _solve3(H: FloatArray, g: FloatArray) -> tuple[FloatArray, BoolArray]:
    """H (N, 3, 3), g (N, 3) -> x (N, 3) with H x = g, and which N were solvable (|det H| >
    1e-300; nan where not)."""
    ok = np.abs(np.linalg.det(H)) > 1e-300
    out = np.full(g.shape, np.nan)
    if ok.all():
        out = np.linalg.solve(H, g[..., None])[..., 0]
    elif ok.any():
        out[ok] = np.linalg.solve(H[ok], g[ok][..., None])[..., 0]
    return out, ok


def solve_rls(A: FloatArray, B: FloatArray, p1: float = RLS_P1) -> FloatArray:
    """Eq. 15-18, batched: start from eq. 14, P(1) = p1 I, one update per row of A_w."""
    x = solve_ls(A, B)
    N = A.shape[0]
    P = np.broadcast_to(p1 * np.eye(3), (N, 3, 3)).copy()
    for k in range(A.shape[1]):
        h = A[:, k]  # eq. 18
        Ph = np.einsum("nij,nj->ni", P, h)
        K = Ph / (np.einsum("ni,ni->n", h, Ph) + 1.0)[:, None]  # eq. 16
        x = x + K * (B[:, k] - np.einsum("ni,ni->n", h, x))[:, None]  # eq. 15
        P = P - K[:, :, None] * np.einsum("nj,njk->nk", h, P)[:, None, :]  # eq. 17
    return x


def midpoint_two_views(
    center_a: FloatArray, rays_a: FloatArray, center_b: FloatArray, rays_b: FloatArray
) -> FloatArray:
    """Midpoint of the common perpendicular of rays c_a + s d_a and c_b + u d_b.

    center_*: (3,) or broadcastable to rays_*: (..., 3) directions -> (..., 3); nan for
    parallel rays.
    """
    w = center_b - center_a
    aa = np.einsum("...i,...i->...", rays_a, rays_a)
    bb = np.einsum("...i,...i->...", rays_b, rays_b)
    ab = np.einsum("...i,...i->...", rays_a, rays_b)
    wa = np.einsum("...i,...i->...", rays_a, w)
    wb = np.einsum("...i,...i->...", rays_b, w)
    den = aa * bb - ab * ab
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (wa * bb - wb * ab) / den
        u = (wa * ab - wb * aa) / den
    out: FloatArray = 0.5 * (center_a + s[..., None] * rays_a + center_b + u[..., None] * rays_b)
    return out


def _pairwise_midpoints(
    cameras: CameraArray, xn: FloatArray
) -> tuple[list[tuple[int, int]], FloatArray]:
    """Every pair (a, b), a < b, in combination order, and their midpoints (P, N, 3)."""
    pairs = list(itertools.combinations(range(len(cameras)), 2))
    rays = cameras.directions(xn)  # (V, N, 3)
    if not pairs:
        return pairs, np.zeros((0, xn.shape[1], 3))
    a, b = (np.array(side) for side in zip(*pairs, strict=True))
    c = cameras.centers
    return pairs, midpoint_two_views(c[a][:, None], rays[a], c[b][:, None], rays[b])


# -- robust: LM on reprojection error ---------------------------------------------------------


def _residuals(
    cameras: CameraSet, pixels: FloatArray, used: BoolArray, X: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Reprojection residuals r (N, V, 2), Jacobians J (N, V, 2, 3), depths (N, V), all V
    views at once. Unused views get r = 0, J = 0 and depth +inf."""
    Xs = np.where(np.isfinite(X), X, 0.0)
    pix, J, depth = _array(cameras).project_with_jacobian(Xs)
    r = np.where(used[..., None], pix - pixels.transpose(1, 0, 2), 0.0)
    J = np.where(used[..., None, None], J, 0.0)
    depth = np.where(used, depth, np.inf)
    return r, J, depth


def _rms(r: FloatArray, used: BoolArray) -> FloatArray:
    n = used.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        out: FloatArray = np.sqrt(np.einsum("nvi,nvi->n", r, r) / n)
    return out


# refine_reprojection stops before a step below this (metres, relative to 1 + |X|): 1e-7 mm,
# near full convergence (a point's few extra iterations cost microseconds in the compiled
# kernel), so positions and their reprojection rms match a full convergence closely
REFINE_XTOL_M = 1e-10


def refine_reprojection(
    cameras: CameraSet,
    pixels: FloatArray,
    used: BoolArray,
    X0: FloatArray,
    loss: Loss = "soft_l1",
    f_scale_px: float = 2.0,
    iterations: int = 20,
) -> FloatArray:
    """Levenberg-Marquardt with iteratively reweighted residuals on the pixel reprojection
    error of the used views, batched: one step for all N points and their V views at once.
    pixels (V, N, 2), used (N, V), X0 (N, 3) -> (N, 3). Stops when every step is at most
    REFINE_XTOL_M (1 + |X|) (that last step is not taken) or after `iterations` steps."""
    c = _array(cameras)
    return robust_kernel.refine_points(
        c.A, c.b, c.fc, c.cc, c.alpha, c.coefficients,
        np.ascontiguousarray(pixels, dtype=np.float64), np.ascontiguousarray(used, dtype=bool),
        np.ascontiguousarray(X0, dtype=np.float64), robust_kernel.LOSS_CODES[loss],
        float(f_scale_px), int(iterations), REFINE_XTOL_M,
    )  # fmt: skip


def _covariance(J: FloatArray, used: BoolArray, pixel_sigma: float) -> FloatArray:
    """pixel_sigma^2 (J^T J)^-1 (N, 3, 3); the pseudo-inverse where J^T J is near singular."""
    H = np.einsum("nvia,nvib->nab", J * used[..., None, None], J)
    scale = np.trace(H, axis1=1, axis2=2) / 3.0
    with np.errstate(invalid="ignore", divide="ignore"):
        regular = np.abs(np.linalg.det(H)) > 1e-9 * scale**3
    if regular.all():
        inv = np.linalg.inv(H)
    else:
        inv = np.linalg.pinv(H, hermitian=True)
        if regular.any():
            inv[regular] = np.linalg.inv(H[regular])
    return np.asarray(pixel_sigma**2 * inv, dtype=np.float64)


# -- entry points ------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1024)
def camera_array(cameras: tuple[CameraModel, ...]) -> CameraArray:
    """The CameraArray of these cameras in this order, built once (CameraModel is immutable
    and hashed by identity; the cache holds the 1,024 most recent view sets), joined from
    each camera's own (`CameraArray.join`: the same arrays as CameraArray(cameras))."""
    return CameraArray.join([_one_camera(c) for c in cameras])


@functools.lru_cache(maxsize=1024)
def _one_camera(camera: CameraModel) -> CameraArray:
    return CameraArray((camera,))


def linear_point(
    cameras: CameraSet, pixels: Sequence[tuple[float, float]]
) -> tuple[FloatArray, float] | None:
    """The DLT point (3,) metres of one point's pixels in V views (one (u, v) per camera, in
    order) and its largest reprojection error in pixels; None when the solution is at
    infinity (|h4| < 1e-12 of the unit homogeneous solution) or behind a camera."""
    c = _array(cameras)
    X, worst, ok = robust_kernel.dlt_max_reprojection(
        c.A, c.b, c.Mn, c.fc, c.cc, c.alpha, c.coefficients, np.array(pixels, dtype=np.float64)
    )
    return (X, worst) if ok else None


def consistent_combinations(
    cameras: CameraArray, blocks: FloatArray, counts: NDArray[np.int64], max_reproj_px: float
) -> tuple[FloatArray, FloatArray, NDArray[np.int64]]:
    """`linear_point` of every combination of one block or none per view (at least two
    views) in one compiled call, keeping those whose largest reprojection error is at most
    max_reproj_px: blocks (V, B, 2) px, view v having counts[v] (V,) of them. Returns points
    (C, 3) m, errors (C,) px and the combinations (C, V), each view's block or -1 for none,
    in the order of itertools.product over each view's blocks then none. Each equals
    `linear_point` of its views alone, bit for bit."""
    c = cameras
    return robust_kernel.consistent_points(
        c.A, c.b, c.Mn, c.fc, c.cc, c.alpha, c.coefficients, blocks, counts, float(max_reproj_px)
    )


def triangulate_points(
    pixels: ArrayLike,
    cameras: CameraSet,
    method: Method = "robust",
    *,
    loss: Loss = "soft_l1",
    f_scale_px: float = 2.0,
    outlier_px: float = 6.0,
    max_outliers: int = 1,
    pixel_sigma: float = 1.0,
) -> TriangulationResult:
    """Triangulate N points seen in V views.

    pixels: (V, N, 2) pixels, NaN where a view did not see a point; cameras: V models (or
    their CameraArray, which a caller fusing many groups of the same cameras keeps). Points seen in fewer than two views give nan. No motion compensation here: move the
    pixels first with `compensate_motion` when the views were not sampled at one instant.
    """
    pix = np.asarray(pixels, dtype=np.float64)
    if pix.ndim != 3 or pix.shape[2] != 2 or pix.shape[0] != len(cameras):
        raise ValueError(f"pixels must be (V={len(cameras)}, N, 2), got {pix.shape}")
    check_method(method)
    V, N = pix.shape[0], pix.shape[1]
    cams = _array(cameras)
    if method == "robust":
        X, used, rms, cov = robust_kernel.robust_points(
            cams.A, cams.b, cams.Mn, cams.fc, cams.cc, cams.alpha, cams.coefficients,
            np.ascontiguousarray(pix), robust_kernel.LOSS_CODES[loss], float(f_scale_px),
            float(outlier_px), int(max_outliers), float(pixel_sigma), 20, REFINE_XTOL_M,
        )  # fmt: skip
        return TriangulationResult(positions=X, reproj_rms_px=rms, views_used=used, covariance=cov)
    avail = np.all(np.isfinite(pix), axis=2).T  # (N, V)
    enough = avail.sum(axis=1) >= 2
    used = avail & enough[:, None]
    xn = cams.undistort(np.where(used.T[..., None], pix, np.nan))
    if method in ("ls", "rls"):
        A, B = ls_system(cams.M, xn)
        X = solve_ls(A, B) if method == "ls" else solve_rls(A, B)
    else:
        pair_list, mids = _pairwise_midpoints(cams, xn)
        pairs = list(zip(pair_list, mids, strict=True))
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
    r, J, _ = _residuals(cams, pix, used, X)
    rms = np.where(np.all(np.isfinite(X), axis=1), _rms(r, used), np.nan)
    cov = _covariance(J, used, pixel_sigma)
    return TriangulationResult(positions=X, reproj_rms_px=rms, views_used=used, covariance=cov)


def triangulate(
    observations: Sequence[ViewObservation],
    cameras: Mapping[int, CameraModel],
    method: Method = "robust",
    *,
    t_group: float | None = None,
    motion_compensation: bool | None = None,
    loss: Loss = "soft_l1",
    f_scale_px: float = 2.0,
    outlier_px: float = 6.0,
    max_outliers: int = 1,
    pixel_sigma: float = 1.0,
) -> PoseEstimate | None:
    """Fuse one group of views into a PoseEstimate, or None with fewer than two usable views.

    Views of cameras missing from `cameras` are ignored; a camera seen twice keeps its first
    view. t_group (seconds) defaults to the mean of the views' t. motion_compensation
    defaults to True for ``robust`` and False for the paper's methods.
    """
    views: list[ViewObservation] = []
    seen: set[int] = set()
    for obs in observations:
        if obs.camera_id in cameras and obs.camera_id not in seen:
            seen.add(obs.camera_id)
            views.append(obs)
    if len(views) < 2:
        return None
    compensate = (
        method in MOTION_COMPENSATED if motion_compensation is None else motion_compensation
    )
    ts = [v.t for v in views]
    rows = []
    for v in views:
        (u, w), nb = _pair(v.pixel), v.neighbour
        (nu, nw), nt = (_pair(nb[0]), nb[1]) if nb else ((math.nan, math.nan), math.nan)
        rows.append((u, w, v.t, nu, nw, nt))
    return triangulate_views(
        camera_array(tuple(cameras[v.camera_id] for v in views)),
        [v.camera_id for v in views],
        np.array(rows, dtype=np.float64),
        sum(ts) / len(ts) if t_group is None else float(t_group),
        method,
        motion_compensation=compensate,
        loss=loss,
        f_scale_px=f_scale_px,
        outlier_px=outlier_px,
        max_outliers=max_outliers,
        pixel_sigma=pixel_sigma,
    )


def triangulate_views(
    cameras: CameraArray,
    camera_ids: Sequence[int],
    views: FloatArray,
    t_group: float,
    method: Method = "robust",
    *,
    motion_compensation: bool,
    loss: Loss = "soft_l1",
    f_scale_px: float = 2.0,
    outlier_px: float = 6.0,
    max_outliers: int = 1,
    pixel_sigma: float = 1.0,
) -> PoseEstimate | None:
    """`triangulate` of V >= 2 views of distinct cameras already as arrays (the fusion's
    entry point): `cameras` their CameraArray, `camera_ids` their ids, `views` (V, 6) rows
    (u, v px, t s, neighbour u, v px, neighbour t s; NaN for no neighbour), moved to t_group
    (s) first when motion_compensation. ``robust`` is one compiled call for it all."""
    if method == "robust":
        X, used, rms, cov = robust_kernel.robust_group(
            cameras.A, cameras.b, cameras.Mn, cameras.fc, cameras.cc, cameras.alpha,
            cameras.coefficients, views, float(t_group), bool(motion_compensation),
            robust_kernel.LOSS_CODES[loss], float(f_scale_px), float(outlier_px),
            int(max_outliers), float(pixel_sigma), 20, REFINE_XTOL_M,
        )  # fmt: skip
        position, covariance, rms_px, used_views = X, cov, rms, used.tolist()
    else:
        pix = np.ascontiguousarray(views[:, 0:2])
        if motion_compensation:
            V = len(views)
            pix = robust_kernel.compensate_views(
                pix, views[:, 2].copy(), np.ascontiguousarray(views[:, 3:5]),
                views[:, 5].copy(), np.full(V, float(t_group)), 1.0,
            )  # fmt: skip
        res = triangulate_points(
            pix[:, None, :],
            cameras,
            method,
            loss=loss,
            f_scale_px=f_scale_px,
            outlier_px=outlier_px,
            max_outliers=max_outliers,
            pixel_sigma=pixel_sigma,
        )
        position, covariance = res.positions[0], res.covariance[0]
        rms_px, used_views = float(res.reproj_rms_px[0]), res.views_used[0].tolist()
    x, y, z = position.tolist()
    if not math.isfinite(x + y + z):
        return None
    return PoseEstimate(
        position=position,
        covariance=covariance,
        reproj_rms_px=float(rms_px),
        views_used=tuple(itertools.compress(camera_ids, used_views)),
        method=method,
    )
