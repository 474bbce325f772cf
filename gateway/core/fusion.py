"""Fusion: closed view groups -> 3D robot positions (PoseEstimated events), per robot tracked.

The pipeline owns one `Fusion` when it has cameras. For every closed group it takes the views
whose node id is a calibrated camera (camera ids are node ids), the centre of each view's
largest block of the group's signature as the pixel, and fuses them with the configured
method (gateway.geometry.triangulation: ``ls`` eq. 12-14, ``rls`` eq. 15-18, ``ta``, ``taa``,
``robust``). Each pose also goes through the robot's constant-velocity Kalman tracker
(gateway.geometry.tracking); the event keeps the raw and the tracked position. With
``robust``, gateway.core.association picks each view's block and tells robots of one colour
apart: `on_group_poses` gives one pose per robot seen in the group (robot ids there).

Motion compensation (``robust`` by default; `motion_compensation` forces it on or off): the
views of a group were not sampled at one instant (each node's estimated sampling instant
t_est differs, by milliseconds in fine sync and tens of them in coarse sync). Every view is
moved to the group's instant t (the mean of its views' t_est) along the line to the same
node's adjacent key frame of the same signature (index - 1 or + 1: the one on the side of t
when both are known), in pixel space, by the fraction (t - t_est) / (t_neighbour - t_est).
Both key frames of a report arrive together, so the partner of the pair is always at hand;
the other side only when the earlier report did arrive. `observe` keeps the last
`history` key frames per (node, signature), and at most `max_tracks` of those keys; trackers
are kept for the `max_robots` signatures seen most recently.

Blobs cut by the image border (``robust`` by default; `edge_correction` forces it): the PIXY
reports only the part of a blob inside the image, so the centre of a helmet's box at the
border is pulled inwards, by up to half the helmet's diameter in pixels (the paper's large
errors at the image edges, section 5, are partly this). A helmet is a sphere, whose image is
nearly round: when the box touches one border of an axis, its extent along the other axis
stands in for the diameter and the centre is put half a diameter from the box's inner edge.
A box cut along both axes (a corner) cannot be corrected; it is left out when at least two
other views remain.

Tracking: groups close out of order (a group waits for a node's late report while the next
one is already complete). The tracker only takes measurements in time order, so each robot
keeps its last `replay_window` measurements sorted by time, a checkpoint of the tracker from
before them and the tracker's state after each; a measurement older than the newest is
inserted and the window re-filtered from the state before it, and its "tracked" position is
the track's state at its own time.

Guarantees: deterministic (the same inputs give the same events, bit for bit); never raises on
what the radio delivers: a group with fewer than two calibrated views, a degenerate geometry
(parallel rays, points behind cameras) or a numerical failure gives no pose and is counted in
`FusionStats`. The covariance is first-order in pixel noise only (see triangulation.py).
"""

from __future__ import annotations

import bisect
import contextlib
import copy
import dataclasses
import itertools
import math
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from gateway.core.association import BlockSelector
from gateway.core.events import PoseEstimated, View, ViewGroup
from gateway.geometry.camera import CameraModel
from gateway.geometry.tracking import RobotTracker, TrackedState, TrackerSnapshot
from gateway.geometry.triangulation import (
    MOTION_COMPENSATED,
    Method,
    ViewObservation,
    camera_array,
    check_method,
    consistent_combinations,
    linear_point,
    triangulate,
    triangulate_views,
)
from protocol.messages import Block, unchecked

# PoseEstimated(...) without the frozen dataclass's __init__ (one per pose): the same object
# (PoseEstimated has no __post_init__; tests/core/test_pipeline_fast_objects.py)
_NEW_POSE = unchecked(PoseEstimated)

__all__ = ["Fusion", "FusionStats", "Prediction"]


@dataclass(frozen=True, slots=True)
class Prediction:
    """A robot's tracked state predicted to a time (the now-cast): position (m), velocity
    (m/s) and the position's 3 x 3 covariance (m^2) at gateway time t (s), from the tracker's
    newest accepted measurement at t_measured (s)."""

    robot: int
    t: float
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    covariance: tuple[
        tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]
    ]
    t_measured: float


