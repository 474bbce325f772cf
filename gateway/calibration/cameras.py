"""Camera calibration from calibration boards with known world coordinates.

Two methods, both per camera (the boards are seen by several cameras at once, so one set of
world coordinates serves every camera: the paper's "collaborative" calibration):

- ``paper``: eq. 5-11. The projection matrix M (3 x 4, m34 = 1) by linear least squares from
  the normalized image coordinates (pixels undistorted with the given intrinsics) and the
  world coordinates. M is kept as it is, as the paper uses it in eq. 12-14: its 11 unknowns
  are more than a pose's 6, so the camera carries M ~ Kn [R | t] (RQ; `CameraModel.Kn`, the
  map of the normalized plane that a rigid pose cannot express). Without intrinsics the same
  least squares runs on pixels and M is decomposed into K, R, t with zero distortion.
- ``refined`` (ours, the default): a Hartley-normalised DLT start, RQ decomposition into
  K, R, t and the centre, then scipy.optimize.least_squares (Levenberg-Marquardt) on the
  reprojection error in pixels. With intrinsics given only R and t are refined unless
  refine_intrinsics=True; without them fc, cc and kc = (k1, k2, p1, p2) are refined too
  (k3 and the skew stay 0 unless asked for: two boards rarely constrain them).

Each camera gets a report: RMS reprojection error (pixels, the root mean square of the
per-point Euclidean error, as cv2.calibrateCamera reports it), world error (mm, RMS distance
of each board point from the ray through its observed pixel), centre, viewing direction,
number of points and warnings when the camera is poorly constrained (few points, one board,
little image coverage, large error, uncertain centre).

Both methods need the points of at least two non-parallel planes (or any non-coplanar set),
except ``refined`` with known intrinsics (only R and t refined): a pose needs only one plane,
so one board is accepted there, with a warning.

Starting points of ``refined`` with known intrinsics: the linear M of the normalized
coordinates (as the paper's eq. 5-11, Hartley-normalised) is ill-conditioned when a camera
sees one board well and the other barely (a few points of a second plane), and LM from it can
stop in a wrong, even mirrored, pose. So LM also starts from the pose of each board's plane
(the homography of its points, H = [r1 r2 t] up to scale, Zhang's planar pose) and keeps the
start that ends with the lowest reprojection error.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg
import scipy.optimize
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from gateway.geometry.camera import CameraModel
from gateway.geometry.dlt import resection_dlt

FloatArray = NDArray[np.float64]
CalibrationMethod = Literal["paper", "refined"]

MIN_POINTS = 6
FEW_POINTS = 20
MIN_COVERAGE = 0.2
MAX_RMS_PX = 1.0
MAX_CENTER_STD_M = 0.05
MAX_KN_OFF = 0.1  # largest |Kn - I| entry of a `paper` camera before it is called non-rigid


class CalibrationError(ValueError):
    """A camera cannot be calibrated from its observations; the message names the camera."""


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """fc, cc in pixels; alpha_c the skew; kc = (k1, k2, p1, p2, k3)."""

    fc: tuple[float, float]
    cc: tuple[float, float]
    alpha_c: float = 0.0
    kc: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def camera(self, R: ArrayLike, t: ArrayLike, image_size: tuple[int, int] | None) -> CameraModel:
        return CameraModel(self.fc, self.cc, self.alpha_c, self.kc, R, t, image_size)  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True, eq=False)
class CameraObservations:
    """All board points one camera saw: world (N, 3) metres, pixels (N, 2), and for each
    point the name of its board (N,)."""

    camera_id: int
    image_size: tuple[int, int]
    world: FloatArray
    pixels: FloatArray
    boards: tuple[str, ...]
    intrinsics: Intrinsics | None = None


@dataclass(frozen=True, slots=True, eq=False)
class CameraCalibration:
    """The calibrated camera and its report."""

    camera_id: int
    camera: CameraModel
    method: str
    rms_px: float
    world_error_mm: float
    n_points: int
    boards: tuple[str, ...]
    center_std_m: float
    warnings: tuple[str, ...]

    @property
    def center(self) -> FloatArray:
        return self.camera.center

    @property
    def viewing_direction(self) -> FloatArray:
        return self.camera.viewing_direction


# -- the paper's linear least squares, eq. 5-11 --------------------------------------------------


def projection_matrix_ls(world: ArrayLike, image: ArrayLike) -> FloatArray:
    """world (N, 3), image (N, 2) normalized (or pixel) coordinates -> M (3, 4) with m34 = 1.

    Eq. 7: M = (A^T A)^-1 A^T B with A the rows of eq. 9-11 (two per point: the x row
    [X Y Z 1 0 0 0 0 -xX -xY -xZ] and the matching y row) and B the coordinates (eq. 8).
    """
    X = np.asarray(world, dtype=np.float64).reshape(-1, 3)
    x = np.asarray(image, dtype=np.float64).reshape(-1, 2)
    N = len(X)
    A = np.zeros((2 * N, 11))
    A[0::2, 0:3] = X
    A[0::2, 3] = 1.0
    A[0::2, 8:11] = -x[:, 0:1] * X
    A[1::2, 4:7] = X
    A[1::2, 7] = 1.0
    A[1::2, 8:11] = -x[:, 1:2] * X
    B = x.reshape(-1)
    m, *_ = np.linalg.lstsq(A, B, rcond=None)
    return np.append(m, 1.0).reshape(3, 4)


def camera_from_normalized_projection(
    M: ArrayLike, intrinsics: Intrinsics, world: ArrayLike, image_size: tuple[int, int] | None
) -> CameraModel:
    """The camera whose normalized projection is M (3 x 4, any scale and sign) exactly:
    M ~ Kn [R | t] by RQ (Kn upper triangular, Kn[2, 2] = 1), with the given intrinsics and
    distortion applied after it (eq. 1-4). The sign of M is the one that puts the world
    points in front; when that leaves det M[:, :3] < 0 the fitted M is a mirrored camera, and
    Kn gets a negative Kn[0, 0] (it still reproduces M exactly)."""
    Mm = np.asarray(M, dtype=np.float64).reshape(3, 4)
    X = np.asarray(world, dtype=np.float64).reshape(-1, 3)
    if np.median(X @ Mm[2, :3] + Mm[2, 3]) < 0:
        Mm = -Mm
    Kn, R = scipy.linalg.rq(Mm[:, :3])
    D = np.diag(np.sign(np.diag(Kn)))
    Kn, R = Kn @ D, D @ R
    if np.linalg.det(R) < 0:
        Kn[:, 0], R[0] = -Kn[:, 0], -R[0]
    scale = Kn[2, 2]
    Kn = Kn / scale
    t = np.linalg.solve(Kn, Mm[:, 3] / scale)
    Kn[np.tril_indices(3, -1)] = 0.0  # exact zeros below the diagonal
    cam = CameraModel(
        intrinsics.fc, intrinsics.cc, intrinsics.alpha_c, intrinsics.kc, R, t, image_size, Kn
    )
    if np.median(cam.depth(X)) <= 0:
        raise CalibrationError("the board points come out behind the camera")
    return cam


def extrinsics_from_normalized_projection(
    M: ArrayLike, world: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """M ~ s [R | t] (any scale and sign) -> the nearest rotation R and t, with the world
    points in front of the camera."""
    Mm = np.asarray(M, dtype=np.float64).reshape(3, 4)
    s = np.cbrt(np.linalg.det(Mm[:, :3]))
    Rt = Mm / s
    U, _, Vt = np.linalg.svd(Rt[:, :3])
    R = U @ Vt
    t = Rt[:, 3].copy()
    X = np.asarray(world, dtype=np.float64).reshape(-1, 3)
    if np.median(X @ R[2] + t[2]) < 0:
        raise CalibrationError("the board points come out behind the camera")
    return R, t


# -- reports -------------------------------------------------------------------------------------


def reprojection_rms_px(camera: CameraModel, world: ArrayLike, pixels: ArrayLike) -> float:
    """RMS of the per-point Euclidean reprojection error, pixels."""
    d = camera.project(world) - np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def world_error_mm(camera: CameraModel, world: ArrayLike, pixels: ArrayLike) -> float:
    """RMS distance (mm) of each world point from the ray through its observed pixel."""
    X = np.asarray(world, dtype=np.float64).reshape(-1, 3)
    d = camera.rays(pixels)
    off = X - camera.center
    perp = off - np.sum(off * d, axis=1, keepdims=True) * d
    return float(1000.0 * np.sqrt(np.mean(np.sum(perp * perp, axis=1))))


def _coplanar(world: FloatArray) -> bool:
    sv = np.linalg.svd(world - world.mean(axis=0), compute_uv=False)
    return bool(sv[-1] <= 1e-6 * sv[0])


# -- the two methods -----------------------------------------------------------------------------


def planar_pose(world: ArrayLike, xn: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Pose (R, t) of a camera from >= 4 points of one plane, world (N, 3) metres, and their
    undistorted normalized coordinates xn (N, 2): the homography from plane coordinates to xn
    (Hartley-normalised DLT) is s [r1 r2 t] (Zhang's planar pose); R is the nearest rotation,
    with the points in front of the camera. A linear start for refinement, not a final pose."""
    X = np.asarray(world, dtype=np.float64).reshape(-1, 3)
    x = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
    if len(X) < 4:
        raise CalibrationError(f"a planar pose needs at least 4 points, got {len(X)}")
    o = X.mean(axis=0)
    _, _, vt = np.linalg.svd(X - o)
    B = vt.T  # columns: two in-plane axes and the normal
    if np.linalg.det(B) < 0:
        B[:, 2] = -B[:, 2]  # right-handed, so that R below is a rotation
    ab = (X - o) @ B[:, :2]
    H = _homography(ab, x)
    scale = 2.0 / (np.linalg.norm(H[:, 0]) + np.linalg.norm(H[:, 1]))
    H = H * scale
    if np.median(np.hstack([ab, np.ones((len(ab), 1))]) @ H[2]) < 0:
        H = -H
    r3 = np.cross(H[:, 0], H[:, 1])
    U, _, Vt = np.linalg.svd(np.column_stack([H[:, 0], H[:, 1], r3]))
    Rp = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    R = Rp @ B.T
    t = H[:, 2] - R @ o
    return R, t


