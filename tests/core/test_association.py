"""Block selection across views: a blob of the helmet's colour that is not the helmet."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from gateway.core.association import select_blocks
from gateway.core.events import PoseEstimated, View, ViewGroup
from gateway.geometry.camera import CameraModel
from protocol.messages import Block

F = 277.0


def _cams() -> dict[int, CameraModel]:
    target = (1.8, 2.25, 1.0)
    spots = [(0.15, 0.15, 2.3), (3.45, 0.15, 2.3), (3.45, 4.35, 2.3), (0.15, 4.35, 2.3)]
    return {
        k + 1: CameraModel.looking_at(c, target, (F, F), (160.0, 100.0), image_size=(320, 200))
        for k, c in enumerate(spots)
    }


def _block(cam: CameraModel, p: tuple[float, float, float], size: int) -> Block:
    u, v = cam.project(np.array([p]))[0]
    return Block(1, round(float(u)), round(float(v)), size, size)


def _group(views: list[View]) -> ViewGroup:
    return ViewGroup(1, 10, 5.0, 5.0, 3.0, 3.0, tuple(views), False, 0, 6.0, "complete")


def _view(node: int, blocks: tuple[Block, ...]) -> View:
    return View(node, 1, 10, 1, 5.0, 5.0, 0.001, False, blocks, 5.5)


HELMET = (2.0, 2.0, 0.75)
DECOY = (0.35, 2.25, 0.3)


def test_the_consistent_blocks_win_over_the_largest() -> None:
    cams = _cams()
    views = []
    for n, cam in cams.items():
        helmet = _block(cam, HELMET, 20)
        if n in (2, 3):  # these see the object as the larger blob
            views.append(_view(n, (_block(cam, DECOY, 24), helmet)))
        else:
            views.append(_view(n, (helmet,)))
    out = select_blocks(_group(views), cams)
    for v in out.views:
        assert v.blocks[0] == _block(cams[v.node_id], HELMET, 20)
    # more views first: a track near the object does not outvote four consistent views
    near = select_blocks(_group(views), cams, track=(0.4, 2.2, 0.3))
    assert near == out


def test_between_equally_seen_points_the_track_decides() -> None:
    cams = {n: c for n, c in _cams().items() if n in (2, 3)}
    views = [_view(n, (_block(c, DECOY, 24), _block(c, HELMET, 20))) for n, c in cams.items()]
    for track, want in (((2.05, 2.0, 0.75), HELMET), ((0.4, 2.2, 0.3), DECOY), (None, DECOY)):
        out = select_blocks(_group(views), cams, track=track)
        size = 20 if want is HELMET else 24
        for v in out.views:
            assert v.blocks[0] == _block(cams[v.node_id], want, size)


def test_groups_with_one_block_per_view_come_back_unchanged() -> None:
    cams = _cams()
    g = _group([_view(n, (_block(c, HELMET, 20),)) for n, c in cams.items()])
    assert select_blocks(g, cams) is g


def test_a_view_whose_only_blob_is_the_object_is_left_out() -> None:
    cams = _cams()
    views = [_view(n, (_block(c, HELMET, 20), _block(c, DECOY, 10))) for n, c in cams.items()]
    views[0] = _view(1, (_block(cams[1], (3.0, 3.5, 0.3), 20),))  # something else entirely
    views[1] = _view(2, (_block(cams[2], HELMET, 20), _block(cams[2], DECOY, 24)))
    out = select_blocks(_group(views), cams)
    assert out.views[0].blocks == ()
    for v in out.views[1:]:
        assert v.blocks[0] == _block(cams[v.node_id], HELMET, 20)


def test_a_point_that_never_moves_loses_to_one_that_does() -> None:
    from gateway.core.association import STATIC_SPAN, BlockSelector

    cams = {n: c for n, c in _cams().items() if n in (2, 3)}
    sel = BlockSelector()
    picked = []
    for i in range(3 * STATIC_SPAN):
        helmet = (1.2 + 0.02 * i, 2.0, 0.75)  # moving at 0.04 m/s
        views = [_view(n, (_block(c, DECOY, 24), _block(c, helmet, 20))) for n, c in cams.items()]
        g = dataclasses.replace(_group(views), index=i)
        out = sel.select(g, cams)
        picked.append(out.views[0].blocks[0].width)
    assert picked[0] == 24  # at first the larger blob
    assert set(picked[STATIC_SPAN + 1 :]) == {20}  # once the object is known static: the helmet


def test_a_static_point_far_from_the_track_gives_no_pose_near_it_stays() -> None:
    from gateway.core.association import STATIC_SPAN, BlockSelector

    cams = {n: c for n, c in _cams().items() if n in (2, 3)}
    sel = BlockSelector()
    only_object = [_view(n, (_block(c, DECOY, 24),)) for n, c in cams.items()]
    for i in range(STATIC_SPAN + 2):
        g = dataclasses.replace(_group(only_object), index=i)
        assert sel.select(g, cams, track=DECOY) is g  # a robot standing there: kept
    g = dataclasses.replace(_group(only_object), index=STATIC_SPAN + 3)
    dropped = sel.select(g, cams, track=HELMET)  # the robot is tracked elsewhere
    assert all(v.blocks == () for v in dropped.views)


def _two_helmets(i: int) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Two robots of one colour crossing the room in opposite directions at 0.2 m/s."""
    return (1.0 + 0.1 * i, 1.6, 0.75), (2.6 - 0.1 * i, 2.9, 0.75)


