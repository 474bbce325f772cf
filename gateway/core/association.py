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

- blocks that are the image of a known static point (within `max_reproj_px`) away from the
  robot are dropped before the search: with the helmet in another view they would give a
  two-view ghost (two rays nearly always meet);
- a ground robot's helmet keeps its height: a point more than `HEIGHT_GATE_M` above or below
  the median height of the robot's recent measurements is not the robot (ranked last, and the
  group gives no pose if it is all there is). With no measurement in the last `DELETE_AFTER`
  key frames there is no gate.

Rooms without such blobs and with moving robots fuse exactly as before. When no combination
is consistent the group comes back unchanged. A static object seen consistently by every
view can win before it is known static (the first `STATIC_SPAN` key frames).

Identities (`BlockSelector.split`): several robots may wear one colour. Each signature has
identities, each a robot: a constant-velocity Kalman filter over the floor (position and
velocity, white acceleration noise `ACCEL_SIGMA_MPS2`, so the uncertainty of its prediction
grows with the time since its last point), the helmet's height (the median of its recent
points' z), and a slot. The robot id of slot k is ``signature + (k << 16)`` (`robot_id`): the
colour's first robot keeps the signature as its id, as with one robot per colour, and
``robot & 0xFFFF`` is always the signature. An identity keeps its slot while it lives; the
gateway cannot know which physical robot of a colour an identity is, only that its poses are
one robot's.

- While a colour has at most its first identity and the group shows at most one point of
  three or more views, the group is `select`ed as above and given to slot 0: rooms with one
  robot per colour are unchanged.
- Otherwise the group's consistent points (no static ones) are assigned to the identities by
  global nearest neighbour on the predictions (`_assign`): points and identities are chosen
  together, no two points sharing a block, each within its identity's gates (squared
  Mahalanobis distance over the floor at most `GATE_CHI2`, no farther than `MAX_SPEED_MPS`
  allows, and the height gate); the most identities served, then the most views, then the
  least total cost (the points' negative log-likelihood under the predictions, so an identity
  unseen for long, whose gate is wide, does not take a point that another predicts well).
- Coasting: where two confirmed identities cannot be told apart by their points (swapping
  the two points costs less than `AMBIGUOUS_CHI2` more than the assignment, or one point lies
  in both gates and the other identity has none: the robots are one blob), both keep their
  predictions instead of taking the points into their filters, for at most `MAX_COAST` key
  frames; their poses are still given (the points are where the robots are). A merged point
  between two robots would otherwise pull both tracks together and bend their velocities,
  and the nearest position decides who leaves in which direction; with the predictions kept,
  the motion before the meeting does (tests: a crossing at 30 degrees that position alone
  swaps).
- Birth: a point left over (sharing no block with the assigned ones) of `BIRTH_VIEWS` or more
  views at the colour's height starts a tentative identity. Two views alone never start one:
  the ray of one robot in one view and of the other in another view meet at a ghost.
- Confirmation: after `CONFIRM_HITS` points of three or more views and once it has moved
  `CONFIRM_MOVED_M` from where it started (a static object of the colour never does), it
  takes the lowest free slot and gives poses. Tentative identities give none.
- Deletion: an identity without a point for `DELETE_AFTER` key frames ends (a tentative one
  also at `STATIC_SPAN` key frames after birth); its slot is free again.

What it cannot do: tell apart two robots of one colour whose motion is symmetric where they
meet. Two robots that arrive at one point at one instant from opposite directions and leave
it at right angles to their arrival, in opposite directions (the emulated crosses half a lap
apart do this at the centre on every return), leave two points that are equally far from,
and equally likely under, both predictions, whatever the motion model: which identity takes
which is then a coin toss, and the two may swap robots there. Nothing in the blocks (one
colour, one size at one place) breaks the tie.

The fusion uses it for ``robust`` only; the paper's methods take the largest block, as the
paper does. Pure computation: no I/O, deterministic.
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
import math
import operator
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from gateway.core.events import View, ViewGroup
from gateway.geometry.camera import CameraModel
from gateway.geometry.triangulation import camera_array, consistent_combinations, linear_point
from protocol.messages import Block

__all__ = ["BlockSelector", "robot_id", "select_blocks"]

