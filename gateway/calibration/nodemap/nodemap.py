"""The node map: result type, NODEMAP.json, and the parts both methods share.

NODEMAP.json (docs/nodemap.md):
    {"frame": "relative" | "world", "method": "ours" | "thesis", "unit_m": r,
     "nodes": [{"id": i, "position": [x, y] | null, "heading": rad | null,
                "good": bool, "residual_m": x | null}, ...]}

"relative" maps are defined up to a rigid motion (the base node's frame for `thesis`, the
same gauge for `ours`); with three or more anchors the map is moved onto them by the best
rigid transform and the frame is "world". With compass readings the headings are
compass-referenced. residual_m is the RMS disagreement, in metres, between the map and the
ranges that node measured; null when the node is unplaced or measured no range.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from gateway.calibration.nodemap.idmap import RangeGraph, build_id_map
from gateway.calibration.nodemap.measurements import Measurements
from gateway.calibration.nodemap.merge import LocalMap, fit_transform
from gateway.calibration.nodemap.visionmap import vision_map, wrap_angle

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Associate = Callable[[FloatArray, FloatArray, int, float], IntArray]


@dataclass(frozen=True, slots=True)
class NodeMap:
    """A calibrated node map over meas.ids.

    ids (N,); positions (N, 2) metres, NaN where unplaced; headings (N,) radians, NaN where
    unknown; good (N,) bool; residual_m (N,) NaN where undefined; frame "relative" or "world".
    """

    frame: str
    method: str
    unit_m: float
    ids: IntArray
    positions: FloatArray
    headings: FloatArray
    good: BoolArray
    residual_m: FloatArray

    def to_json(self) -> dict[str, Any]:
        def num(v: float) -> float | None:
            return None if not math.isfinite(v) else round(float(v), 6)

        nodes = []
        for k, node in enumerate(self.ids):
            pos = self.positions[k]
            nodes.append(
                {
                    "id": int(node),
                    "position": None
                    if not np.all(np.isfinite(pos))
                    else [round(float(pos[0]), 6), round(float(pos[1]), 6)],
                    "heading": num(float(self.headings[k])),
                    "good": bool(self.good[k]),
                    "residual_m": num(float(self.residual_m[k])),
                }
            )
        return {
            "frame": self.frame,
            "method": self.method,
            "unit_m": round(self.unit_m, 6),
            "nodes": nodes,
        }

    def write(self, path: str | Path) -> None:
        """Write NODEMAP.json (atomic: a temporary file renamed over the target)."""
        target = Path(path)
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1) + "\n", encoding="utf-8")
        tmp.replace(target)


def estimate_unit(meas: Measurements, graph: RangeGraph) -> float:
    """The thesis' normalising distance r, estimated as the median nearest-neighbour range.

    On the thesis grid this is about 0.9 r at 10 % placement error; thresholds are loose
    enough for that. Falls back to 1 m without ranges.
    """
    if meas.edges.shape[0] == 0:
        return 1.0
    w = graph.weights
    counts = np.diff(w.indptr)
    has = counts > 0
    mins = np.minimum.reduceat(w.data, w.indptr[:-1][has])
    return float(np.median(mins))


def build_local_map(
    meas: Measurements,
    graph: RangeGraph,
    k: int,
    associate: Associate,
    unit: float,
    *,
    refine: bool,
) -> LocalMap | None:
    """ID map + vision map + association of node k (thesis 3.1): its local map (node first, at
    the origin, heading along +x, the vision map's metric coordinates) or None when it saw or
    heard nothing usable."""
    vis = vision_map(meas.vision[k])
    if vis.shape[0] == 0 or graph.neighbours(k).shape[0] == 0:
        return None
    idm = build_id_map(graph, k, refine=refine)
    assoc = associate(idm.xy, vis, 0, unit)
    hit = assoc >= 0
    ids = np.concatenate([[k], idm.members[assoc[hit]]]).astype(np.int64)
    xy = np.vstack([np.zeros((1, 2)), vis[hit]])
    return LocalMap(ids=ids, xy=xy)


def build_local_maps(
    meas: Measurements,
    graph: RangeGraph,
    associate: Associate,
    unit: float,
    *,
    refine: bool,
) -> list[LocalMap | None]:
    """build_local_map for every node."""
    return [build_local_map(meas, graph, k, associate, unit, refine=refine) for k in range(meas.n)]


def range_residuals(meas: Measurements, positions: FloatArray) -> FloatArray:
    """(N,) RMS of (map distance - measured range) over each node's placed ranges, metres."""
    n = meas.n
    a, b = meas.edges[:, 0], meas.edges[:, 1]
    ok = np.all(np.isfinite(positions[a]), axis=1) & np.all(np.isfinite(positions[b]), axis=1)
    a, b = a[ok], b[ok]
    res = np.linalg.norm(positions[a] - positions[b], axis=1) - meas.dist[ok]
    sq = np.bincount(a, res**2, minlength=n) + np.bincount(b, res**2, minlength=n)
    cnt = np.bincount(a, minlength=n) + np.bincount(b, minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.sqrt(sq / cnt)
    return np.where(cnt > 0, out, np.nan)


def to_world(
    meas: Measurements, positions: FloatArray, headings: FloatArray
) -> tuple[str, FloatArray, FloatArray]:
    """Move a relative map onto the anchors (>= 3 placed) by the best rigid transform."""
    has = np.all(np.isfinite(meas.anchors), axis=1) & np.all(np.isfinite(positions), axis=1)
    if has.sum() < 3:
        return "relative", positions, headings
    t = fit_transform(positions[has], meas.anchors[has], scale=False, reflection=False)
    return "world", t.apply(positions), wrap_angle(headings + t.angle)