def _fused_points(g: ViewGroup, cams: dict[int, CameraModel]) -> np.ndarray:
    from gateway.core.association import _triangulate

    used = [v for v in g.views if v.blocks]
    res = _triangulate(
        [cams[v.node_id] for v in used],
        [(float(v.blocks[0].x), float(v.blocks[0].y)) for v in used],
    )
    assert res is not None
    return res[0]


def test_two_robots_of_one_colour_keep_one_robot_id_each() -> None:
    from gateway.core.association import CONFIRM_HITS, BlockSelector, robot_id

    cams = _cams()
    sel = BlockSelector()
    labels: dict[int, list[int]] = {}
    for i in range(16):
        a, b = _two_helmets(i)
        views = []
        for n, c in cams.items():
            blocks = (_block(c, a, 20), _block(c, b, 18))
            views.append(_view(n, blocks if (i + n) % 2 else blocks[::-1]))  # order varies
        g = dataclasses.replace(_group(views), index=i, t=0.5 * i)
        parts = sel.split(g, cams)
        for robot, part in parts:
            x = _fused_points(part, cams)
            which = 0 if np.linalg.norm(x - a) < np.linalg.norm(x - b) else 1
            assert min(np.linalg.norm(x - a), np.linalg.norm(x - b)) < 0.01
            labels.setdefault(robot, []).append(which)
        if i >= CONFIRM_HITS + 1:
            assert len(parts) == 2  # both robots, once the second is confirmed
    assert set(labels) == {1, robot_id(1, 1)}
    assert robot_id(1, 1) == 1 + (1 << 16)
    for seq in labels.values():  # each robot id always the same helmet
        assert len(set(seq)) == 1
    assert labels[1] != labels[robot_id(1, 1)]


def test_one_robot_per_colour_splits_into_itself() -> None:
    from gateway.core.association import BlockSelector

    cams = _cams()
    sel = BlockSelector()
    for i in range(5):
        helmet = (1.2 + 0.05 * i, 2.0, 0.75)
        g = dataclasses.replace(
            _group([_view(n, (_block(c, helmet, 20),)) for n, c in cams.items()]), index=i
        )
        parts = sel.split(g, cams)
        assert len(parts) == 1 and parts[0][0] == 1 and parts[0][1] is g


def test_a_static_object_seen_beside_the_robot_is_no_second_robot() -> None:
    from gateway.core.association import BlockSelector

    cams = _cams()
    sel = BlockSelector()
    for i in range(3 * 20):
        helmet = (1.2 + 0.02 * i, 2.0, 0.75)
        views = [_view(n, (_block(c, DECOY, 24), _block(c, helmet, 20))) for n, c in cams.items()]
        parts = sel.split(dataclasses.replace(_group(views), index=i, t=0.5 * i), cams)
        assert [r for r, _ in parts] in ([1], [])


class _Window:
    """A fusion track as the selector reads it: time-sorted (t, index, position, cov)."""

    def __init__(self, z: float, last_index: int) -> None:
        self.window = [
            (0.5 * k, k, (2.0, 2.0, z), np.eye(3)) for k in range(last_index - 3, last_index + 1)
        ]