MAX_REPROJ_PX = 8.0  # centroid noise, motion within a group, blobs cut by light or cover
STATIC_RADIUS_M = 0.05
STATIC_SPAN = 20  # key frames (10 s at the paper's 500 ms)
STATIC_SHARE = 0.25  # of the key frames of that span
FORGET_AFTER = 120  # key frames without a sighting
MAX_POINTS = 16  # remembered points per signature
ELSEWHERE_M = 0.5  # a static point this far from the robot's track is not the robot
# robots of one colour (module note, "Identities")
SLOT_SHIFT = 16  # robot id = signature + (slot << 16): a PIXY signature fits in 16 bits
MAX_SLOTS = 8  # identities per signature
BIRTH_VIEWS = 3  # two rays always nearly meet; three views that agree are a real point
CONFIRM_HITS = 3  # key frames with the identity's point before it gives poses
CONFIRM_MOVED_M = 2 * STATIC_RADIUS_M  # ... and it has moved that far from where it was born
DELETE_AFTER = 10  # key frames without its point (5 s at the paper's 500 ms): gone
GATE_M = 0.15  # position noise and a group's own motion
POINT_SIGMA_M = 0.05  # a point's noise over the floor in the hard rooms (occlusion, 2 views)
BIRTH_SPEED_SIGMA_MPS = 0.5  # a new identity's speed is unknown: about a robot's
ACCEL_SIGMA_MPS2 = 0.5  # white acceleration, m/s^2: the fusion tracker's
GATE_CHI2 = 13.8  # squared Mahalanobis distance over the floor: chi^2, 2 dof, 0.999
AMBIGUOUS_CHI2 = 4.0  # a swap of two identities costing less than this is not told apart
HEIGHT_POINTS = 9  # an identity's height: the median of its last points' z
MAX_COAST = 4  # key frames (2 s): robots of 0.25 m/s leaving a meeting at right angles are then a blob and 3 sigma apart
HEIGHT_GATE_M = 0.15  # a ground robot's helmet keeps its height: the same noise, no motion
ASSIGN_CANDIDATES = 12  # nearest points per identity searched by the assignment
MAX_SPEED_MPS = 3.0  # the tracker's bound (gateway.geometry.tracking)


# an identity's prediction: (x, y, z) m, variance per floor axis m^2, reach m (`_Identity.gate`)
Gate = tuple[tuple[float, float, float], float, float]
# a consistent point: (xyz (3,) m, largest reprojection error px, views used, each view's block)
Candidate = tuple[np.ndarray, float, int, tuple[int | None, ...]]


@dataclass(slots=True)
class _Point:
    at: tuple[float, float, float]  # the mean of its sightings, m
    first: int
    last: int
    hits: int

    def static(self) -> bool:
        span = self.last - self.first + 1
        return span >= STATIC_SPAN and self.hits >= STATIC_SHARE * span


