"""MEAS.json: what the nodes measured, parsed and checked into arrays.

Format (docs/nodemap.md):
    {"nodes": [id, ...],
     "ranges": [[i, j, metres], ...],
     "vision": [{"node": i, "seen": [[range_m, bearing_rad], ...]}, ...],
     "compass": {"i": rad, ...},          optional
     "anchors": {"i": [x, y], ...}}       optional

Every problem raises MeasurementsError whose message names the field by its JSON path
(`ranges[3][2]`, `vision[0].seen[5][1]`, `anchors."7"`) and says what was expected. Ranges
given twice (i, j and j, i) are averaged; a range from a node to itself, an unknown id or a
non-positive distance is an error, not silently dropped.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class MeasurementsError(ValueError):
    """MEAS.json content that cannot be used; the message names the field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


@dataclass(frozen=True, slots=True)
class Measurements:
    """Measurements over nodes indexed 0..N-1 (ids[k] is the id of index k).

    ids: (N,) node ids, ascending; edges: (M, 2) index pairs a < b, unique; dist: (M,) metres;
    vision: N arrays (K_k, 2) of (range_m, bearing_rad), empty when a node saw nothing;
    compass: (N,) radians, NaN where none; anchors: (N, 2) metres, NaN where none.
    """

    ids: IntArray
    edges: IntArray
    dist: FloatArray
    vision: tuple[FloatArray, ...]
    compass: FloatArray
    anchors: FloatArray

    @property
    def n(self) -> int:
        return int(self.ids.shape[0])

    def index_of(self, node_id: int) -> int:
        k = int(np.searchsorted(self.ids, node_id))
        if k >= self.n or int(self.ids[k]) != node_id:
            raise KeyError(node_id)
        return k


def _number(value: Any, field: str, what: str = "a number") -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MeasurementsError(field, f"expected {what}, got {json.dumps(value)[:40]}")
    out = float(value)
    if not math.isfinite(out):
        raise MeasurementsError(field, f"expected a finite number, got {out}")
    return out


