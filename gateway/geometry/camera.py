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

`undistort` is the fixed-point iteration of Bouguet's comp_distortion_oulu (which OpenCV also
uses), run until the step is below 1e-14 or 100 iterations: it does not converge for distortion
so strong that the model folds over inside the image, and nothing here detects that case.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_UNDISTORT_MAX_ITER = 100
_UNDISTORT_TOL = 1e-14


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
        k1, k2, p1, p2, k3 = self.kc
        xx, yy = x[:, 0], x[:, 1]
        r2 = xx * xx + yy * yy
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * xx * yy + p2 * (r2 + 2.0 * xx * xx)
        dy = p1 * (r2 + 2.0 * yy * yy) + 2.0 * p2 * xx * yy
        return np.stack([xx * radial + dx, yy * radial + dy], axis=1)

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
        Xc = self._normalized_homogeneous(points)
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

    # -- inverse model ----------------------------------------------------------------------

    def pixels_to_distorted(self, pixels: ArrayLike) -> FloatArray:
        """pixels: (N, 2) -> (N, 2) distorted normalized coordinates (eq. 4 inverted)."""
        p = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        yd = (p[:, 1] - self.cc[1]) / self.fc[1]
        xd = (p[:, 0] - self.cc[0]) / self.fc[0] - self.alpha_c * yd
        return np.stack([xd, yd], axis=1)

    def undistort(self, pixels: ArrayLike) -> FloatArray:
        """pixels: (N, 2) -> (N, 2) undistorted normalized coordinates (eq. 1-4 inverted).

        The fixed-point iteration of comp_distortion_oulu, to convergence (see module note).
        """
        xd = self.pixels_to_distorted(pixels)
        k1, k2, p1, p2, k3 = self.kc
        if k1 == k2 == p1 == p2 == k3 == 0.0:
            return xd
        x = xd.copy()
        finite = np.all(np.isfinite(xd), axis=1)
        for _ in range(_UNDISTORT_MAX_ITER):
            xx, yy = x[:, 0], x[:, 1]
            r2 = xx * xx + yy * yy
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2.0 * p1 * xx * yy + p2 * (r2 + 2.0 * xx * xx)
            dy = p1 * (r2 + 2.0 * yy * yy) + 2.0 * p2 * xx * yy
            new = np.stack([(xd[:, 0] - dx) / radial, (xd[:, 1] - dy) / radial], axis=1)
            step = float(np.max(np.abs(new[finite] - x[finite]), initial=0.0))
            x = new
            if not step > _UNDISTORT_TOL:  # also stops on nan
                break
        return x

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