def _homography(src: FloatArray, dst: FloatArray) -> FloatArray:
    """(3, 3) H with dst ~ H [src, 1], Hartley-normalised DLT over N >= 4 pairs of 2D points."""

    def norm(p: FloatArray) -> FloatArray:
        c = p.mean(axis=0)
        d = float(np.mean(np.linalg.norm(p - c, axis=1))) or 1.0
        s = np.sqrt(2.0) / d
        return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])

    Ts, Td = norm(src), norm(dst)
    sh = np.hstack([src, np.ones((len(src), 1))]) @ Ts.T
    dh = np.hstack([dst, np.ones((len(dst), 1))]) @ Td.T
    A = np.zeros((2 * len(src), 9))
    A[0::2, 0:3] = sh
    A[0::2, 6:9] = -dh[:, 0:1] * sh
    A[1::2, 3:6] = sh
    A[1::2, 6:9] = -dh[:, 1:2] * sh
    _, _, vt = np.linalg.svd(A)
    out: FloatArray = np.linalg.solve(Td, vt[-1].reshape(3, 3)) @ Ts
    return out


def _starts(obs: CameraObservations, refine_intrinsics: bool) -> list[CameraModel]:
    """Starting cameras for LM: the linear resection (when the points are not coplanar) and,
    with known intrinsics kept fixed, the planar pose of each board with >= 4 points."""
    out: list[CameraModel] = []
    errors: list[str] = []
    if not _coplanar(obs.world):
        try:
            out.append(_linear_camera(obs, resection_dlt, skew=False))
        except (CalibrationError, np.linalg.LinAlgError, ValueError) as exc:
            errors.append(str(exc))
    if obs.intrinsics is not None and not refine_intrinsics:
        base = obs.intrinsics.camera(np.eye(3), np.zeros(3), obs.image_size)
        xn = base.undistort(obs.pixels)
        names = np.array(obs.boards)
        for board in sorted(set(obs.boards)):
            sel = names == board
            if sel.sum() < 4:
                continue
            try:
                R, t = planar_pose(obs.world[sel], xn[sel])
                out.append(base.with_extrinsics(R, t))
            except (CalibrationError, np.linalg.LinAlgError, ValueError) as exc:
                errors.append(str(exc))
    if not out:
        raise CalibrationError("; ".join(errors) or "no starting pose")
    return out