@dataclass(slots=True)
class _Identity:
    """One robot of a colour: a constant-velocity Kalman filter over the floor and the
    helmet's height (the median of its recent points' z). The filter's state is position and
    velocity along x and y; with an isotropic start, process and point noise the two axes
    share one 2 x 2 covariance of (position, velocity), kept as floats (pp m^2, pv m^2/s,
    vv m^2/s^2): the same filter as the 4 x 4 one, at a fraction of its cost."""

    slot: int
    xyz: np.ndarray  # last point (3,), m
    t: float  # the filter's time, s
    index: int  # key frame of the last point
    born_xyz: np.ndarray
    hits: int = 1
    confirmed: bool = False
    born: int = -1
    coasted: int = 0  # key frames in a row its point was ambiguous (module note)
    heights: list[float] = dataclasses.field(default_factory=list)  # recent points' z, m
    state: tuple[float, float, float, float] = (math.nan, 0.0, 0.0, 0.0)  # x, y, vx, vy
    cov: tuple[float, float, float] = (POINT_SIGMA_M**2, 0.0, BIRTH_SPEED_SIGMA_MPS**2)

    def __post_init__(self) -> None:
        if self.born < 0:
            self.born = self.index
        if not self.heights:
            self.heights = [float(self.xyz[2])]
        if math.isnan(self.state[0]):
            self.state = (float(self.xyz[0]), float(self.xyz[1]), 0.0, 0.0)

    @property
    def height(self) -> float:
        """The helmet's height, m: the median of its last HEIGHT_POINTS points' z (one ghost
        at another height does not move it)."""
        return _median(self.heights) if len(self.heights) > 1 else self.heights[0]

    def predicted(
        self, t: float
    ) -> tuple[tuple[float, float, float, float], tuple[float, float, float]]:
        """(state, covariance) at t: constant velocity, white acceleration noise of
        ACCEL_SIGMA_MPS2 (the covariance grows with the time since the last point; at most
        1 s is extrapolated in position, the covariance keeps growing)."""
        dt = t - self.t
        step = min(max(dt, -1.0), 1.0)
        x, y, vx, vy = self.state
        pp, pv, vv = self.cov
        a, q = abs(dt), ACCEL_SIGMA_MPS2**2
        pp2 = pp + 2.0 * step * pv + step * step * vv + q * a**4 / 4.0
        pv2 = pv + step * vv + q * a**3 / 2.0
        vv2 = vv + q * a * a
        return (x + step * vx, y + step * vy, vx, vy), (pp2, pv2, vv2)

    def gate(self, t: float) -> Gate:
        """(predicted point (x, y, z) m, innovation variance per floor axis m^2, largest
        distance in m that MAX_SPEED_MPS allows since the last point)."""
        (x, y, _, _), (pp, _, _) = self.predicted(t)
        return (x, y, self.height), pp + POINT_SIGMA_M**2, GATE_M + MAX_SPEED_MPS * abs(t - self.t)

    def coast(self, t: float) -> None:
        """No point this key frame that the filter may trust: predicted only."""
        if t > self.t:
            self.state, self.cov = self.predicted(t)
            self.t = t

    def update(self, xyz: np.ndarray, t: float, index: int, views: int = BIRTH_VIEWS) -> None:
        """Seen at xyz from `views` views (a Kalman update of the floor position); only
        points of BIRTH_VIEWS or more count towards confirmation (two rays nearly always
        meet somewhere: a ghost of two robots)."""
        if t > self.t:
            (x, y, vx, vy), (pp, pv, vv) = self.predicted(t)
        else:  # a late or repeated instant: the position, not the motion
            (x, y, vx, vy), (pp, pv, vv) = self.state, self.cov
        S = pp + POINT_SIGMA_M**2
        kp, kv = pp / S, pv / S
        at = xyz.tolist()
        ex, ey = at[0] - x, at[1] - y
        self.state = (x + kp * ex, y + kp * ey, vx + kv * ex, vy + kv * ey)
        self.cov = (pp - kp * pp, pv - kp * pv, vv - kv * pv)
        self.xyz, self.t, self.index = xyz.copy(), max(self.t, t), max(self.index, index)
        self.coasted = 0
        heights = self.heights  # the last HEIGHT_POINTS points' z (this identity's own list)
        heights.append(at[2])
        if len(heights) > HEIGHT_POINTS:
            del heights[0]
        self.hits += views >= BIRTH_VIEWS
        if not self.confirmed and self.hits >= CONFIRM_HITS:
            self.confirmed = math.dist(at, self.born_xyz.tolist()) > CONFIRM_MOVED_M


def robot_id(signature: int, slot: int) -> int:
    """The `robot` of a pose: the signature for a colour's first robot (slot 0), and
    signature + (slot << 16) for the further robots of that colour (module note)."""
    return signature + (slot << SLOT_SHIFT)


