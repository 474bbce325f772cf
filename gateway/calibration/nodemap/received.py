"""MEAS.json (gateway/calibration/nodemap/measurements.py, docs/nodemap.md) from what the
live gateway received: the newest ranging and vision rounds the registry keeps per node.

Wire units become MEAS.json's: millimetres to metres, bearings and compass headings from
wire units (protocol/layout.py ANGLE_SCALE per radian) to radians. Only nodes that sent
ranging or vision data are listed, and ranges to a node that is not listed are left out, so
the result always parses. Pure: reads the records it is given, keeps nothing.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from gateway.core.registry import NodeRecord
from protocol import layout as L

__all__ = ["measurements_from_nodes"]


def measurements_from_nodes(nodes: Mapping[int, NodeRecord]) -> dict[str, Any]:
    """A MEAS.json object from the registry's node records (node id -> record)."""
    ids: list[int] = []
    ranges: list[list[float]] = []
    vision: list[dict[str, Any]] = []
    compass: dict[str, float] = {}
    for node_id, rec in sorted(nodes.items()):
        if not rec.ranging and not rec.vision:
            continue
        ids.append(node_id)
        for part in rec.ranging.values():
            for e in part.entries:
                ranges.append([node_id, e.neighbour, e.distance_mm / 1000.0])
        seen: list[list[float]] = []
        for vpart in rec.vision.values():
            seen.extend([e.range_mm / 1000.0, e.bearing / L.ANGLE_SCALE] for e in vpart.entries)
            if vpart.compass is not None:
                compass[str(node_id)] = vpart.compass / L.ANGLE_SCALE
        if rec.vision:
            vision.append({"node": node_id, "seen": seen})
    known = set(ids)
    ranges = [r for r in ranges if r[1] in known]
    out: dict[str, Any] = {"nodes": ids, "ranges": ranges, "vision": vision}
    if compass:
        out["compass"] = compass
    return out