def _linear_camera(
    obs: CameraObservations, solve: Callable[[FloatArray, FloatArray], FloatArray], skew: bool
) -> CameraModel:
    """A camera from a linear projection-matrix estimate `solve(world, image)`: on normalized
    coordinates when the intrinsics are known (only R, t come from it), else on pixels and
    split by RQ (the skew kept only when `skew`)."""
    if obs.intrinsics is not None:
        base = obs.intrinsics.camera(np.eye(3), np.zeros(3), obs.image_size)
        M = solve(obs.world, base.undistort(obs.pixels))
        R, t = extrinsics_from_normalized_projection(M, obs.world)
        return base.with_extrinsics(R, t)
    cam = CameraModel.from_projection_matrix(solve(obs.world, obs.pixels))
    alpha = cam.alpha_c if skew else 0.0
    return CameraModel(cam.fc, cam.cc, alpha, cam.kc, cam.R, cam.t, obs.image_size)


class _Params:
    """Packs the free parameters of a camera into one vector for least_squares."""

    def __init__(self, refine_intrinsics: bool, estimate_k3: bool, estimate_skew: bool) -> None:
        self.intr = refine_intrinsics
        self.k3 = estimate_k3
        self.skew = estimate_skew

    def pack(self, cam: CameraModel) -> FloatArray:
        parts = [Rotation.from_matrix(cam.R).as_rotvec(), cam.t]
        if self.intr:
            parts += [np.array(cam.fc), np.array(cam.cc), np.array(cam.kc[:4])]
            if self.skew:
                parts.append(np.array([cam.alpha_c]))
            if self.k3:
                parts.append(np.array([cam.kc[4]]))
        return np.concatenate(parts)

    def unpack(self, p: FloatArray, like: CameraModel) -> CameraModel:
        R = Rotation.from_rotvec(p[0:3]).as_matrix()
        t = p[3:6]
        if not self.intr:
            return like.with_extrinsics(R, t)
        fc = (float(p[6]), float(p[7]))
        cc = (float(p[8]), float(p[9]))
        k = [float(v) for v in p[10:14]]
        i = 14
        alpha = like.alpha_c
        if self.skew:
            alpha = float(p[i])
            i += 1
        k3 = float(p[i]) if self.k3 else like.kc[4]
        return CameraModel(fc, cc, alpha, (k[0], k[1], k[2], k[3], k3), R, t, like.image_size)