class BlockSelector:
    """`select_blocks` with the memory of static points (module note); one per fusion."""

    __slots__ = (
        "enabled",
        "identities",
        "max_reproj_px",
        "points",
        "static_at",
        "tentative",
        "unseen_since",
    )

    def __init__(self, enabled: bool = True, max_reproj_px: float = MAX_REPROJ_PX) -> None:
        self.enabled = enabled  # off: every group comes back as it is (the paper's methods)
        self.max_reproj_px = max_reproj_px
        self.points: dict[int, list[_Point]] = {}
        self.static_at: dict[int, list[tuple[float, float, float]]] = {}  # the static ones' at
        # per signature, at most the least `last` of its points (`_remember`: lasts only
        # grow, points only leave, new ones come in at their index), so that no point needs
        # forgetting while this is within FORGET_AFTER of the key frame
        self.unseen_since: dict[int, int] = {}
        self.identities: dict[int, dict[int, _Identity]] = {}  # signature -> slot -> identity
        self.tentative: dict[int, list[_Identity]] = {}  # signature -> not yet confirmed

    def select(
        self,
        g: ViewGroup,
        cameras: Mapping[int, CameraModel],
        track: object | None = None,
        known: Sequence[Candidate] | None = None,
    ) -> ViewGroup:
        """`select_blocks` of `g` without the blocks of known static points away from the
        track. `known`: `_candidates` of g's views already computed (`select_blocks`), used
        only when no block is dropped (the views are then the same)."""
        if not self.enabled:
            return g
        last = _last_position(track)
        dropped = self._drop_static_blocks(g, cameras, [] if last is None else [last])
        if dropped is not g:
            known = None
        return select_blocks(dropped, cameras, track, self.max_reproj_px, self, known)

    def _drop_static_blocks(
        self, g: ViewGroup, cameras: Mapping[int, CameraModel], robots: Sequence[Sequence[float]]
    ) -> ViewGroup:
        """`g` without the blocks that are the image of a known static point of its colour
        (within `max_reproj_px` of its projection) that is away from every robot of that
        colour (more than ELSEWHERE_M from each position in `robots`): a view that sees the
        object is no evidence of the robot, and with a helmet in another view it would make
        a two-view ghost. With no robot position known nothing is dropped."""
        if not robots or not self.static_at.get(g.signature):
            return g  # static_at: the static points' positions (`_remember` keeps it)
        static = [
            p.at
            for p in self.points.get(g.signature, ())
            if p.static() and all(_elsewhere(r, p.at) for r in robots)
        ]
        if not static:
            return g
        xyz = np.array(static)
        views: list[View] = []
        changed = False
        for v in g.views:
            cam = cameras.get(v.node_id)
            if cam is None or not v.blocks:
                views.append(v)
                continue
            front = cam.depth(xyz) > 0.0
            uv = cam.project(xyz[front]) if np.any(front) else np.zeros((0, 2))
            keep = tuple(
                b
                for b in v.blocks
                if not np.any(np.hypot(uv[:, 0] - b.x, uv[:, 1] - b.y) <= self.max_reproj_px)
            )
            changed |= len(keep) != len(v.blocks)
            views.append(_with_blocks(v, keep) if len(keep) != len(v.blocks) else v)
        return _with_views(g, tuple(views)) if changed else g

    def split(
        self,
        g: ViewGroup,
        cameras: Mapping[int, CameraModel],
        tracks: Mapping[int, object] | None = None,
    ) -> list[tuple[int, ViewGroup]]:
        """(robot id, the group with that robot's block of each view first and the views
        without it emptied), one per confirmed robot of the colour the group shows (module
        note, "Identities"). With no identity of the colour but the first, and at most one
        point of it in the group, this is `select` with robot id = signature."""
        tracks = tracks or {}
        sig = g.signature
        if not self.enabled:
            return [(sig, g)]
        ids = self.identities.setdefault(sig, {})
        tentative = self.tentative.setdefault(sig, [])
        for slot in [s for s, i in ids.items() if g.index - i.index > DELETE_AFTER]:
            del ids[slot]
        tentative[:] = [
            i
            for i in tentative
            if g.index - i.index <= DELETE_AFTER and g.index - i.born < STATIC_SPAN
        ]
        if self.static_at.get(sig):  # else no block is dropped (`_drop_static_blocks`)
            robots: list[Sequence[float]] = [tuple(i.xyz.tolist()) for i in ids.values()]
            last = _last_position(tracks.get(sig))
            if not robots and last is not None:
                robots = [last]
            g = self._drop_static_blocks(g, cameras, robots)
        views = [v for v in g.views if v.blocks and v.node_id in cameras]
        if len(views) < 2:
            return [(sig, g)]
        simple = not tentative and not any(ids)  # no identity but slot 0's
        full = _full_point(views, cameras, self.max_reproj_px) if simple else None
        if full is not None and not self._is_static(sig, full[0]):
            # one block per view, all of them consistent and not static: every other
            # combination shares a block with this one, so it is the only point
            found: list[Candidate] = [full]
            cands = points = found
        else:
            found = _candidates(views, cameras, self.max_reproj_px)
            cands = [c for c in found if not self._is_static(sig, c[0])]
            points = _disjoint(cands)
        if simple and (len(points) <= 1 or sum(p[2] >= BIRTH_VIEWS for p in points) <= 1):
            track = tracks.get(sig)
            if full is not None and not self.static_at.get(sig):
                # `select` of it: no static block to drop, the only point is this one
                picked = _one_point(g, full[0], self, track, _last_position(track))
            else:
                picked = self.select(g, cameras, track, found)
            if len(points) == 1:
                self._see(sig, points[0][0], g)
            elif points:
                seen = [v for v in picked.views if v.blocks and v.node_id in cameras]
                res = (
                    _triangulate(
                        [cameras[v.node_id] for v in seen],
                        [(float(v.blocks[0].x), float(v.blocks[0].y)) for v in seen],
                    )
                    if len(seen) >= 2
                    else None
                )
                if res is not None:
                    self._see(sig, res[0], g)
            return [(sig, picked)]
        self._remember(sig, g.index, [c[0] for c in cands])
        known = [*sorted(ids.values(), key=lambda i: i.slot), *tentative]
        gates = [i.gate(g.t) for i in known]
        chosen = _assign(cands, gates)
        used = {
            (j, k) for c in chosen if c is not None for j, k in enumerate(c[3]) if k is not None
        }
        rest = _disjoint(
            [c for c in cands if not used & {(j, k) for j, k in enumerate(c[3]) if k is not None}]
        )
        heights = [i.height for i in ids.values()]
        for X, _err, n, _combo in rest:  # seen by no identity: perhaps one more robot
            same_height = not heights or abs(X[2] - _median(heights)) <= HEIGHT_GATE_M
            if n >= BIRTH_VIEWS and same_height and len(ids) + len(tentative) < MAX_SLOTS:
                tentative.append(_Identity(-1, X.copy(), g.t, g.index, X.copy()))
        unsure = _ambiguous(known, chosen, gates)
        out: list[tuple[int, ViewGroup]] = []
        for k, (ident, c) in enumerate(zip(known, chosen, strict=True)):
            if c is None:
                continue
            X, _err, n, combo = c
            if k in unsure and ident.coasted < MAX_COAST:
                ident.coast(g.t)
                ident.coasted += 1
                ident.index = max(ident.index, g.index)
            else:
                ident.update(X, g.t, g.index, n)
            if ident.slot < 0 and ident.confirmed:
                ident.slot = min(s for s in range(MAX_SLOTS) if s not in ids)
                ids[ident.slot] = ident
                tentative.remove(ident)
            if ident.slot >= 0:
                out.append((robot_id(sig, ident.slot), _chosen(g, views, combo)))
        out.sort(key=lambda r: r[0])
        return out

    def _see(self, sig: int, xyz: np.ndarray, g: ViewGroup) -> None:
        """The colour's first robot (slot 0) seen at xyz, outside the identities' matching."""
        ids = self.identities.setdefault(sig, {})
        ident = ids.get(0)
        if ident is None:
            ids[0] = _Identity(0, xyz.copy(), g.t, g.index, xyz.copy(), 1, True)
        else:
            ident.update(xyz, g.t, g.index)

    def _is_static(self, signature: int, xyz: np.ndarray) -> bool:
        static = self.static_at.get(signature)
        if not static:
            return False
        q = (float(xyz[0]), float(xyz[1]), float(xyz[2]))
        return any(math.dist(a, q) <= STATIC_RADIUS_M for a in static)

    def _remember(self, signature: int, index: int, found: list[np.ndarray]) -> None:
        """Count the points found in a group at key frame `index` towards the remembered
        points of the signature (module note). The list is kept sorted by `_point_order`;
        new points (one sighting, first seen now) that sort after every remembered one are
        only appended, so it is re-sorted only when a remembered point was seen again or a
        group comes out of order. With one point found and seen again, only that point's
        place can change (its key fell, every other stays in order): it moves left to where
        a stable sort puts it, and the static ones are listed again only when it is or was
        static (the others' are unchanged)."""
        pts = self.points.setdefault(signature, [])
        n0 = len(pts)
        touched: set[int] = set()
        again = False  # a point seen again: its place in the order may change
        for xyz in found:
            q = (float(xyz[0]), float(xyz[1]), float(xyz[2]))
            k = _first_within(pts, q, STATIC_RADIUS_M)  # the first remembered point that near
            if k >= 0:
                if k in touched:
                    continue
                p = pts[k]
                was_static = p.static()
                h = p.hits + 1  # the running mean, as numpy's x + (q - x) / h per axis
                x, y, z = p.at
                p.at = (x + (q[0] - x) / h, y + (q[1] - y) / h, z + (q[2] - z) / h)
                p.first, p.last = min(p.first, index), max(p.last, index)
                p.hits = h
                touched.add(k)
                again = True
            else:
                pts.append(_Point(q, index, index, 1))
                touched.add(len(pts) - 1)
        unsorted = again or (0 < n0 < len(pts) and _point_order(pts[n0 - 1]) > (-1, index))
        oldest = index - FORGET_AFTER
        since = self.unseen_since.get(signature, index)
        if n0 < len(pts):  # new points: their last is index
            self.unseen_since[signature] = since = min(since, index)
        if pts and since < oldest:  # a point may be due: its true least last
            self.unseen_since[signature] = since = min(map(_LAST, pts))
        if pts and since < oldest:
            keep = [p for p in pts if p.last >= oldest]
            if unsorted:
                keep.sort(key=_point_order)
            self.points[signature] = pts = keep[:MAX_POINTS]
        elif again and len(found) == 1:
            # p (at k) was the only change and its key only fell; pts[:k] is sorted, and a
            # stable sort keeps before p those of them whose key is not above p's new one
            at = bisect.bisect_right(pts, _point_order(p), 0, k, key=_point_order)
            if at < k:
                pts.insert(at, pts.pop(k))
            if not (was_static or p.static()):
                return  # the static ones (not p) are the same, in the same order
        else:
            if unsorted:
                pts.sort(key=_point_order)
            del pts[MAX_POINTS:]
            if not unsorted:
                return  # new points appended or left out, none static (seen once)
        self.static_at[signature] = [p.at for p in pts if p.static()]