@dataclass(slots=True)
class FusionStats:
    groups: int = 0
    poses: int = 0
    too_few_views: int = 0  # fewer than two views of calibrated cameras
    unknown_camera_views: int = 0  # views of nodes that have no camera in CAMERAS.json
    degenerate: int = 0  # triangulation gave no finite position
    errors: int = 0  # numerical failures (caught)
    compensated_views: int = 0
    uncompensated_views: int = 0  # compensation asked for, but no adjacent key frame known
    edge_corrected_views: int = 0  # box cut by one border, centre corrected
    corner_views_dropped: int = 0  # box cut along both axes, left out
    out_of_order: int = 0  # poses older than their robot's newest, re-filtered
    tracker_rejected: int = 0
    tracker_resets: int = 0
    provisional_poses: int = 0  # poses of groups still open (provisional_poses), not in `poses`


# an observed key frame: block_pixel's (u, v) px, t_est s, the block and block_pixel's cut
KeyFrame = tuple[float, float, float, Block, int]

EDGE_TOLERANCE_PX = 1.0  # box centre and size are rounded to whole pixels
DEFAULT_IMAGE_SIZE = (320, 200)  # PIXY


def block_pixel(
    view: View, image_size: tuple[int, int] | None, correct_edges: bool
) -> tuple[float, float, int]:
    """The helmet's image centre from the view's largest block (PIXY: box centre, largest
    first), and how many axes of the box the image border cut (0, 1 or 2; see module note).
    With correct_edges, a box cut on one axis is re-centred with the other axis' extent."""
    b = view.blocks[0]
    W, H = image_size or DEFAULT_IMAGE_SIZE
    u, v, w, h = float(b.x), float(b.y), float(b.width), float(b.height)
    tol = EDGE_TOLERANCE_PX
    left, right = u - w / 2 <= tol, u + w / 2 >= W - 1 - tol
    top, bottom = v - h / 2 <= tol, v + h / 2 >= H - 1 - tol
    cut_u = left != right  # both borders: the blob spans the image, nothing to correct from
    cut_v = top != bottom
    if (left and right) or (top and bottom) or (cut_u and cut_v):
        return u, v, 2
    if not correct_edges:
        return u, v, int(cut_u or cut_v)
    if cut_v and w > h:
        v = (v - h / 2 + w / 2) if bottom else (v + h / 2 - w / 2)
    elif cut_u and h > w:
        u = (u - w / 2 + h / 2) if right else (u + w / 2 - h / 2)
    return u, v, int(cut_u or cut_v)


class _Track:
    """One robot's tracker over time-sorted measurements (see module note). A measurement of
    an index already in the window (a revised group) replaces the earlier one.

    Incremental: the tracker's state after each measurement of the window is kept (states
    are immutable snapshots), so a measurement newer than the window costs one filter update,
    and a late one re-filters only from its place in the window. The states are those of
    filtering the whole window again from the checkpoint, bit for bit."""

    __slots__ = ("_checkpoint", "accel_std", "size", "states", "tracker", "window")

    def __init__(self, size: int, accel_std: float) -> None:
        self.accel_std = accel_std
        self.tracker = RobotTracker(accel_std=accel_std)
        self._checkpoint = self.tracker.snapshot()  # the state before window[0]
        # (t, index, position, covariance), sorted by t; states[k]: the state after window[k]
        self.window: list[tuple[float, int, tuple[float, float, float], np.ndarray]] = []
        self.states: list[TrackerSnapshot] = []
        self.size = size

    @property
    def checkpoint(self) -> RobotTracker:
        """A tracker in the state from before the window's measurements (a copy)."""
        tracker = RobotTracker(accel_std=self.accel_std)
        tracker.restore(self._checkpoint)
        return tracker

    def update(
        self,
        t: float,
        index: int,
        position: np.ndarray | tuple[float, float, float],
        cov: np.ndarray,
    ) -> tuple[TrackedState, bool]:
        """Add a measurement; returns the tracked state at t and whether it was out of order.

        A measurement older than the whole window goes to the checkpoint tracker, which
        rejects it as out of order and returns its last state."""
        window, states = self.window, self.states
        start = len(window)
        for k, w in enumerate(window):
            if w[1] == index:
                del window[k]
                del states[k]
                start = k
                break
        late = bool(window) and t < window[-1][0]
        item = (t, index, _triple(position), np.array(cov, dtype=np.float64))
        at = bisect.bisect_right(window, t, key=_time) if late else len(window)
        window.insert(at, item)
        start = min(start, at)
        del states[start:]
        tracker = self.tracker
        tracker.restore(states[start - 1] if start else self._checkpoint)
        mine: TrackedState | None = None
        for w in window[start:]:
            st = tracker.update(w[0], w[2], w[3])
            states.append(tracker.snapshot())
            if w is item:
                mine = st
        if len(window) > self.size:
            del window[0]
            self._checkpoint = states.pop(0)
        assert mine is not None
        return mine, late

    def fork(self) -> _Track:
        """An independent copy (the window's items and states are never mutated, so the
        lists are copied, not their items)."""
        other = _Track.__new__(_Track)
        other.accel_std, other.size = self.accel_std, self.size
        other.tracker = RobotTracker(accel_std=self.accel_std)
        other.tracker.restore(self.tracker.snapshot())
        other._checkpoint = self._checkpoint
        other.window, other.states = list(self.window), list(self.states)
        return other


