"""Scoring a node map against ground truth (for tests and the benchmark, not for calibration).

The map is aligned to truth by the best rigid transform (no scale, no reflection: a mirrored
map is a wrong map), fitted robustly: fit on all placed nodes, then twice more on the nodes
within half a spacing of truth. A node is "correct" when it lands within half a spacing of its
true position, i.e. its ID is at the right place on the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from gateway.calibration.nodemap.merge import fit_transform
from gateway.calibration.nodemap.visionmap import wrap_angle

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class MapScore:
    """share_correct / share_placed over all nodes; mse_r2 over placed nodes in r^2;
    heading_median_deg over nodes with a heading; map_correct when every node is correct."""

    share_correct: float
    share_placed: float
    mse_r2: float
    heading_median_deg: float
    map_correct: bool


def score_map(
    positions: FloatArray,
    headings: FloatArray,
    true_positions: FloatArray,
    true_headings: FloatArray,
    spacing: float,
) -> MapScore:
    """positions, true_positions (N, 2) metres (NaN = unplaced); headings (N,) radians."""
    placed = np.all(np.isfinite(positions), axis=1)
    n = len(placed)
    if placed.sum() < 3:
        return MapScore(0.0, float(placed.mean()) if n else 0.0, float("inf"), float("nan"), False)
    use = placed.copy()
    for _ in range(3):
        t = fit_transform(positions[use], true_positions[use], scale=False, reflection=False)
        err = np.full(n, np.inf)
        err[placed] = np.linalg.norm(t.apply(positions[placed]) - true_positions[placed], axis=1)
        within = err < 0.5 * spacing
        if within.sum() < 3:
            break
        use = within
    correct = err < 0.5 * spacing
    mse = float((err[placed] ** 2).mean() / spacing**2)
    has_h = placed & np.isfinite(headings)
    if has_h.any():
        herr = np.abs(wrap_angle(headings[has_h] + t.angle - true_headings[has_h]))
        hmed = float(np.degrees(np.median(herr)))
    else:
        hmed = float("nan")
    return MapScore(
        share_correct=float(correct.mean()),
        share_placed=float(placed.mean()),
        mse_r2=mse,
        heading_median_deg=hmed,
        map_correct=bool(correct.all()),
    )