def _first_within(pts: list[_Point], q: tuple[float, float, float], radius: float) -> int:
    """The index of the first point whose `at` is within `radius` m of q (math.dist), or -1.
    A point farther than radius (1 + 1e-9) along one axis is skipped unmeasured: math.dist is
    at least the largest coordinate difference to within an ulp, so it is then above radius."""
    qx, qy, qz = q
    reach = radius * (1.0 + 1e-9)
    for k, p in enumerate(pts):
        x, y, z = a = p.at
        near = abs(x - qx) <= reach and abs(y - qy) <= reach and abs(z - qz) <= reach
        if near and math.dist(a, q) <= radius:
            return k
    return -1


_LAST = operator.attrgetter("last")


def _point_order(p: _Point) -> tuple[int, int]:
    """Remembered points: the most sightings first, then the earliest."""
    return -p.hits, p.first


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
    known: Sequence[Candidate] | None = None,
) -> ViewGroup:
    """`g` with each view's chosen block first and left-out views emptied (module note).

    `track`: the robot's track in the fusion (its `window` of time-sorted measurements
    (t, index, position, covariance)), or a position (3,), or None. `known`: `_candidates`
    of g's views with `max_reproj_px` when the caller has them (with one block per view,
    at least the combination of every view when it is consistent), else None."""
    last_position = _last_position(track)
    views = [v for v in g.views if v.blocks and v.node_id in cameras]
    if len(views) < 2:
        return g
    if not any(len(v.blocks) > 1 for v in views):
        if memory is None:
            return g
        if known is None:
            res = _full_point(views, cameras, max_reproj_px)
        else:  # the combination of every view comes first in product order
            res = known[0] if known and known[0][2] == len(views) else None
        if res is None:
            return g
        return _one_point(g, res[0], memory, track, last_position)
    if known is None:
        known = _candidates(views, cameras, max_reproj_px)
    candidates = [
        (X, err, n, _preference(X, n, combo, views, last_position), combo)
        for X, err, n, combo in known
    ]
    if not candidates:
        return g
    height = _track_height(track, g.index)
    best: tuple[tuple[float, ...], tuple[int | None, ...]] | None = None
    for X, err, n, pref, combo in candidates:
        static = memory is not None and memory._is_static(g.signature, X)
        key = (float(_off_height(height, X)), float(static), -float(n), pref, err)
        if best is None or key < best[0]:
            best = (key, combo)
    assert best is not None
    if memory is not None:
        memory._remember(g.signature, g.index, [c[0] for c in candidates])
        if best[0][0] or (
            best[0][1] and _elsewhere(last_position, candidates_point(candidates, best[1]))
        ):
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