def _node_id(value: Any, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise MeasurementsError(field, f"expected an integer node id, got {json.dumps(value)[:40]}")
    return int(value)


def _list(value: Any, field: str, length: int | None = None) -> list[Any]:
    if not isinstance(value, list):
        raise MeasurementsError(field, f"expected a list, got {type(value).__name__}")
    if length is not None and len(value) != length:
        raise MeasurementsError(field, f"expected {length} items, got {len(value)}")
    return value


def _key_id(key: str, field: str, known: dict[int, int]) -> int:
    try:
        node = int(key)
    except ValueError:
        raise MeasurementsError(field, f"key {key!r} is not a node id") from None
    if node not in known:
        raise MeasurementsError(field, f"node {node} is not in nodes")
    return known[node]


def parse_measurements(data: Any) -> Measurements:
    """Check a decoded MEAS.json object and turn it into arrays (see the module comment)."""
    if not isinstance(data, dict):
        raise MeasurementsError("$", f"expected an object, got {type(data).__name__}")
    unknown = set(data) - {"nodes", "ranges", "vision", "compass", "anchors"}
    if unknown:
        raise MeasurementsError(sorted(unknown)[0], "unknown field")
    for required in ("nodes", "ranges"):
        if required not in data:
            raise MeasurementsError(required, "missing required field")

    raw_nodes = _list(data["nodes"], "nodes")
    if not raw_nodes:
        raise MeasurementsError("nodes", "expected at least one node")
    node_list = [_node_id(v, f"nodes[{k}]") for k, v in enumerate(raw_nodes)]
    seen_ids: set[int] = set()
    for k, node in enumerate(node_list):
        if node in seen_ids:
            raise MeasurementsError(f"nodes[{k}]", f"node {node} is listed twice")
        seen_ids.add(node)
    ids = np.array(sorted(node_list), dtype=np.int64)
    index = {int(v): k for k, v in enumerate(ids)}

    pairs: dict[tuple[int, int], list[float]] = {}
    for k, row in enumerate(_list(data["ranges"], "ranges")):
        f = f"ranges[{k}]"
        items = _list(row, f, 3)
        a = _node_id(items[0], f + "[0]")
        b = _node_id(items[1], f + "[1]")
        for pos, node in ((0, a), (1, b)):
            if node not in index:
                raise MeasurementsError(f"{f}[{pos}]", f"node {node} is not in nodes")
        if a == b:
            raise MeasurementsError(f + "[1]", f"range from node {a} to itself")
        d = _number(items[2], f + "[2]", "a distance in metres")
        if d <= 0.0:
            raise MeasurementsError(f + "[2]", f"expected a positive distance, got {d}")
        ia, ib = index[a], index[b]
        pairs.setdefault((min(ia, ib), max(ia, ib)), []).append(d)
    if pairs:
        keys = sorted(pairs)
        edges = np.array(keys, dtype=np.int64)
        dist = np.array([sum(pairs[p]) / len(pairs[p]) for p in keys], dtype=np.float64)
    else:
        edges = np.zeros((0, 2), dtype=np.int64)
        dist = np.zeros(0, dtype=np.float64)

    vision: list[FloatArray] = [np.zeros((0, 2), dtype=np.float64) for _ in range(len(ids))]
    reported: set[int] = set()
    for k, entry in enumerate(_list(data.get("vision", []), "vision")):
        f = f"vision[{k}]"
        if not isinstance(entry, dict):
            raise MeasurementsError(f, f"expected an object, got {type(entry).__name__}")
        for req in ("node", "seen"):
            if req not in entry:
                raise MeasurementsError(f"{f}.{req}", "missing required field")
        extra = set(entry) - {"node", "seen"}
        if extra:
            raise MeasurementsError(f"{f}.{sorted(extra)[0]}", "unknown field")
        node = _node_id(entry["node"], f + ".node")
        if node not in index:
            raise MeasurementsError(f + ".node", f"node {node} is not in nodes")
        if node in reported:
            raise MeasurementsError(f + ".node", f"node {node} has two vision entries")
        reported.add(node)
        seen = _list(entry["seen"], f + ".seen")
        arr = np.zeros((len(seen), 2), dtype=np.float64)
        for s, obs in enumerate(seen):
            fs = f"{f}.seen[{s}]"
            items = _list(obs, fs, 2)
            rng_m = _number(items[0], fs + "[0]", "a range in metres")
            if rng_m <= 0.0:
                raise MeasurementsError(fs + "[0]", f"expected a positive range, got {rng_m}")
            arr[s] = (rng_m, _number(items[1], fs + "[1]", "a bearing in radians"))
        vision[index[node]] = arr

    compass = np.full(len(ids), np.nan)
    raw_compass = data.get("compass", {})
    if not isinstance(raw_compass, dict):
        raise MeasurementsError("compass", f"expected an object, got {type(raw_compass).__name__}")
    for key, value in raw_compass.items():
        f = f'compass."{key}"'
        compass[_key_id(key, f, index)] = _number(value, f, "a heading in radians")

    anchors = np.full((len(ids), 2), np.nan)
    raw_anchors = data.get("anchors", {})
    if not isinstance(raw_anchors, dict):
        raise MeasurementsError("anchors", f"expected an object, got {type(raw_anchors).__name__}")
    for key, value in raw_anchors.items():
        f = f'anchors."{key}"'
        k = _key_id(key, f, index)
        xy = _list(value, f, 2)
        anchors[k] = (_number(xy[0], f + "[0]"), _number(xy[1], f + "[1]"))

    return Measurements(
        ids=ids,
        edges=edges,
        dist=dist,
        vision=tuple(vision),
        compass=compass,
        anchors=anchors,
    )


def merge_documents(docs: list[tuple[str, Any]]) -> tuple[dict[str, Any], list[str]]:
    """One MEAS.json object from several (name, object) pairs, and a line per source saying
    what it gave: the gateway's received vision (GET /api/v1/nodemap/measurements) and the
    ranges a user measured with a tape (XBee S2 radios cannot range), say. Nodes are the
    union; ranges are all kept (a pair given twice is averaged by parse_measurements);
    vision, compass and anchors of one node may come from one source only
    (MeasurementsError naming both otherwise)."""
    nodes: list[int] = []
    ranges: list[Any] = []
    vision: list[Any] = []
    compass: dict[str, Any] = {}
    anchors: dict[str, Any] = {}
    owner: dict[tuple[str, str], str] = {}
    lines: list[str] = []
    for name, data in docs:
        if not isinstance(data, dict):
            raise MeasurementsError(name, f"expected an object, got {type(data).__name__}")
        for v in _list(data.get("nodes", []), f"{name}: nodes"):
            if v not in nodes:
                nodes.append(v)
        rs = _list(data.get("ranges", []), f"{name}: ranges")
        ranges += rs
        vs = _list(data.get("vision", []), f"{name}: vision")
        for k, item in enumerate(vs):
            node = item.get("node") if isinstance(item, dict) else None
            _claim(owner, ("vision", str(node)), name, f"{name}: vision[{k}]")
        vision += vs
        for kind, into in (("compass", compass), ("anchors", anchors)):
            part = data.get(kind, {})
            if not isinstance(part, dict):
                raise MeasurementsError(f"{name}: {kind}", "expected an object")
            for key, value in part.items():
                _claim(owner, (kind, str(key)), name, f"{name}: {kind}.{key}")
                into[key] = value
        lines.append(
            f"{name}: {len(rs)} ranges, vision of {len(vs)} nodes"
            + (f", {len(data.get('compass', {}))} compass headings" if data.get("compass") else "")
            + (f", {len(data.get('anchors', {}))} anchors" if data.get("anchors") else "")
        )
    merged: dict[str, Any] = {"nodes": nodes, "ranges": ranges, "vision": vision}
    if compass:
        merged["compass"] = compass
    if anchors:
        merged["anchors"] = anchors
    return merged, lines


def _claim(owner: dict[tuple[str, str], str], key: tuple[str, str], name: str, field: str) -> None:
    first = owner.setdefault(key, name)
    if first != name:
        raise MeasurementsError(field, f"{key[0]} of node {key[1]} is also in {first}")


def read_document(path: str | Path) -> Any:
    """The decoded JSON of a MEAS.json file, unchecked; syntax errors with line and column."""
    text = Path(path).read_text(encoding="utf-8")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise MeasurementsError(
            "$", f"not valid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from None


def load_measurements(path: str | Path) -> Measurements:
    """Read and check a MEAS.json file; JSON syntax errors are reported with line and column."""
    return parse_measurements(read_document(path))
