"""Vision maps: the neighbours a node's camera sees, in the node's own frame, without IDs (thesis 3.1.1).

A VisionReport gives (range_m, bearing_rad) per seen blob, bearing counter-clockwise from the
node's heading; the vision map is those points in Cartesian form with the node at the origin
and its heading along +x. A node at global position p with heading h that sees (rho, beta) puts
the seen node at p + rho * (cos(h + beta), sin(h + beta)).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def vision_map(seen: FloatArray, max_range: float | None = None) -> FloatArray:
    """seen: (K, 2) (range_m, bearing_rad) -> (K', 2) metres in the node frame.

    max_range, when given, keeps only blobs closer than it (a node may limit its vision map to
    the range where its camera's distance estimate is trusted).
    """
    if seen.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.float64)
    rho, beta = seen[:, 0], seen[:, 1]
    if max_range is not None:
        keep = rho <= max_range
        rho, beta = rho[keep], beta[keep]
    return np.column_stack([rho * np.cos(beta), rho * np.sin(beta)])


def rotation(theta: float) -> FloatArray:
    """2 x 2 counter-clockwise rotation by theta radians."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]], dtype=np.float64)


def wrap_angle(a: npt.ArrayLike) -> FloatArray:
    """Angles wrapped into [-pi, pi)."""
    return np.asarray((np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi)