def _one_point(
    g: ViewGroup,
    xyz: np.ndarray,
    memory: BlockSelector,
    track: object | None,
    last_position: Sequence[float] | None,
) -> ViewGroup:
    """`select_blocks` of a group of one block per view whose views all agree on xyz (3,):
    remembered; the group unchanged, or with every view emptied when xyz is static and
    away from the track or off the track's height (module note)."""
    static = memory._is_static(g.signature, xyz)
    memory._remember(g.signature, g.index, [xyz])
    if (static and _elsewhere(last_position, xyz)) or _off_height(
        _track_height(track, g.index), xyz
    ):
        return _with_views(g, tuple(_with_blocks(v, ()) for v in g.views))
    return g


def _full_point(
    views: Sequence[View], cameras: Mapping[int, CameraModel], max_reproj_px: float
) -> Candidate | None:
    """The combination of every view's first block when each view has one block and it is
    consistent, as `_candidates` gives it (its first entry then), else None."""
    cams, pixels = [], []
    for v in views:
        if len(v.blocks) != 1:
            return None
        b = v.blocks[0]
        cams.append(cameras[v.node_id])
        pixels.append((float(b.x), float(b.y)))
    res = _triangulate(cams, pixels)
    if res is None or res[1] > max_reproj_px:
        return None
    return res[0], res[1], len(views), (0,) * len(views)


