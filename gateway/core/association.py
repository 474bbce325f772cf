"""Which block of each view is the robot: geometric consistency across a group's views.

The PIXY reports up to three blocks of a signature per key frame, largest first, and the
fusion uses the first. Where something else has the helmet's colour (a floor reflection, a
static object of that colour, a second robot of the same signature), the largest block of
one view may be the helmet while another view's is the other thing; fusing them intersects
rays to two different points. `select_blocks` picks one block per view (or leaves a view
out) so that the chosen blocks are the images of one 3D point:

- every combination of one block or none per view, with at least two views, is triangulated
  linearly (DLT on the undistorted normalised coordinates) and reprojected;
- a combination is consistent when each of its views reprojects within `max_reproj_px`;
- `BlockSelector` remembers, per signature, the consistent points of past groups; a point
  found again and again at one place (within `STATIC_RADIUS_M`, at `STATIC_SHARE` of the
  key-frame indices of a span of at least `STATIC_SPAN`) is a static object of the robot's
  colour (a moving robot passes any one place for a key frame or two);
- among consistent ones: a point that is not static first, then the most views, then, when
  the robot has a track, the point nearest the track's last position, else the largest total
  block area (the PIXY's own preference); ties keep the lower reprojection error, then the
  earlier combination. A robot standing still becomes "static" too; with every candidate
  static the order is the one without that rule;
- when the chosen point is static and the robot's track is more than `ELSEWHERE_M` from it,
  the group gives no pose (every view emptied): a view that sees only the static object (the
  helmet out of its field or lost) would otherwise place the robot on it. Groups of one block
  per view are triangulated for this too, and come back unchanged (the same object) unless
  they are such a group.

Rooms without such blobs and with moving robots fuse exactly as before. When no combination
is consistent the group comes back unchanged. This is not a tracker: it does not tell two robots of one colour
apart (they share one track), and a static object seen consistently by every view can win
before it is known static (the first `STATIC_SPAN` key frames). The fusion uses it for
``robust`` only; the paper's methods take the largest block, as the paper does. Pure
computation: no I/O, deterministic.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from gateway.core.events import View, ViewGroup
from gateway.geometry.camera import CameraModel
from gateway.geometry.triangulation import camera_array, linear_point
from protocol.messages import Block

__all__ = ["BlockSelector", "select_blocks"]

MAX_REPROJ_PX = 8.0  # centroid noise, motion within a group, blobs cut by light or cover
STATIC_RADIUS_M = 0.05
STATIC_SPAN = 20  # key frames (10 s at the paper's 500 ms)
STATIC_SHARE = 0.25  # of the key frames of that span
FORGET_AFTER = 120  # key frames without a sighting
MAX_POINTS = 16  # remembered points per signature
ELSEWHERE_M = 0.5  # a static point this far from the robot's track is not the robot


@dataclass(slots=True)
class _Point:
    xyz: np.ndarray
    first: int
    last: int
    hits: int

    def static(self) -> bool:
        span = self.last - self.first + 1
        return span >= STATIC_SPAN and self.hits >= STATIC_SHARE * span


class BlockSelector:
    """`select_blocks` with the memory of static points (module note); one per fusion."""

    __slots__ = ("enabled", "max_reproj_px", "points")

    def __init__(self, enabled: bool = True, max_reproj_px: float = MAX_REPROJ_PX) -> None:
        self.enabled = enabled  # off: every group comes back as it is (the paper's methods)
        self.max_reproj_px = max_reproj_px
        self.points: dict[int, list[_Point]] = {}

    def select(
        self, g: ViewGroup, cameras: Mapping[int, CameraModel], track: object | None = None
    ) -> ViewGroup:
        if not self.enabled:
            return g
        return select_blocks(g, cameras, track, self.max_reproj_px, self)

    def _is_static(self, signature: int, xyz: np.ndarray) -> bool:
        return any(
            p.static() and float(np.linalg.norm(p.xyz - xyz)) <= STATIC_RADIUS_M
            for p in self.points.get(signature, ())
        )

    def _remember(self, signature: int, index: int, found: list[np.ndarray]) -> None:
        pts = self.points.setdefault(signature, [])
        touched: set[int] = set()
        for xyz in found:
            near = [
                k
                for k, p in enumerate(pts)
                if float(np.linalg.norm(p.xyz - xyz)) <= STATIC_RADIUS_M
            ]
            if near:
                k = near[0]
                if k in touched:
                    continue
                p = pts[k]
                p.xyz = p.xyz + (xyz - p.xyz) / (p.hits + 1)
                p.first, p.last = min(p.first, index), max(p.last, index)
                p.hits += 1
                touched.add(k)
            else:
                pts.append(_Point(xyz.copy(), index, index, 1))
                touched.add(len(pts) - 1)
        keep = [p for p in pts if index - p.last <= FORGET_AFTER]
        keep.sort(key=lambda p: (-p.hits, p.first))
        self.points[signature] = keep[:MAX_POINTS]


def _triangulate(
    cams: Sequence[CameraModel], pixels: Sequence[tuple[float, float]]
) -> tuple[np.ndarray, float] | None:
    """(point (3,), max reprojection error px) of a linear DLT over the views, or None
    (geometry.triangulation.linear_point: compiled, one call per combination)."""
    return linear_point(camera_array(tuple(cams)), pixels)


def select_blocks(
    g: ViewGroup,
    cameras: Mapping[int, CameraModel],
    track: object | None = None,
    max_reproj_px: float = MAX_REPROJ_PX,
    memory: BlockSelector | None = None,
) -> ViewGroup:
    """`g` with each view's chosen block first and left-out views emptied (module note).

    `track`: the robot's track in the fusion (its `window` of time-sorted measurements
    (t, index, position, covariance)), or a position (3,), or None."""
    last_position = _last_position(track)
    views = [v for v in g.views if v.blocks and v.node_id in cameras]
    if len(views) < 2:
        return g
    if not any(len(v.blocks) > 1 for v in views):
        if memory is None:
            return g
        res = _triangulate(
            [cameras[v.node_id] for v in views],
            [(float(v.blocks[0].x), float(v.blocks[0].y)) for v in views],
        )
        if res is None or res[1] > max_reproj_px:
            return g
        static = memory._is_static(g.signature, res[0])
        memory._remember(g.signature, g.index, [res[0]])
        if static and _elsewhere(last_position, res[0]):
            return _with_views(g, tuple(_with_blocks(v, ()) for v in g.views))
        return g
    options: list[list[int | None]] = [[*range(len(v.blocks)), None] for v in views]
    candidates: list[tuple[np.ndarray, float, int, float, tuple[int | None, ...]]] = []
    for combo in itertools.product(*options):
        used = [(v, k) for v, k in zip(views, combo, strict=True) if k is not None]
        if len(used) < 2:
            continue
        res = _triangulate(
            [cameras[v.node_id] for v, _ in used],
            [(float(v.blocks[k].x), float(v.blocks[k].y)) for v, k in used],
        )
        if res is None or res[1] > max_reproj_px:
            continue
        X, err = res
        if last_position is not None:
            pref = float(np.linalg.norm(X - np.asarray(last_position, dtype=np.float64)))
        else:
            pref = -float(sum(v.blocks[k].width * v.blocks[k].height for v, k in used))
        candidates.append((X, err, len(used), pref, combo))
    if not candidates:
        return g
    best: tuple[tuple[float, ...], tuple[int | None, ...]] | None = None
    for X, err, n, pref, combo in candidates:
        static = memory is not None and memory._is_static(g.signature, X)
        key = (float(static), -float(n), pref, err)
        if best is None or key < best[0]:
            best = (key, combo)
    assert best is not None
    if memory is not None:
        memory._remember(g.signature, g.index, [c[0] for c in candidates])
        if best[0][0] and _elsewhere(last_position, candidates_point(candidates, best[1])):
            return _with_views(g, tuple(_with_blocks(v, ()) for v in g.views))
    chosen = {v.node_id: k for v, k in zip(views, best[1], strict=True)}
    out: list[View] = []
    for v in g.views:
        if v.node_id not in chosen:
            out.append(v)
            continue
        k = chosen[v.node_id]
        blocks = () if k is None else (v.blocks[k], *v.blocks[:k], *v.blocks[k + 1 :])
        out.append(_with_blocks(v, blocks))
    return _with_views(g, tuple(out))


def candidates_point(
    candidates: list[tuple[np.ndarray, float, int, float, tuple[int | None, ...]]],
    combo: tuple[int | None, ...],
) -> np.ndarray:
    return next(c[0] for c in candidates if c[4] == combo)


def _elsewhere(last_position: Sequence[float] | None, xyz: np.ndarray) -> bool:
    """The robot's track is away from a static point: the point is not the robot."""
    if last_position is None:
        return False
    d = float(np.linalg.norm(np.asarray(last_position, dtype=np.float64) - xyz))
    return d > ELSEWHERE_M


def _last_position(track: object | None) -> Sequence[float] | None:
    if track is None:
        return None
    window = getattr(track, "window", None)
    if window is None:
        return track if isinstance(track, Sequence) else None
    return window[-1][2] if window else None


def _with_blocks(v: View, blocks: tuple[Block, ...]) -> View:
    return dataclasses.replace(v, blocks=blocks)


def _with_views(g: ViewGroup, views: tuple[View, ...]) -> ViewGroup:
    return dataclasses.replace(g, views=views)