class Fusion:
    __slots__ = (
        "_blocks",
        "_recent",
        "_trackers",
        "accel_std",
        "cameras",
        "compensate",
        "edges",
        "history",
        "max_robots",
        "max_tracks",
        "method",
        "replay_window",
        "stats",
    )

    def __init__(
        self,
        cameras: Mapping[int, CameraModel],
        method: Method = "robust",
        *,
        motion_compensation: bool | None = None,
        edge_correction: bool | None = None,
        history: int = 4,
        max_tracks: int = 4096,
        replay_window: int = 8,
        accel_std: float = 0.5,
        max_robots: int = 256,
    ) -> None:
        check_method(method)
        self.cameras = dict(cameras)
        self.method: Method = method
        default = method in MOTION_COMPENSATED
        self.compensate = default if motion_compensation is None else motion_compensation
        self.edges = default if edge_correction is None else edge_correction
        self.replay_window = replay_window
        self.accel_std = accel_std
        self.max_robots = max_robots
        self.history = history
        self.max_tracks = max_tracks
        self.stats = FusionStats()
        # (node, signature) -> {index: KeyFrame}, oldest key first
        self._recent: OrderedDict[tuple[int, int], dict[int, KeyFrame]]
        self._recent = OrderedDict()
        self._trackers: OrderedDict[int, _Track] = OrderedDict()
        self._blocks = BlockSelector(method == "robust")  # which block is the robot: association.py
        if self.cameras:
            _load_kernels(next(iter(self.cameras.values())), method)

    def observe(self, views: Sequence[View]) -> None:
        """Remember the views' key frames, for motion compensation of later groups."""
        recent, cameras = self._recent, self.cameras
        for v in views:
            if not v.blocks:
                continue
            cam = cameras.get(v.node_id)
            if cam is None:
                continue
            key = (v.node_id, v.signature)
            kfs = recent.get(key)
            if kfs is None:
                kfs = recent[key] = {}
                while len(recent) > self.max_tracks:
                    recent.popitem(last=False)
            else:
                recent.move_to_end(key)
            u, w, cut = block_pixel(v, cam.image_size, self.edges)
            kfs[v.index] = (u, w, v.t_est, v.blocks[0], cut)
            while len(kfs) > self.history:
                del kfs[min(kfs)]

    def _pixel(
        self, v: View, cam: CameraModel, t_group: float
    ) -> tuple[float, float, int, KeyFrame | None]:
        """`block_pixel` of the view (u, v px and the cut; that of `observe` when it saw this
        very block) and the adjacent key frame of its node for motion compensation, or None:
        the one on the side of t_group when both are known."""
        kfs = self._recent.get((v.node_id, v.signature))
        if kfs is None:
            u, w, cut = block_pixel(v, cam.image_size, self.edges)
            return u, w, cut, None
        mine = kfs.get(v.index)
        if mine is not None and mine[3] is v.blocks[0]:
            u, w, cut = mine[0], mine[1], mine[4]
        else:
            u, w, cut = block_pixel(v, cam.image_size, self.edges)
        if not self.compensate:
            return u, w, cut, None
        before, after = kfs.get(v.index - 1), kfs.get(v.index + 1)
        first, second = (after, before) if t_group >= v.t_est else (before, after)
        return u, w, cut, first if first is not None else second

    def on_group(self, g: ViewGroup) -> PoseEstimated | None:
        """The first pose of `on_group_poses` (with one robot per colour, its only one)."""
        poses = self.on_group_poses(g)
        return poses[0] if poses else None

    def on_group_poses(self, g: ViewGroup) -> list[PoseEstimated]:
        """The poses of one closed group, one per robot of its colour seen in it (robust:
        association.py tells robots of one colour apart); none (counted) when it cannot
        be fused."""
        self.stats.groups += 1
        poses = []
        for robot, part in self._blocks.split(g, self.cameras, self._trackers):
            pose = self._fuse(robot, part)
            if pose is not None:
                poses.append(pose)
        return poses

    def provisional_poses(self, g: ViewGroup) -> list[PoseEstimated]:
        """The poses of a group still open (reason "provisional"), marked provisional, fused
        exactly as `on_group_poses` would fuse that group, but leaving no trace: association,
        trackers and counters are those of copies, thrown away (`stats.provisional_poses` counts
        them). So the closed groups' poses are the same with provisional groups or without."""
        saved = self.stats, self._blocks, self._trackers
        self.stats = FusionStats()
        self._blocks = copy.deepcopy(saved[1])
        self._trackers = OrderedDict((k, t.fork()) for k, t in saved[2].items())
        try:
            poses = self.on_group_poses(g)
        finally:
            self.stats, self._blocks, self._trackers = saved
        self.stats.provisional_poses += len(poses)
        return [dataclasses.replace(p, provisional=True) for p in poses]

    def _fuse(self, robot: int, g: ViewGroup) -> PoseEstimated | None:
        stats, cameras, edges, compensate = self.stats, self.cameras, self.edges, self.compensate
        rows: list[float] = []  # triangulate_views' (V, 6) rows, one after another
        ids: list[int] = []
        cams: list[CameraModel] = []  # ids' cameras
        corners: list[tuple[int, CameraModel, tuple[float, float, float, float, float, float]]]
        corners = []
        seen: set[int] = set()
        nan = math.nan
        for v in g.views:
            cam = cameras.get(v.node_id)
            if cam is None:
                stats.unknown_camera_views += 1
                continue
            if not v.blocks or v.node_id in seen:
                continue
            seen.add(v.node_id)
            u, w, cut, nb = self._pixel(v, cam, g.t)
            if nb is None:
                row = (u, w, v.t_est, nan, nan, nan)
            else:
                row = (u, w, v.t_est, nb[0], nb[1], nb[2])
            if edges and cut == 2:
                corners.append((v.node_id, cam, row))
                continue
            if edges and cut == 1:
                stats.edge_corrected_views += 1
            if compensate:
                if nb is None:
                    stats.uncompensated_views += 1
                else:
                    stats.compensated_views += 1
            ids.append(v.node_id)
            cams.append(cam)
            rows += row
        if len(ids) >= 2:
            stats.corner_views_dropped += len(corners)
        else:
            for node, cam, row in corners:
                ids.append(node)
                cams.append(cam)
                rows += row
        if len(ids) < 2:
            stats.too_few_views += 1
            return None
        try:
            pose = triangulate_views(
                camera_array(tuple(cams)),
                ids,
                np.array(rows, dtype=np.float64).reshape(-1, 6),
                g.t,
                self.method,
                motion_compensation=compensate,
            )
        except Exception:  # a numerical corner case must not stop the pipeline: counted
            stats.errors += 1
            return None
        if pose is None:
            stats.degenerate += 1
            return None
        px, py, pz = pose.position.tolist()  # (3,) float64: Python floats, as _triple gives
        position = (px, py, pz)
        if not all(map(math.isfinite, position)):
            stats.degenerate += 1
            return None
        trackers = self._trackers
        track = trackers.get(robot)
        if track is None:
            track = trackers[robot] = _Track(self.replay_window, self.accel_std)
            while len(trackers) > self.max_robots:
                trackers.popitem(last=False)
        else:
            trackers.move_to_end(robot)
        covariance = pose.covariance.tolist()
        finite = all(map(math.isfinite, itertools.chain.from_iterable(covariance)))
        state, late = track.update(g.t, g.index, position, pose.covariance if finite else np.eye(3))
        if late:
            stats.out_of_order += 1
        if not state.accepted:
            stats.tracker_rejected += 1
        if state.reset and stats.poses > 0:
            stats.tracker_resets += 1
        stats.poses += 1
        tx, ty, tz = state.position.tolist()  # (3,) float64 copies of the tracker's state
        vx, vy, vz = state.velocity.tolist()
        return _NEW_POSE(
            robot,
            g.index,
            g.t,
            position,
            tuple(map(tuple, covariance)),
            pose.views_used,
            pose.method,
            float(pose.reproj_rms_px),
            (tx, ty, tz),  # tracked
            (vx, vy, vz),  # velocity
            state.accepted,
            g.late,
            g.revision,
            g.closed_at,
            False,  # provisional: `provisional_poses` marks its copies
        )

    def predict(self, robot: int, t: float) -> Prediction | None:
        """`robot`'s tracker state predicted to gateway time t (s) from its newest accepted
        measurement, without changing the tracker (the now-cast); None for a robot with no
        track. A t before that measurement gives the state at the measurement (no
        back-prediction)."""
        track = self._trackers.get(robot)
        if track is None or not track.states:
            return None
        tracker = RobotTracker(accel_std=track.accel_std)
        tracker.restore(track.states[-1])
        if not tracker.initialised:
            return None
        x, P = tracker.predict(t)
        t_measured = track.states[-1][2]
        return Prediction(
            robot=robot,
            t=max(t, t_measured),
            position=_triple(x[:3]),
            velocity=_triple(x[3:]),
            covariance=tuple(map(_triple, P[:3, :3])),  # type: ignore[arg-type]
            t_measured=t_measured,
        )

    def sizes(self) -> dict[str, int]:
        return {"tracks": len(self._recent), "robots": len(self._trackers)}


