"""The pinhole camera with lens distortion: eq. 1-4 of the paper, the Bouguet / OpenCV model.

A world point X (metres) goes to camera coordinates Xc = R X + t, to normalized coordinates
xn = (Xc / Zc, Yc / Zc) (eq. 1), is distorted by the radial and tangential model with
kc = (k1, k2, p1, p2, k3) (eq. 2-3, the same order as OpenCV's distCoeffs) and lands on the
pixel grid through the focal lengths fc, the skew alpha_c and the principal point cc (eq. 4):

    u = fc[0] * (xd + alpha_c * yd) + cc[0]
    v = fc[1] * yd + cc[1]

Guarantees: `project` and `undistort` are vectorised over N points and agree with
cv2.projectPoints and cv2.undistortPoints (run to convergence) to 1e-6 px / 1e-6 (OpenCV ignores
the skew, so that comparison holds for alpha_c = 0; with skew, `undistort` inverts `project`).
A camera may also carry `Kn`, an upper-triangular (3, 3) map of the normalized plane with
Kn[2] = (0, 0, 1): normalized coordinates are then those of Kn Xc, so that the paper's
projection matrix of eq. 5-11, a general 3 x 4 matrix fitted by least squares (11 unknowns,
not the 6 of a pose), is represented exactly: M ~ Kn [R | t] by RQ. Kn is the identity (None)
for every camera of `refined` calibration, and ideally near it for `paper` ones (a negative Kn[0, 0] marks a
fitted M that is a mirrored camera); R, t, the centre and the depth keep their meaning (Kn
changes neither the null space of M nor Zc).

`undistort` inverts the distortion by Newton's method on eq. 2-3 (the 2 x 2 Jacobian in
closed form), started from the distorted coordinates and run until the step is below 1e-9 in
normalized units (a few steps for the PIXY's lenses; the error left is far below that, about
the square of the last step) or 20 steps. Like the fixed-point iteration of Bouguet's
comp_distortion_oulu that OpenCV uses, it does not converge for distortion so strong that the
model folds over inside the image, and nothing here detects that case.

`CameraArray` stacks V cameras' parameters so that projection with its Jacobian,
undistortion and ray directions run over many points and all V cameras in one set of array
operations (the fusion's hot path). `CameraModel`'s own methods use the same kernels, so the
two agree to rounding.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_UNDISTORT_MAX_ITER = 20
_UNDISTORT_TOL = 1e-9


def _frozen(a: ArrayLike, shape: tuple[int, ...], name: str) -> FloatArray:
    arr = np.array(a, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True, eq=False)
class CameraModel:
    """One calibrated camera. fc, cc in pixels; R (3, 3) world->camera rotation; t (3,) metres.

    `image_size` is (width, height) in pixels when known (the PIXY gives 320 x 200).
    `Kn` (3, 3): the map of the normalized plane of a general (paper) projection matrix, see
    the module note; None for a rigid camera.
    """

    fc: tuple[float, float]
    cc: tuple[float, float]
    alpha_c: float
    kc: tuple[float, float, float, float, float]
    R: FloatArray
    t: FloatArray
    image_size: tuple[int, int] | None = None
    Kn: FloatArray | None = None
    _K: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        fc = tuple(float(v) for v in self.fc)
        cc = tuple(float(v) for v in self.cc)
        kc = tuple(float(v) for v in self.kc)
        if len(fc) != 2 or len(cc) != 2:
            raise ValueError("fc and cc must have two values each")
        if len(kc) != 5:
            raise ValueError(f"kc must have 5 values (k1, k2, p1, p2, k3), got {len(kc)}")
        if not (fc[0] > 0 and fc[1] > 0):
            raise ValueError(f"focal lengths must be positive, got {fc}")
        R = _frozen(self.R, (3, 3), "R")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("R must be a rotation matrix")
        object.__setattr__(self, "fc", fc)
        object.__setattr__(self, "cc", cc)
        object.__setattr__(self, "kc", kc)
        object.__setattr__(self, "alpha_c", float(self.alpha_c))
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", _frozen(self.t, (3,), "t"))
        K = np.array(
            [[fc[0], fc[0] * float(self.alpha_c), cc[0]], [0.0, fc[1], cc[1]], [0.0, 0.0, 1.0]]
        )
        K.setflags(write=False)
        object.__setattr__(self, "_K", K)
        if self.Kn is not None:
            Kn = _frozen(self.Kn, (3, 3), "Kn")
            if np.any(Kn[[1, 2, 2], [0, 0, 1]] != 0.0) or Kn[2, 2] != 1.0:
                raise ValueError("Kn must be upper triangular with Kn[2, 2] = 1")
            if Kn[0, 0] == 0 or Kn[1, 1] <= 0:
                raise ValueError("Kn must be invertible with Kn[1, 1] > 0")
            object.__setattr__(self, "Kn", None if np.array_equal(Kn, np.eye(3)) else Kn)

    # -- derived matrices -------------------------------------------------------------------

    @property
    def K(self) -> FloatArray:
        """(3, 3) intrinsic matrix with the skew term fc[0] * alpha_c."""
        return self._K

    @property
    def Rt(self) -> FloatArray:
        """(3, 4) extrinsic matrix [R | t]."""
        return np.hstack([self.R, self.t[:, None]])

    @property
    def normalized_projection(self) -> FloatArray:
        """(3, 4) Kn [R | t]: world points to homogeneous normalized coordinates."""
        Rt = self.Rt
        return Rt if self.Kn is None else self.Kn @ Rt

    @property
    def P(self) -> FloatArray:
        """(3, 4) projection matrix K Kn [R | t] to undistorted pixels (Kn = I when None)."""
        return self._K @ self.normalized_projection

    @property
    def M(self) -> FloatArray:
        """(3, 4) the paper's projection matrix to normalized coordinates, scaled so m34 = 1 (eq. 6).

        Undefined (division by ~0) when the world origin lies in the camera's focal plane.
        """
        Mn = self.normalized_projection
        out: FloatArray = Mn / float(Mn[2, 3])
        return out

    @property
    def center(self) -> FloatArray:
        """(3,) optical centre in world coordinates, metres."""
        return -self.R.T @ self.t

    @property
    def viewing_direction(self) -> FloatArray:
        """(3,) unit vector of the optical axis in world coordinates."""
        return np.array(self.R[2])

    @property
    def dist_coeffs(self) -> FloatArray:
        """(5,) kc as an OpenCV distCoeffs vector."""
        return np.array(self.kc)

    # -- construction -----------------------------------------------------------------------

    @classmethod
    def from_projection_matrix(
        cls,
        P: ArrayLike,
        kc: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
        image_size: tuple[int, int] | None = None,
    ) -> CameraModel:
        """Decompose a (3, 4) projection matrix (any scale or sign) into K, R, t by RQ."""
        K, R, t = decompose_projection_matrix(P)
        return cls(
            fc=(K[0, 0], K[1, 1]),
            cc=(K[0, 2], K[1, 2]),
            alpha_c=K[0, 1] / K[0, 0],
            kc=tuple(np.asarray(kc, dtype=np.float64).reshape(5)),  # type: ignore[arg-type]
            R=R,
            t=t,
            image_size=image_size,
        )

    @classmethod
    def looking_at(
        cls,
        center: ArrayLike,
        target: ArrayLike,
        fc: tuple[float, float],
        cc: tuple[float, float],
        kc: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
        image_size: tuple[int, int] | None = None,
    ) -> CameraModel:
        """A camera at `center` (3,) metres whose optical axis passes through `target` (3,),
        image x horizontal (perpendicular to world Z) and y pointing down. Not for a camera
        looking straight up or down."""
        c = np.asarray(center, dtype=np.float64).reshape(3)
        z = np.asarray(target, dtype=np.float64).reshape(3) - c
        z = z / np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x = x / np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        k = np.asarray(kc, dtype=np.float64).reshape(5)
        return cls(fc, cc, 0.0, (k[0], k[1], k[2], k[3], k[4]), R, -R @ c, image_size)

    def with_extrinsics(self, R: ArrayLike, t: ArrayLike) -> CameraModel:
        """The same intrinsics (and Kn) with another pose."""
        return CameraModel(self.fc, self.cc, self.alpha_c, self.kc, R, t, self.image_size, self.Kn)  # type: ignore[arg-type]

    # -- forward model ----------------------------------------------------------------------

    def world_to_camera(self, points: ArrayLike) -> FloatArray:
        """points: (N, 3) world metres -> (N, 3) camera coordinates."""
        X = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out: FloatArray = X @ self.R.T + self.t
        return out

    def depth(self, points: ArrayLike) -> FloatArray:
        """(N,) Zc of world points: positive in front of the camera."""
        return self.world_to_camera(points)[:, 2]

    def distort(self, xn: ArrayLike) -> FloatArray:
        """xn: (N, 2) normalized -> (N, 2) distorted normalized coordinates (eq. 2-3)."""
        x = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
        xd, yd, _, _, _ = _distort_kernel(x[:, 0], x[:, 1], _coefficients(self.kc))
        return np.stack([xd, yd], axis=1)

    def distorted_to_pixels(self, xd: ArrayLike) -> FloatArray:
        """xd: (N, 2) distorted normalized -> (N, 2) pixels (eq. 4)."""
        x = np.asarray(xd, dtype=np.float64).reshape(-1, 2)
        u = self.fc[0] * (x[:, 0] + self.alpha_c * x[:, 1]) + self.cc[0]
        v = self.fc[1] * x[:, 1] + self.cc[1]
        return np.stack([u, v], axis=1)

    def normalized_to_pixels(self, xn: ArrayLike) -> FloatArray:
        """xn: (N, 2) normalized (undistorted) -> (N, 2) pixels, distortion applied."""
        return self.distorted_to_pixels(self.distort(xn))

    def project(self, points: ArrayLike) -> FloatArray:
        """points: (N, 3) world metres -> (N, 2) pixels (distorted), as cv2.projectPoints.

        Points at or behind the focal plane give inf/nan or mirrored pixels; check `depth`.
        """
        q = self._normalized_homogeneous(points)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = q[:, :2] / q[:, 2:3]
        return self.normalized_to_pixels(xn)

    def _normalized_homogeneous(self, points: ArrayLike) -> FloatArray:
        """(N, 3) Kn Xc; its third coordinate is Zc."""
        Xc = self.world_to_camera(points)
        return Xc if self.Kn is None else Xc @ self.Kn.T

    def project_with_jacobian(self, points: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """points: (N, 3) -> pixels (N, 2) and d pixel / d point (N, 2, 3) in px per metre."""
        q = self._normalized_homogeneous(points)
        A = self.R if self.Kn is None else self.Kn @ self.R
        pix, Jq = _project_kernel(q, self.fc, self.cc, self.alpha_c, _coefficients(self.kc))
        J: FloatArray = Jq @ A
        return pix, J

    # -- inverse model ----------------------------------------------------------------------

    def pixels_to_distorted(self, pixels: ArrayLike) -> FloatArray:
        """pixels: (N, 2) -> (N, 2) distorted normalized coordinates (eq. 4 inverted)."""
        p = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        yd = (p[:, 1] - self.cc[1]) / self.fc[1]
        xd = (p[:, 0] - self.cc[0]) / self.fc[0] - self.alpha_c * yd
        return np.stack([xd, yd], axis=1)

    def undistort(self, pixels: ArrayLike) -> FloatArray:
        """pixels: (N, 2) -> (N, 2) undistorted normalized coordinates (eq. 1-4 inverted).

        Newton's method on eq. 2-3 to 1e-9 (see module note); NaN pixels stay NaN.
        """
        xd = self.pixels_to_distorted(pixels)
        k1, k2, p1, p2, k3 = self.kc
        if k1 == k2 == p1 == p2 == k3 == 0.0:
            return xd
        return _undistort_kernel(xd, _coefficients(self.kc))

    def rays(self, pixels: ArrayLike) -> FloatArray:
        """pixels: (N, 2) -> (N, 3) unit ray directions in world coordinates."""
        d = self.directions(self.undistort(pixels))
        out: FloatArray = d / np.linalg.norm(d, axis=1, keepdims=True)
        return out

    def directions(self, xn: ArrayLike) -> FloatArray:
        """xn: (N, 2) normalized -> (N, 3) world directions (not unit) of their rays."""
        x = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
        h: FloatArray = np.hstack([x, np.ones((len(x), 1))])
        if self.Kn is not None:
            h = np.asarray(np.linalg.solve(self.Kn, h.T).T, dtype=np.float64)
        out: FloatArray = h @ self.R
        return out


def decompose_projection_matrix(P: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """RQ decomposition of a (3, 4) projection matrix into K (K[2,2] = 1, positive diagonal),
    a rotation R (det +1) and t, with P ~ K [R | t] up to a (possibly negative) scale."""
    Pm = np.array(P, dtype=np.float64).reshape(3, 4)
    if np.linalg.det(Pm[:, :3]) < 0:
        Pm = -Pm
    K, R = scipy.linalg.rq(Pm[:, :3])
    D = np.diag(np.sign(np.diag(K)))
    K = K @ D
    R = D @ R
    scale = K[2, 2]
    K = K / scale
    t = np.linalg.solve(K, Pm[:, 3] / scale)
    return K, R, t


def _coefficients(kc: Any) -> tuple[Any, ...]:
    """kc = (k1, k2, p1, p2, k3), scalars or arrays, -> the coefficients `_distort_kernel`
    takes: k1, k2, k3, p1, p2, 2 k2, 3 k3, 2 p1, 2 p2."""
    k1, k2, p1, p2, k3 = kc
    return k1, k2, k3, p1, p2, 2.0 * k2, 3.0 * k3, 2.0 * p1, 2.0 * p2


def _distort_kernel(
    x: FloatArray, y: FloatArray, co: tuple[Any, ...]
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Eq. 2-3 on normalized x, y (any shape) with the coefficients of `_coefficients`
    (scalars, or arrays broadcasting against x): distorted xd, yd and the Jacobian entries
    d xd/dx, d xd/dy = d yd/dx, d yd/dy. Written for few array operations:
    xd = x (radial + s) + p2 r2 and yd = y (radial + s) + p1 r2 with s = 2 p1 y + 2 p2 x."""
    k1, k2, k3, p1, p2, k2_2, k3_3, p1_2, p2_2 = co
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dr = k1 + r2 * (k2_2 + k3_3 * r2)  # d radial / d r2
    a = p2_2 * x
    b = p1_2 * y
    rs = radial + (a + b)
    xd = x * rs + p2 * r2
    yd = y * rs + p1 * r2
    j_xx = rs + 2.0 * (xx * dr + a)
    j_xy = 2.0 * (xy * dr) + (p1_2 * x + p2_2 * y)
    j_yy = rs + 2.0 * (yy * dr + b)
    return xd, yd, j_xx, j_xy, j_yy


