"""Scoring a node map against ground truth (for tests and the benchmark, not for calibration).

The map is aligned to truth by the best rigid transform (no scale, no reflection: a mirrored
map is a wrong map), fitted robustly: fit on all placed nodes, then twice more on the nodes
within half a spacing of truth. A node is "correct" when it lands within half a spacing of its
true position, i.e. its ID is at the right place on the grid.

`score_local_map` scores one local map (the thesis' Tables 2-3 measure): its true MSE after
one rigid fit on all its nodes, with no reflection, beside the share of its IDs that land at
the right place; and, for comparison only, the MSE a fit that may mirror the map would report
(the thesis' "rotation and reflection factor"), which scores a mirrored, mostly wrong
association as a match.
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


@dataclass(frozen=True, slots=True)
class LocalMapScore:
    """mse_r2: rigid fit (no reflection) on all nodes, r^2; share_correct: nodes within half a
    spacing after that fit; mse_reflect_r2: the same fit allowed to mirror the map; mirrored:
    the mirrored fit is the better one (the association came out as a reflection)."""

    mse_r2: float
    share_correct: float
    mse_reflect_r2: float
    mirrored: bool


def score_local_map(xy: FloatArray, true_xy: FloatArray, spacing: float) -> LocalMapScore:
    """xy, true_xy (K, 2) metres, K >= 3, row k of both is the same ID; spacing in metres."""
    if xy.shape != true_xy.shape or xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 3:
        raise ValueError(f"need two (K, 2) arrays with K >= 3, got {xy.shape} and {true_xy.shape}")
    rigid = fit_transform(xy, true_xy, scale=False, reflection=False)
    err = np.linalg.norm(rigid.apply(xy) - true_xy, axis=1)
    mirror = fit_transform(xy, true_xy, scale=False, reflection=True)
    err_m = np.linalg.norm(mirror.apply(xy) - true_xy, axis=1)
    mse = float((err**2).mean() / spacing**2)
    mse_m = float((err_m**2).mean() / spacing**2)
    return LocalMapScore(
        mse_r2=mse,
        share_correct=float((err < 0.5 * spacing).mean()),
        mse_reflect_r2=mse_m,
        mirrored=mse_m < mse - 1e-12,
    )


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
