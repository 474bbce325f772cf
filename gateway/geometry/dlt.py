"""Direct linear transforms: triangulation of points and resection of a projection matrix.

`triangulate_dlt` is the homogeneous linear triangulation (Hartley & Zisserman 12.2): for each
view two rows x * P3 - P1 and y * P3 - P2, the point is the right singular vector of the
smallest singular value. The rows are not rescaled, so two views give exactly what
cv2.triangulatePoints gives. Views with a NaN coordinate are left out (their rows are zero).
Vectorised over N points and V views, with a batched SVD.

`resection_dlt` estimates a (3, 4) projection matrix from N >= 6 world-image correspondences
with Hartley's normalisation (centroid to the origin, mean distance sqrt(2) in the image and
sqrt(3) in the world), which keeps the linear system well conditioned. It needs the world
points not all on one plane.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def dlt_rows(projections: Sequence[ArrayLike] | FloatArray, coords: ArrayLike) -> FloatArray:
    """projections: V matrices (3, 4); coords: (V, N, 2) image coordinates in the same units
    as the matrices (pixels for K [R|t], normalized for [R|t]). Returns A: (N, 2V, 4), with
    zero rows for views whose coordinates are NaN."""
    x = np.asarray(coords, dtype=np.float64)
    P = np.asarray(projections, dtype=np.float64).reshape(-1, 3, 4)  # (V, 3, 4)
    V, N = x.shape[0], x.shape[1]
    ok = np.all(np.isfinite(x), axis=2)  # (V, N)
    xv = np.where(ok[..., None], x, 0.0)
    rows = xv[..., :, None] * P[:, None, 2, None, :] - P[:, None, :2, :]  # (V, N, 2, 4)
    rows = np.where(ok[..., None, None], rows, 0.0)
    out: FloatArray = rows.transpose(1, 0, 2, 3).reshape(N, 2 * V, 4)
    return out


def triangulate_dlt_homogeneous(
    projections: Sequence[ArrayLike] | FloatArray, coords: ArrayLike
) -> FloatArray:
    """As `triangulate_dlt` but returns the homogeneous (N, 4) unit solutions."""
    A = dlt_rows(projections, coords)
    _, _, vt = np.linalg.svd(A)
    out: FloatArray = vt[:, -1, :]
    return out


def triangulate_dlt(projections: Sequence[ArrayLike] | FloatArray, coords: ArrayLike) -> FloatArray:
    """projections: V (3, 4) matrices; coords: (V, N, 2) -> (N, 3) points (nan when the
    solution is at infinity)."""
    Xh = triangulate_dlt_homogeneous(projections, coords)
    with np.errstate(divide="ignore", invalid="ignore"):
        out: FloatArray = Xh[:, :3] / Xh[:, 3:4]
    return out


def _normalising_transform(points: FloatArray) -> FloatArray:
    """Similarity T with T @ [p, 1] centred at 0 and mean distance sqrt(dim)."""
    dim = points.shape[1]
    centroid = points.mean(axis=0)
    mean_dist = float(np.mean(np.linalg.norm(points - centroid, axis=1)))
    s = np.sqrt(dim) / mean_dist if mean_dist > 0 else 1.0
    T = np.eye(dim + 1)
    T[:dim, :dim] *= s
    T[:dim, dim] = -s * centroid
    return T


def resection_dlt(world: ArrayLike, image: ArrayLike) -> FloatArray:
    """world: (N, 3) metres, image: (N, 2) coordinates -> (3, 4) projection matrix, scaled so
    that its third row's first three entries have unit norm and points in front have
    positive depth. Hartley-normalised; N >= 6 and not coplanar."""
    X = np.asarray(world, dtype=np.float64).reshape(-1, 3)
    x = np.asarray(image, dtype=np.float64).reshape(-1, 2)
    if len(X) != len(x):
        raise ValueError(f"{len(X)} world points but {len(x)} image points")
    if len(X) < 6:
        raise ValueError(f"resection needs at least 6 points, got {len(X)}")
    Tw = _normalising_transform(X)
    Ti = _normalising_transform(x)
    Xn = np.hstack([X, np.ones((len(X), 1))]) @ Tw.T
    xn = np.hstack([x, np.ones((len(x), 1))]) @ Ti.T
    N = len(X)
    A = np.zeros((2 * N, 12))
    A[0::2, 0:4] = Xn
    A[0::2, 8:12] = -xn[:, 0:1] * Xn
    A[1::2, 4:8] = Xn
    A[1::2, 8:12] = -xn[:, 1:2] * Xn
    _, _, vt = np.linalg.svd(A)
    Pn = vt[-1].reshape(3, 4)
    P = np.linalg.solve(Ti, Pn) @ Tw
    P = P / np.linalg.norm(P[2, :3])
    depth = np.hstack([X, np.ones((N, 1))]) @ P[2]
    if np.median(depth) < 0:
        P = -P
    out: FloatArray = P
    return out
