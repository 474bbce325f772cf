"""The thesis' grid world: where the nodes of the `thesis-grid` scenario stand and what they measure.

What it is for: the emulator's `thesis-grid` scenario and the node-map tests and benchmark need
ground truth plus the measurements the nodes would report (TDoA ranges to radio neighbours and
the range and bearing of every neighbour their camera sees). This module makes both, with numpy
only; it imports nothing of `gateway`, so the node-map calibration is never checked against its
own model of the world.

The scenario is the thesis' chapter 4: n x n nodes on a grid with unit spacing r, each displaced
by Gaussian placement error (sigma = placement_error * r per axis), a random heading, radio range
1.95 r, vision range 2.1 / 3.1 / 4.1 r and 2 % ranging error. The thesis' cameras are
omnidirectional (chapter 2.1: "omnidirectional vision", "omnidirectional camera"; chapter 3.1.1:
the vision map covers all 360 degrees), so the field of view defaults to 2 pi; a narrower field
of view (a PIXY has about 75 degrees) keeps only the neighbours within +-fov/2 of the heading.
There are no obstacles (thesis assumption 1): every node inside vision range is seen.

Noise model (the thesis does not give numbers for the vision errors, only "range and angle
errors", Figure 6): ranging error is Gaussian with sigma = ranging_error * true distance and one
measurement per unordered pair; vision range error is Gaussian with sigma = vision_range_error *
true distance and bearing error is Gaussian with sigma = vision_bearing_error radians. Compass
readings are produced only when compass_error is given. The thesis' Tables 2-3 give what its
vision errors produce, the true MSE of base node 55's local map at 10 % placement error and
radio 2 r: 0.0176 r^2 at vision 3.1 r, 0.0293 at 4.1 r. The defaults, 2 % and 1 degree, give
0.0050 and 0.0288 (20 seeds); 4 % and 3 degrees give 0.0231 and 0.0442
(`bench/bench_nodemap.py --table2 [--vision-error 0.04,3]`).

Guarantees: the same seed and parameters give the same world and the same measurements, bit
for bit. Cost: O(N) memory and about O(N log N) time with a grid-bucket neighbour search, so
10,000 nodes take well under a second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class GridTruth:
    """Ground truth. ids: (N,) node ids; positions: (N, 2) metres; headings: (N,) radians."""

    ids: IntArray
    positions: FloatArray
    headings: FloatArray


@dataclass(frozen=True, slots=True)
class GridWorld:
    """A generated world: truth plus the raw measurements in arrays.

    ranges: (M, 3) rows (i, j, metres) with ids i < j; vision: per observing node, (K, 2) rows
    (range_m, bearing_rad) in the node's own orientation, bearing counter-clockwise from its
    heading; compass: per node id, radians (empty without a compass); anchors: per id, (x, y).
    """

    truth: GridTruth
    spacing: float
    ranges: FloatArray
    vision: dict[int, FloatArray]
    compass: dict[int, float]
    anchors: dict[int, tuple[float, float]]

    def measurements(self) -> dict[str, Any]:
        """The MEAS.json form of the measurements (see docs/nodemap.md)."""
        meas: dict[str, Any] = {
            "nodes": [int(i) for i in self.truth.ids],
            "ranges": [[int(r[0]), int(r[1]), float(r[2])] for r in self.ranges],
            "vision": [
                {"node": int(node), "seen": [[float(a), float(b)] for a, b in seen]}
                for node, seen in self.vision.items()
            ],
        }
        if self.compass:
            meas["compass"] = {str(k): float(v) for k, v in self.compass.items()}
        if self.anchors:
            meas["anchors"] = {str(k): [float(x), float(y)] for k, (x, y) in self.anchors.items()}
        return meas


def _pairs_within(positions: FloatArray, radius: float) -> tuple[IntArray, IntArray, FloatArray]:
    """All unordered pairs (a < b) closer than radius, by bucketing into radius-sized cells."""
    cell = np.floor(positions / radius).astype(np.int64)
    cell -= cell.min(axis=0)
    width = int(cell[:, 0].max()) + 3
    key = (cell[:, 0] + 1) * width + (cell[:, 1] + 1)
    order = np.argsort(key, kind="stable")
    sorted_keys = key[order]
    out_a: list[IntArray] = []
    out_b: list[IntArray] = []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            target = key + dx * width + dy
            lo = np.searchsorted(sorted_keys, target, side="left")
            hi = np.searchsorted(sorted_keys, target, side="right")
            counts = hi - lo
            src = np.repeat(np.arange(len(key)), counts)
            starts = np.repeat(lo, counts)
            offs = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
            dst = order[starts + offs]
            keep = src < dst
            out_a.append(src[keep])
            out_b.append(dst[keep])
    a = np.concatenate(out_a)
    b = np.concatenate(out_b)
    d = np.linalg.norm(positions[a] - positions[b], axis=1)
    keep = d < radius
    a, b, d = a[keep], b[keep], d[keep]
    order2 = np.lexsort((b, a))
    return a[order2], b[order2], d[order2]


def generate_grid(
    seed: int,
    n: int = 10,
    spacing: float = 1.0,
    placement_error: float = 0.1,
    radio_range: float = 1.95,
    vision_range: float = 3.1,
    ranging_error: float = 0.02,
    *,
    vision_range_error: float = 0.02,
    vision_bearing_error: float = math.radians(1.0),
    field_of_view: float = 2.0 * math.pi,
    compass_error: float | None = None,
    anchors: int = 0,
    first_id: int = 1,
    rows: int | None = None,
) -> GridWorld:
    """Place n x n nodes and measure what they would report.

    spacing is r in metres; placement_error, radio_range and vision_range are in units of r;
    ranging_error and vision_range_error are relative (sigma / true distance);
    vision_bearing_error and compass_error are radians; field_of_view is the full camera angle
    in radians (2 pi = omnidirectional, the thesis' camera). anchors > 0 reports the true
    positions of that many nodes (the four corners first, then spread over the grid). Node ids
    run row by row from first_id (the thesis numbers its 100 nodes 1..100). `rows`, when
    given, makes the grid n wide and `rows` high (n x n otherwise).
    """
    height = n if rows is None else rows
    if n < 2 or height < 2:
        raise ValueError(f"the grid must be at least 2 x 2, got {n} x {height}")
    count = n * height
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(height, dtype=np.float64))
    grid = np.column_stack([gx.ravel(), gy.ravel()]) * spacing
    positions = grid + rng.normal(0.0, placement_error * spacing, size=grid.shape)
    headings = rng.uniform(-math.pi, math.pi, size=count)
    ids = np.arange(first_id, first_id + count, dtype=np.int64)

    a, b, d = _pairs_within(positions, radio_range * spacing)
    measured = d * (1.0 + rng.normal(0.0, ranging_error, size=d.shape))
    ranges = np.column_stack([ids[a], ids[b], measured]).astype(np.float64)

    va, vb, vd = _pairs_within(positions, vision_range * spacing)
    # Both directions: a sees b and b sees a.
    obs = np.concatenate([va, vb])
    tgt = np.concatenate([vb, va])
    dist = np.concatenate([vd, vd])
    delta = positions[tgt] - positions[obs]
    bearing = np.arctan2(delta[:, 1], delta[:, 0]) - headings[obs]
    bearing = (bearing + math.pi) % (2.0 * math.pi) - math.pi
    in_view = np.abs(bearing) <= field_of_view / 2.0 + 1e-12
    obs, dist, bearing = obs[in_view], dist[in_view], bearing[in_view]
    seen_range = dist * (1.0 + rng.normal(0.0, vision_range_error, size=dist.shape))
    seen_bearing = bearing + rng.normal(0.0, vision_bearing_error, size=bearing.shape)
    seen_bearing = (seen_bearing + math.pi) % (2.0 * math.pi) - math.pi
    # The camera reports blobs in no particular order: sort by bearing so order carries no ID.
    order = np.lexsort((seen_bearing, obs))
    obs, seen_range, seen_bearing = obs[order], seen_range[order], seen_bearing[order]
    bounds = np.searchsorted(obs, np.arange(count + 1))
    vision = {
        int(ids[k]): np.column_stack(
            [seen_range[bounds[k] : bounds[k + 1]], seen_bearing[bounds[k] : bounds[k + 1]]]
        )
        for k in range(count)
    }

    compass: dict[int, float] = {}
    if compass_error is not None:
        noisy = headings + rng.normal(0.0, compass_error, size=headings.shape)
        noisy = (noisy + math.pi) % (2.0 * math.pi) - math.pi
        compass = {int(i): float(h) for i, h in zip(ids, noisy, strict=True)}

    anchor_map: dict[int, tuple[float, float]] = {}
    if anchors > 0:
        corners = [0, n - 1, n * (height - 1), count - 1]
        rest = [int(k) for k in rng.permutation(count) if int(k) not in corners]
        for k in (corners + rest)[:anchors]:
            anchor_map[int(ids[k])] = (float(positions[k, 0]), float(positions[k, 1]))

    return GridWorld(
        truth=GridTruth(ids=ids, positions=positions, headings=headings),
        spacing=spacing,
        ranges=ranges,
        vision=vision,
        compass=compass,
        anchors=anchor_map,
    )