def _candidates(
    views: Sequence[View], cameras: Mapping[int, CameraModel], max_reproj_px: float
) -> list[Candidate]:
    """Every consistent combination of one block or none per view (at least two views):
    (point (3,), max reprojection error px, views used, combination), in product order
    (geometry.triangulation.consistent_combinations: one compiled call for them all)."""
    width = max(len(v.blocks) for v in views)
    pad = [(math.nan, math.nan)] * width
    blocks = np.array(
        [[(b.x, b.y) for b in v.blocks] + pad[len(v.blocks) :] for v in views], dtype=np.float64
    )
    counts = np.array([len(v.blocks) for v in views], dtype=np.int64)
    cams = camera_array(tuple(cameras[v.node_id] for v in views))
    X, err, combos = consistent_combinations(cams, blocks, counts, max_reproj_px)
    out: list[Candidate] = []
    for i, (e, row) in enumerate(zip(err.tolist(), combos.tolist(), strict=True)):
        combo = tuple(None if k < 0 else k for k in row)
        out.append((X[i], e, len(row) - row.count(-1), combo))
    return out


def _preference(
    X: np.ndarray,
    n: int,
    combo: tuple[int | None, ...],
    views: Sequence[View],
    last_position: Sequence[float] | None,
) -> float:
    """Distance to the track's last position, else minus the total block area."""
    if last_position is not None:
        return float(np.linalg.norm(X - np.asarray(last_position, dtype=np.float64)))
    return -float(
        sum(
            v.blocks[k].width * v.blocks[k].height
            for v, k in zip(views, combo, strict=True)
            if k is not None
        )
    )


def _disjoint(
    cands: list[tuple[np.ndarray, float, int, tuple[int | None, ...]]],
) -> list[tuple[np.ndarray, float, int, tuple[int | None, ...]]]:
    """Points that share no block: most views first, then the lower reprojection error."""
    out: list[tuple[np.ndarray, float, int, tuple[int | None, ...]]] = []
    taken: set[tuple[int, int]] = set()
    for c in sorted(cands, key=lambda c: (-c[2], c[1])):
        used = {(j, k) for j, k in enumerate(c[3]) if k is not None}
        if used & taken:
            continue
        taken |= used
        out.append(c)
    return out


def _distance2(X: np.ndarray, gate: Gate) -> float:
    """Squared Mahalanobis distance over the floor of point X (3,) from an identity's
    prediction (`_Identity.gate`), or inf outside its gates (GATE_CHI2, the distance
    MAX_SPEED_MPS allows, HEIGHT_GATE_M)."""
    (px, py, pz), S, reach = gate
    dx, dy, dz = float(X[0]) - px, float(X[1]) - py, float(X[2]) - pz
    r2 = dx * dx + dy * dy
    if abs(dz) > HEIGHT_GATE_M or r2 > reach * reach:
        return math.inf
    d2 = r2 / S
    return d2 if d2 <= GATE_CHI2 else math.inf


def _cost(X: np.ndarray, gate: Gate) -> float:
    """Twice the negative log-likelihood of point X (3,) under an identity's prediction
    (`_distance2` plus log det 2 pi S): an identity unseen for long has a wide gate but
    does not take a point from one that predicts it well. inf outside the gates."""
    return _distance2(X, gate) + 2.0 * math.log(2.0 * math.pi * gate[1])