def _project_kernel(
    q: FloatArray, fc: Any, cc: Any, alpha: Any, co: tuple[Any, ...]
) -> tuple[FloatArray, FloatArray]:
    """q (..., 3) homogeneous normalized coordinates (Kn Xc) -> pixels (..., 2) and
    d pixel / d q (..., 2, 3). fc, cc: (2,) or (2, ...); alpha: scalar or (...); co as
    `_coefficients` gives them, all broadcasting against q[..., 0]."""
    fx, fy = fc
    cx, cy = cc
    iz = 1.0 / q[..., 2]
    x = q[..., 0] * iz
    y = q[..., 1] * iz
    xd, yd, j_xx, j_xy, j_yy = _distort_kernel(x, y, co)
    pix = np.empty((*q.shape[:-1], 2))
    pix[..., 0] = fx * (xd + alpha * yd) + cx
    pix[..., 1] = fy * yd + cy
    du_dx = fx * (j_xx + alpha * j_xy) * iz
    du_dy = fx * (j_xy + alpha * j_yy) * iz
    dv_dx = fy * j_xy * iz
    dv_dy = fy * j_yy * iz
    J = np.empty((*q.shape[:-1], 2, 3))
    J[..., 0, 0] = du_dx
    J[..., 0, 1] = du_dy
    J[..., 0, 2] = -(du_dx * x + du_dy * y)
    J[..., 1, 0] = dv_dx
    J[..., 1, 1] = dv_dy
    J[..., 1, 2] = -(dv_dx * x + dv_dy * y)
    return pix, J