def test_a_point_off_the_robots_height_gives_no_pose() -> None:
    from gateway.core.association import BlockSelector

    cams = {n: c for n, c in _cams().items() if n in (1, 3)}
    sel = BlockSelector()
    high = (2.0, 2.0, 1.3)  # e.g. the helmet's ray in one view meeting another blob's
    g = _group([_view(n, (_block(c, high, 20),)) for n, c in cams.items()])
    dropped = sel.select(g, cams, track=_Window(0.75, g.index - 1))
    assert all(v.blocks == () for v in dropped.views)
    assert sel.select(g, cams, track=_Window(1.28, g.index - 1)) is g  # at its height: kept
    # a track not updated for long is not trusted for its height
    assert sel.select(g, cams, track=_Window(0.75, g.index - 40)) is g


def test_blocks_of_a_known_static_object_are_dropped_away_from_the_robot() -> None:
    from gateway.core.association import STATIC_SPAN, BlockSelector

    cams = _cams()
    sel = BlockSelector()
    for i in range(STATIC_SPAN + 2):  # the object alone, seen by every view, with the robot there
        g = dataclasses.replace(
            _group([_view(n, (_block(c, DECOY, 24),)) for n, c in cams.items()]), index=i
        )
        sel.select(g, cams, track=DECOY)
    views = [_view(n, (_block(c, HELMET, 20),)) for n, c in cams.items() if n in (1, 4)]
    views += [_view(n, (_block(c, DECOY, 24),)) for n, c in cams.items() if n in (2, 3)]
    g = dataclasses.replace(_group(views), index=STATIC_SPAN + 3)
    out = sel.select(g, cams, track=HELMET)
    assert [v.node_id for v in out.views if v.blocks] == [1, 4]


def test_fusion_gives_one_pose_per_robot_of_one_colour() -> None:
    from gateway.core.association import robot_id
    from gateway.core.fusion import Fusion

    cams = _cams()
    fusion = Fusion(cams, "robust")
    paper = Fusion(cams, "rls")  # the paper's methods: the largest block, one robot
    last: list[PoseEstimated] = []
    for i in range(12):
        a, b = _two_helmets(i)
        views = [
            dataclasses.replace(
                _view(n, (_block(c, a, 20), _block(c, b, 18))), index=i, t_est=0.5 * i
            )
            for n, c in cams.items()
        ]
        g = dataclasses.replace(_group(views), index=i, t=0.5 * i)
        last = fusion.on_group_poses(g)
        assert len(paper.on_group_poses(g)) == 1
    assert sorted(p.robot for p in last) == [1, robot_id(1, 1)]
    a, b = _two_helmets(11)
    found = sorted(last, key=lambda p: p.position[0])  # b is left of a at i = 11
    assert np.linalg.norm(np.array(found[0].position) - b) < 0.01
    assert np.linalg.norm(np.array(found[1].position) - a) < 0.01


def _meeting(
    paths: tuple[Callable[[int], tuple[float, float, float]], ...], frames: int, blob_m: float = 0.2
) -> dict[int, list[int]]:
    """Labels of two robots of one colour on `paths` (the helmets' points by key-frame
    index), seen by every camera; closer than `blob_m` they are one blob (at their
    midpoint). Returns, per robot id, which helmet (0 or 1) each of its poses was."""
    from gateway.core.association import BlockSelector

    cams = _cams()
    sel = BlockSelector()
    labels: dict[int, list[int]] = {}
    for i in range(frames):
        a, b = (np.array(p(i)) for p in paths)
        one = float(np.linalg.norm(a - b)) < blob_m
        pts = [tuple((a + b) / 2)] if one else [tuple(a), tuple(b)]
        views = [_view(n, tuple(_block(c, p, 20) for p in pts)) for n, c in cams.items()]
        g = dataclasses.replace(_group(views), index=i, t=0.5 * i)
        for robot, part in sel.split(g, cams):
            x = _fused_points(part, cams)
            if not one:
                labels.setdefault(robot, []).append(
                    int(np.linalg.norm(x - b) < np.linalg.norm(x - a))
                )
    return labels


def test_robots_of_one_colour_keep_their_ids_through_a_right_angle_crossing() -> None:
    # both at (1.8, 2.25) at key frame 10, one along X, one along Y, 0.2 m/s, one blob there
    labels = _meeting(
        (lambda i: (0.8 + 0.1 * i, 2.25, 0.75), lambda i: (1.8, 1.25 + 0.1 * i, 0.75)), 22
    )
    assert len(labels) == 2
    for seq in labels.values():
        assert len(seq) > 10 and len(set(seq)) == 1, seq