def _assign(cands: list[Candidate], gates: Sequence[Gate]) -> list[Candidate | None]:
    """Global nearest neighbour over the group's consistent points: for each identity (its
    `_Identity.gate`) one point or None, no two sharing a block, within the gates; the most
    identities served, then the least total `_cost` (the points' likelihood under the
    predictions: two tracks that pass close keep the points their motion predicts, not the
    nearest ones), then the most views. Choosing points and identities together keeps the
    ghosts of two robots (a ray of one meeting a ray of the other) out where the true pair
    is nearer the predictions."""
    per: list[list[tuple[float, set[tuple[int, int]], int]]] = []
    for gate in gates:
        near = []
        for k, c in enumerate(cands):
            d2 = _cost(c[0], gate)
            if d2 < math.inf:
                blocks = {(j, b) for j, b in enumerate(c[3]) if b is not None}
                near.append((d2, blocks, k))
        near.sort(key=lambda e: e[0])
        per.append(near[:ASSIGN_CANDIDATES])
    best: tuple[tuple[float, float, float], list[int | None]] = (
        (0.0, 0.0, 0.0),
        [None] * len(gates),
    )

    def search(
        j: int, taken: set[tuple[int, int]], picks: list[int | None], score: list[float]
    ) -> None:
        nonlocal best
        if j == len(per):
            key = (-score[0], -score[1], score[2])
            if key < best[0]:
                best = (key, list(picks))
            return
        search(j + 1, taken, [*picks, None], score)
        for d, blocks, k in per[j]:
            if blocks & taken:
                continue
            n = cands[k][2]
            search(j + 1, taken | blocks, [*picks, k], [score[0] + 1, score[1] + n, score[2] + d])

    search(0, set(), [], [0.0, 0.0, 0.0])
    return [None if k is None else cands[k] for k in best[1]]


def _ambiguous(
    known: Sequence[_Identity], chosen: Sequence[Candidate | None], gates: Sequence[Gate]
) -> set[int]:
    """Indices of confirmed identities whose assigned point does not tell them from another
    confirmed one (module note, "Identities"): the two points' swap costs less than
    AMBIGUOUS_CHI2 more than the assignment, or the other identity, with no point of its
    own, has this point in its gate (the two robots seen as one blob)."""
    out: set[int] = set()
    live = [k for k, i in enumerate(known) if i.slot >= 0]
    for a, b in itertools.combinations(live, 2):
        ca, cb = chosen[a], chosen[b]
        if ca is not None and cb is not None:
            kept = _cost(ca[0], gates[a]) + _cost(cb[0], gates[b])
            swapped = _cost(cb[0], gates[a]) + _cost(ca[0], gates[b])
            if swapped - kept < AMBIGUOUS_CHI2:
                out |= {a, b}
        else:
            one, other = (ca, b) if ca is not None else (cb, a)
            if one is not None and _distance2(one[0], gates[other]) < math.inf:
                out |= {a, b}
    return out


def _chosen(g: ViewGroup, views: Sequence[View], combo: tuple[int | None, ...]) -> ViewGroup:
    """`g` with the combination's block first in its views and every other view emptied."""
    chosen = {v.node_id: k for v, k in zip(views, combo, strict=True)}
    out: list[View] = []
    for v in g.views:
        k = chosen.get(v.node_id)
        if k is None:
            out.append(_with_blocks(v, ()))
        else:
            out.append(_with_blocks(v, (v.blocks[k], *v.blocks[:k], *v.blocks[k + 1 :])))
    return _with_views(g, tuple(out))


def candidates_point(
    candidates: list[tuple[np.ndarray, float, int, float, tuple[int | None, ...]]],
    combo: tuple[int | None, ...],
) -> np.ndarray:
    return next(c[0] for c in candidates if c[4] == combo)


def _elsewhere(last_position: Sequence[float] | None, xyz: Sequence[float] | np.ndarray) -> bool:
    """The robot's track is away from a static point: the point is not the robot."""
    if last_position is None:
        return False
    d = float(np.linalg.norm(np.asarray(last_position, dtype=np.float64) - np.asarray(xyz)))
    return d > ELSEWHERE_M


def _track_height(track: object | None, index: int) -> float | None:
    """The median height of the track's recent measurements, or None: no track, or its
    newest measurement more than DELETE_AFTER key frames before `index` (the robot may have
    been lost; its height is then not trusted)."""
    window = getattr(track, "window", None)
    if not window or index - max(map(_INDEX, window)) > DELETE_AFTER:
        return None
    return _median([float(w[2][2]) for w in window])


_INDEX = operator.itemgetter(1)


def _median(values: list[float]) -> float:
    """statistics.median of a non-empty list of floats, the same arithmetic (the middle
    value, or the mean of the two middle ones as (a + b) / 2) without its generality."""
    data = sorted(values)
    i = len(data) // 2
    return data[i] if len(data) % 2 else (data[i - 1] + data[i]) / 2


def _off_height(height: float | None, xyz: np.ndarray) -> bool:
    """A ground robot's helmet keeps its height: a point HEIGHT_GATE_M above or below the
    track's is not the robot (a two-view ghost of the helmet and another blob)."""
    return height is not None and abs(float(xyz[2]) - height) > HEIGHT_GATE_M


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