def _load_kernels(camera: CameraModel, method: Method) -> None:
    """Run each compiled kernel the fusion uses once, on a made-up view pair of `camera`
    (the values do not matter, only the argument types): numba loads a kernel from its disk
    cache, or compiles it, at its first call, about 0.25 s of CPU for the first one in a
    process. Done here, at construction, rather than in the first group's fusion. Nothing
    here may stop the construction: a made-up pair that fails is left to the real groups,
    whose failures are counted (FusionStats)."""
    with contextlib.suppress(Exception):
        cams = camera_array((camera, camera))
        width, height = camera.image_size or DEFAULT_IMAGE_SIZE
        centre = (width / 2.0, height / 2.0)
        linear_point(cams, [centre, (centre[0] + 1.0, centre[1])])
        pair = np.array([[centre], [(centre[0] + 1.0, centre[1])]], dtype=np.float64)
        consistent_combinations(cams, pair, np.ones(2, dtype=np.int64), 1.0)
        view = ViewObservation(camera_id=0, pixel=centre, t=0.0, neighbour=(centre, 0.5))
        other = ViewObservation(camera_id=1, pixel=(centre[0] + 1.0, centre[1]), t=0.0)
        triangulate([view, other], {0: camera, 1: camera}, method, motion_compensation=True)
        tracker = RobotTracker()
        tracker.update(0.0, (0.0, 0.0, 0.0), np.eye(3))
        tracker.update(0.5, (0.0, 0.0, 0.0), np.eye(3))


def _time(w: tuple[float, int, tuple[float, float, float], np.ndarray]) -> float:
    return w[0]


def _triple(a: object) -> tuple[float, float, float]:
    if isinstance(a, np.ndarray) and a.shape == (3,) and a.dtype == np.float64:
        x, y, z = a.tolist()  # the fusion's case: Python floats already, no conversion
    elif type(a) is tuple and len(a) == 3 and float is type(a[0]) is type(a[1]) is type(a[2]):
        x, y, z = a  # already a triple of floats
    else:
        x, y, z = (float(c) for c in np.asarray(a, dtype=np.float64).reshape(3))
    return x, y, z


def _finite(a: np.ndarray) -> bool:
    """Whether every entry of a small float array is finite (plain floats: for a few
    entries that is quicker than any numpy reduction)."""
    return all(map(math.isfinite, a.ravel().tolist()))