def _center_std(
    params: _Params, p: FloatArray, cam: CameraModel, jac: FloatArray, rms_px: float
) -> float:
    """First-order standard deviation (m, root of the trace) of the centre estimate."""
    n_res, n_par = jac.shape
    dof = max(n_res - n_par, 1)
    sigma2 = rms_px**2 * n_res / 2.0 / dof  # per-coordinate residual variance
    cov_p = sigma2 * np.linalg.pinv(jac.T @ jac)
    # d centre / d (rotvec, t) by central differences: cheap, six parameters.
    G = np.zeros((3, n_par))
    for i in range(6):
        h = 1e-6
        e = np.zeros(n_par)
        e[i] = h
        G[:, i] = (params.unpack(p + e, cam).center - params.unpack(p - e, cam).center) / (2 * h)
    cov_c = G @ cov_p @ G.T
    return float(np.sqrt(max(np.trace(cov_c), 0.0)))


def calibrate_camera(
    obs: CameraObservations,
    method: CalibrationMethod = "refined",
    *,
    refine_intrinsics: bool | None = None,
    estimate_k3: bool = False,
    estimate_skew: bool = False,
) -> CameraCalibration:
    """Calibrate one camera from its board points. Raises CalibrationError when impossible."""
    cid = obs.camera_id
    n = len(obs.world)
    if n < MIN_POINTS:
        raise CalibrationError(f"camera {cid}: {n} board points, at least {MIN_POINTS} needed")
    intr = obs.intrinsics is None if refine_intrinsics is None else refine_intrinsics
    pose_only = method == "refined" and obs.intrinsics is not None and not intr
    if _coplanar(obs.world) and not pose_only:
        raise CalibrationError(
            f"camera {cid}: all its board points lie on one plane; it must see two boards"
        )
    center_std = float("nan")
    try:
        if method == "paper" and obs.intrinsics is not None:
            xn = obs.intrinsics.camera(np.eye(3), np.zeros(3), obs.image_size).undistort(obs.pixels)
            M = projection_matrix_ls(obs.world, xn)  # eq. 7
            cam = camera_from_normalized_projection(M, obs.intrinsics, obs.world, obs.image_size)
        elif method == "paper":
            cam = _linear_camera(obs, projection_matrix_ls, skew=True)
        elif method == "refined":
            if obs.intrinsics is None and not intr:
                raise CalibrationError("no intrinsics given, so they must be refined")
            params = _Params(intr, estimate_k3, estimate_skew)
            best: tuple[float, FloatArray, FloatArray, CameraModel] | None = None
            for cam0 in _starts(obs, intr):

                def residuals(p: FloatArray, like: CameraModel = cam0) -> FloatArray:
                    c = params.unpack(p, like)
                    return (c.project(obs.world) - obs.pixels).reshape(-1)

                sol = scipy.optimize.least_squares(
                    residuals, params.pack(cam0), method="lm", x_scale="jac"
                )
                c = params.unpack(sol.x, cam0)
                if np.median(c.depth(obs.world)) <= 0:
                    continue  # a mirrored pose behind the camera
                cost = float(sol.cost) if np.isfinite(sol.cost) else np.inf
                if best is None or cost < best[0]:
                    best = (cost, sol.x, sol.jac, cam0)
            if best is None:
                raise CalibrationError("the board points come out behind the camera")
            _, x_best, jac, cam0 = best
            cam = params.unpack(x_best, cam0)
            center_std = _center_std(
                params, x_best, cam0, jac, reprojection_rms_px(cam, obs.world, obs.pixels)
            )
        else:
            raise CalibrationError(f"unknown method {method!r}")
    except CalibrationError as exc:
        raise CalibrationError(f"camera {cid}: {exc}") from exc
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise CalibrationError(f"camera {cid}: calibration failed: {exc}") from exc
    rms = reprojection_rms_px(cam, obs.world, obs.pixels)
    werr = world_error_mm(cam, obs.world, obs.pixels)
    boards = tuple(sorted(set(obs.boards)))
    estimated = obs.intrinsics is None or bool(refine_intrinsics and method == "refined")
    warnings = _warnings(obs, rms, boards, center_std, estimated)
    if cam.Kn is not None and float(np.max(np.abs(cam.Kn - np.eye(3)))) > MAX_KN_OFF:
        off = float(np.max(np.abs(cam.Kn - np.eye(3))))
        warnings += (
            f"M is far from a rigid camera (Kn differs from I by up to {off:.2f}): the boards "
            "constrain its 11 unknowns poorly, so it is unreliable away from them",
        )
    return CameraCalibration(
        camera_id=cid,
        camera=cam,
        method=method,
        rms_px=rms,
        world_error_mm=werr,
        n_points=n,
        boards=boards,
        center_std_m=center_std,
        warnings=warnings,
    )