def _undistort_kernel(xd: FloatArray, co: tuple[Any, ...]) -> FloatArray:
    """Distorted (..., 2) -> undistorted (..., 2) normalized coordinates by Newton's method on
    eq. 2-3 (module note), co (`_coefficients`) broadcasting against xd[..., 0]. NaN stays
    NaN."""
    tx, ty = xd[..., 0], xd[..., 1]
    x, y = tx.copy(), ty.copy()
    for _ in range(_UNDISTORT_MAX_ITER):
        fx, fy, a, b, d = _distort_kernel(x, y, co)
        ex, ey = fx - tx, fy - ty
        with np.errstate(divide="ignore", invalid="ignore"):
            det = a * d - b * b
            sx = (d * ex - b * ey) / det
            sy = (a * ey - b * ex) / det
        x = x - sx
        y = y - sy
        step = np.fmax(np.abs(sx), np.abs(sy))
        if not np.any(step > _UNDISTORT_TOL):  # NaN compares false: done once all are
            break
    out = np.empty(xd.shape)
    out[..., 0] = x
    out[..., 1] = y
    return out


class CameraArray:
    """V cameras as stacked arrays: the camera model over many points and all V cameras at
    once. Shapes: N points, V cameras (in the order given). Built once per set of cameras
    (cheap, but not free: keep it when the same cameras fuse many groups)."""

    __slots__ = (
        "A",
        "M",
        "Mn",
        "alpha",
        "b",
        "cameras",
        "cc",
        "centers",
        "co",
        "co_points",
        "coefficients",
        "fc",
        "kc",
        "ray_map",
    )

    def __init__(self, cameras: Sequence[CameraModel]) -> None:
        self.cameras = tuple(cameras)
        self.Mn = np.stack([c.normalized_projection for c in self.cameras])  # (V, 3, 4)
        self.M = np.stack([c.M for c in self.cameras])  # (V, 3, 4), m34 = 1
        self.fc = np.ascontiguousarray(np.array([c.fc for c in self.cameras]).T)  # (2, V)
        self.cc = np.ascontiguousarray(np.array([c.cc for c in self.cameras]).T)  # (2, V)
        self.alpha = np.array([c.alpha_c for c in self.cameras])  # (V,)
        self.kc = np.array([c.kc for c in self.cameras]).T  # (5, V)
        self.centers = np.stack([c.center for c in self.cameras])  # (V, 3)
        # world direction of the ray through normalized (x, y): (x, y, 1) @ ray_map[v]
        self.ray_map = np.stack(
            [c.R if c.Kn is None else np.linalg.solve(c.Kn.T, c.R) for c in self.cameras]
        )
        self._derive()

    def _derive(self) -> None:
        """The arrays computed from Mn and kc (the kernels' A, b, coefficients)."""
        self.A = np.ascontiguousarray(self.Mn[:, :, :3])  # (V, 3, 3) Kn R
        self.b = np.ascontiguousarray(self.Mn[:, :, 3])  # (V, 3) Kn t
        self.co = _coefficients(self.kc)  # each (V,)
        self.co_points = tuple(c[:, None] for c in self.co)  # each (V, 1)
        self.coefficients = np.ascontiguousarray(np.stack(self.co))  # (9, V), for kernels

    @classmethod
    def join(cls, parts: Sequence[CameraArray]) -> CameraArray:
        """The CameraArray of the parts' cameras one after another, from the parts' arrays
        (each camera's entries are computed per camera, so they are those of constructing
        it from the cameras, bit for bit; kc may differ in memory order only)."""
        out = cls.__new__(cls)
        out.cameras = tuple(c for p in parts for c in p.cameras)
        out.Mn = np.concatenate([p.Mn for p in parts])
        out.M = np.concatenate([p.M for p in parts])
        out.fc = np.concatenate([p.fc for p in parts], axis=1)
        out.cc = np.concatenate([p.cc for p in parts], axis=1)
        out.alpha = np.concatenate([p.alpha for p in parts])
        out.kc = np.concatenate([p.kc for p in parts], axis=1)
        out.centers = np.concatenate([p.centers for p in parts])
        out.ray_map = np.concatenate([p.ray_map for p in parts])
        out._derive()
        return out

    def __len__(self) -> int:
        return len(self.cameras)

    def project_with_jacobian(
        self, points: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """points (N, 3) metres -> pixels (N, V, 2), d pixel / d point (N, V, 2, 3) in px per
        metre, and depths Zc (N, V) (positive in front)."""
        q = np.einsum("vij,nj->nvi", self.A, points) + self.b
        pix, Jq = _project_kernel(q, self.fc, self.cc, self.alpha, self.co)
        J: FloatArray = Jq @ self.A
        return pix, J, q[..., 2]

    def undistort(self, pixels: FloatArray) -> FloatArray:
        """pixels (V, N, 2) -> (V, N, 2) undistorted normalized coordinates; NaN stays NaN."""
        p = np.asarray(pixels, dtype=np.float64)
        yd = (p[..., 1] - self.cc[1][:, None]) / self.fc[1][:, None]
        xd = (p[..., 0] - self.cc[0][:, None]) / self.fc[0][:, None] - self.alpha[:, None] * yd
        return _undistort_kernel(np.stack([xd, yd], axis=-1), self.co_points)

    def directions(self, xn: FloatArray) -> FloatArray:
        """xn (V, N, 2) normalized -> (V, N, 3) world directions (not unit) of their rays."""
        out: FloatArray = (
            xn[..., 0:1] * self.ray_map[:, None, 0]
            + xn[..., 1:2] * self.ray_map[:, None, 1]
            + self.ray_map[:, None, 2]
        )
        return out