def test_robots_of_one_colour_keep_their_ids_through_a_head_on_pass() -> None:
    # opposite directions along one line, meeting at key frame 10
    labels = _meeting(
        (lambda i: (0.8 + 0.1 * i, 2.25, 0.75), lambda i: (2.8 - 0.1 * i, 2.25, 0.75)), 22
    )
    assert len(labels) == 2
    for seq in labels.values():
        assert len(seq) > 10 and len(set(seq)) == 1, seq


def test_robots_of_one_colour_keep_their_ids_through_a_shallow_crossing() -> None:
    # paths 30 degrees apart, crossing at key frame 10, one blob while within 0.2 m: the
    # points after it are near both tracks' last positions, and only the motion tells which
    # is which (position-only nearest neighbour swaps the two here)
    c, s = math.cos(math.radians(15.0)), math.sin(math.radians(15.0))
    labels = _meeting(
        (
            lambda i: (0.8 + 0.1 * c * i, 2.25 - 0.1 * s * (i - 10), 0.75),
            lambda i: (0.8 + 0.1 * c * i, 2.25 + 0.1 * s * (i - 10), 0.75),
        ),
        24,
    )
    assert len(labels) == 2
    for seq in labels.values():  # the same helmet before and after (one pose may slip)
        assert len(seq) > 10 and seq[:5] == [seq[0]] * 5 and seq[-5:] == [seq[0]] * 5, seq
        assert sum(x != seq[0] for x in seq) <= 1, seq


def test_remembered_points_are_those_of_the_plain_sorted_list() -> None:
    # `_remember` re-sorts its list only when it has to (a point seen again, a group out of
    # order): the plain version, sorting and recomputing everything on every call, must
    # give the same points in the same order and the same static ones, on groups that come
    # out of order, see points again and leave them behind for longer than FORGET_AFTER.
    from gateway.core.association import (
        FORGET_AFTER,
        MAX_POINTS,
        STATIC_RADIUS_M,
        BlockSelector,
        _Point,
    )

    def plain(pts: list[_Point], index: int, found: list[np.ndarray]) -> list[_Point]:
        touched: set[int] = set()
        for xyz in found:
            q = (float(xyz[0]), float(xyz[1]), float(xyz[2]))
            k = next((k for k, p in enumerate(pts) if math.dist(p.at, q) <= STATIC_RADIUS_M), -1)
            if k >= 0:
                if k in touched:
                    continue
                p = pts[k]
                at = np.array(p.at) + (xyz - np.array(p.at)) / (p.hits + 1)
                p.at = (float(at[0]), float(at[1]), float(at[2]))
                p.first, p.last, p.hits = min(p.first, index), max(p.last, index), p.hits + 1
                touched.add(k)
            else:
                pts.append(_Point(q, index, index, 1))
                touched.add(len(pts) - 1)
        keep = [p for p in pts if index - p.last <= FORGET_AFTER]
        keep.sort(key=lambda p: (-p.hits, p.first))
        return keep[:MAX_POINTS]

    rng = np.random.default_rng(11)
    sel, ref = BlockSelector(), [_Point((0.0, 0.0, 0.0), 0, 0, 1)][:0]
    spots = rng.uniform(0.0, 3.0, (3, 3))  # some places come back, most are new
    index, resorted, statics = 0, 0, 0
    for step in range(6000):
        index += int(rng.choice([1, 1, 1, 2, -3, 150], p=[0.5, 0.2, 0.1, 0.1, 0.08, 0.02]))
        # the first half: up to three points a group; the second: one a group (a robot),
        # often at a spot, so that a point seen again moves left alone and turns static
        found = [
            spots[rng.integers(3)] + rng.normal(0, 0.01, 3)
            if rng.random() < (0.4 if step < 3000 else 0.6)
            else rng.uniform(0.0, 3.0, 3)
            for _ in range(int(rng.integers(0, 4)) if step < 3000 else 1)
        ]
        before = [(p.hits, p.first) for p in sel.points.get(1, [])]
        sel._remember(1, index, found)
        ref = plain(ref, index, found)
        mine = sel.points[1]
        assert [(p.at, p.first, p.last, p.hits) for p in mine] == [
            (p.at, p.first, p.last, p.hits) for p in ref
        ]
        assert sel.static_at.get(1, []) == [p.at for p in ref if p.static()]
        resorted += before != [(p.hits, p.first) for p in mine[: len(before)]]
        statics += bool(sel.static_at.get(1))
    assert resorted > 200 and statics > 200