def _warnings(
    obs: CameraObservations,
    rms: float,
    boards: tuple[str, ...],
    center_std: float,
    intrinsics_estimated: bool,
) -> tuple[str, ...]:
    out = []
    n = len(obs.world)
    if n < FEW_POINTS:
        out.append(f"only {n} board points (fewer than {FEW_POINTS})")
    if len(boards) < 2:
        out.append(f"only one board seen ({boards[0]}); the projection is poorly constrained")
    w, h = obs.image_size
    span = np.ptp(obs.pixels, axis=0)
    coverage = float(span[0] * span[1]) / float(w * h) if w > 0 and h > 0 else 0.0
    if intrinsics_estimated and coverage < MIN_COVERAGE:
        out.append(
            f"board points cover {100 * coverage:.0f}% of the image (less than "
            f"{100 * MIN_COVERAGE:.0f}%); intrinsics and distortion are poorly constrained"
        )
    if rms > MAX_RMS_PX:
        out.append(f"reprojection RMS {rms:.2f} px is above {MAX_RMS_PX} px")
    if np.isfinite(center_std) and center_std > MAX_CENTER_STD_M:
        out.append(f"camera centre uncertain by {1000 * center_std:.0f} mm (first-order)")
    return tuple(out)


def calibrate_cameras(
    observations: Iterable[CameraObservations],
    method: CalibrationMethod = "refined",
    **options: bool,
) -> dict[int, CameraCalibration]:
    """Calibrate every camera; see `calibrate_camera` for the options."""
    return {obs.camera_id: calibrate_camera(obs, method, **options) for obs in observations}
