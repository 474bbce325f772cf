"""The fusion stage (gateway.core.fusion): groups of views -> PoseEstimated, on synthetic views."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.core.events import PoseEstimated, View, ViewGroup
from gateway.core.fusion import Fusion, _Track, block_pixel
from gateway.geometry.camera import CameraModel
from gateway.geometry.tracking import RobotTracker
from gateway.geometry.triangulation import METHODS, ViewObservation, triangulate
from protocol.messages import Block

F = 160.0 / np.tan(np.radians(30.0))
SIZE = (320, 200)


def _camera(center: tuple[float, float, float], kc: tuple[float, ...]) -> CameraModel:
    return CameraModel.looking_at(center, (1.8, 2.25, 0.7), (F, F), (160.0, 100.0), kc, (320, 200))


CAMERAS = {
    1: _camera((0.15, 0.15, 2.3), (-0.25, 0.08, 0.0, 0.0, 0.0)),
    2: _camera((3.45, 0.15, 2.3), (-0.3, 0.1, 0.0005, 0.0, 0.0)),
    3: _camera((3.45, 4.35, 2.3), (-0.2, 0.05, 0.0, -0.0004, 0.0)),
    4: _camera((0.15, 4.35, 2.3), (-0.28, 0.09, 0.0, 0.0, 0.0)),
}


def _view(node: int, index: int, X: np.ndarray, t: float, size: int = 12, sig: int = 1) -> View:
    u, v = CAMERAS[node].project(X[None])[0]
    block = Block(sig, round(u), round(v), size, size)
    return View(node, sig, index, 0, t, t, 0.001, False, (block,), t + 0.3)


def _group(views: list[View], late: bool = False) -> ViewGroup:
    t = round(sum(v.t_est for v in views) / len(views), 6)
    return ViewGroup(views[0].signature, views[0].index, views[0].index * 0.5, t, 0.0, 0.0,
                     tuple(views), late, 1 if late else 0, t + 1.0, "complete")  # fmt: skip


def _observations(views: list[View]) -> list[ViewObservation]:
    return [ViewObservation(v.node_id, (v.blocks[0].x, v.blocks[0].y), v.t_est) for v in views]


@pytest.mark.parametrize("method", METHODS)
def test_a_group_becomes_the_triangulation_of_its_block_centres(method: str) -> None:
    X = np.array([1.9, 2.1, 0.75])
    views = [_view(n, 10, X, 5.0) for n in (1, 2, 3)]
    fusion = Fusion(CAMERAS, method, motion_compensation=False)  # type: ignore[arg-type]
    pose = fusion.on_group(_group(views))
    assert isinstance(pose, PoseEstimated)
    direct = triangulate(_observations(views), CAMERAS, method, motion_compensation=False)  # type: ignore[arg-type]
    assert direct is not None
    assert pose.position == tuple(direct.position)
    assert pose.views == direct.views_used and pose.method == method
    assert np.linalg.norm(np.array(pose.position) - X) < 0.02  # integer pixels
    assert pose.tracked == pose.position  # a track starts at its first measurement
    assert (pose.robot, pose.index, pose.t) == (1, 10, 5.0)


def test_pose_record_has_the_issue_fields_then_the_stream_fields() -> None:
    X = np.array([1.9, 2.1, 0.75])
    pose = Fusion(CAMERAS).on_group(_group([_view(n, 3, X, 1.5) for n in (2, 4)]))
    assert pose is not None
    rec = pose.pose_record()
    assert list(rec) == ["type", "robot", "t", "index", "position", "views", "method",
                         "reproj_rms_px", "tracked",
                         "velocity", "accepted", "latency_s", "revision", "provisional",
                         "covariance"]  # fmt: skip
    assert rec["type"] == "pose" and rec["method"] == "robust" and rec["views"] == [2, 4]
    assert rec["t"] == 1.5 and rec["index"] == 3 and rec["robot"] == 1
    # A track's first measurement: at rest, accepted; the group closed when _group says.
    assert rec["velocity"] == [0.0, 0.0, 0.0] and rec["accepted"] is True
    assert rec["latency_s"] == 1.0 and rec["revision"] == 0  # _group closes it 1 s later
    assert rec["provisional"] is False


def test_motion_compensation_moves_each_view_to_the_group_instant() -> None:
    """A robot at 1 m/s; the nodes sampled index 10 up to 60 ms apart. With the same nodes'
    key frames 9 and 11 known, robust brings every view to the group's instant."""
    p0, vel = np.array([1.2, 1.8, 0.75]), np.array([0.8, 0.6, 0.0])

    def at(t: float) -> np.ndarray:
        return p0 + vel * (t - 5.0)

    offsets = {1: -0.03, 2: 0.0, 3: 0.03, 4: 0.025}
    fusion = Fusion(CAMERAS, "robust")
    paper = Fusion(CAMERAS, "rls")
    for k in (9, 10, 11):
        views = [_view(n, k, at(5.0 + (k - 10) * 0.5 + o), 5.0 + (k - 10) * 0.5 + o, 14)
                 for n, o in offsets.items()]  # fmt: skip
        fusion.observe(views)
        paper.observe(views)
        if k == 10:
            group = _group(views)
    pose, plain = fusion.on_group(group), paper.on_group(group)
    assert pose is not None and plain is not None
    truth = at(group.t)
    err = np.linalg.norm(np.array(pose.position) - truth)
    err_plain = np.linalg.norm(np.array(plain.position) - truth)
    assert fusion.stats.compensated_views == 4
    assert err < 0.015
    assert err < 0.5 * err_plain


def test_a_box_cut_by_the_bottom_border_is_recentred_with_its_width() -> None:
    # A 20 px helmet centred at v = 195 shows rows 185..199: box centre 192, height 14.
    v = View(1, 1, 0, 0, 0.0, 0.0, 0.0, False, (Block(1, 100, 192, 20, 14),), 0.0)
    assert block_pixel(v, SIZE, correct_edges=True) == (100.0, 195.0, 1)
    assert block_pixel(v, SIZE, correct_edges=False) == (100.0, 192.0, 1)
    side = View(1, 1, 0, 0, 0.0, 0.0, 0.0, False, (Block(1, 6, 80, 12, 20),), 0.0)
    assert block_pixel(side, SIZE, correct_edges=True) == (2.0, 80.0, 1)
    inner = View(1, 1, 0, 0, 0.0, 0.0, 0.0, False, (Block(1, 150, 90, 20, 18),), 0.0)
    assert block_pixel(inner, SIZE, correct_edges=True) == (150.0, 90.0, 0)
    corner = View(1, 1, 0, 0, 0.0, 0.0, 0.0, False, (Block(1, 4, 195, 8, 9),), 0.0)
    assert block_pixel(corner, SIZE, correct_edges=True)[2] == 2


def test_a_corner_view_is_left_out_when_two_others_remain() -> None:
    X = np.array([1.9, 2.1, 0.75])
    views = [_view(n, 4, X, 2.0) for n in (1, 2, 3)]
    corner = View(4, 1, 4, 0, 2.0, 2.0, 0.0, False, (Block(1, 3, 196, 6, 7),), 2.3)
    fusion = Fusion(CAMERAS)
    pose = fusion.on_group(_group([*views, corner]))
    assert pose is not None and 4 not in pose.views
    assert fusion.stats.corner_views_dropped == 1


def test_groups_that_cannot_be_fused_are_counted_and_never_raise() -> None:
    X = np.array([1.9, 2.1, 0.75])
    fusion = Fusion({1: CAMERAS[1], 2: CAMERAS[2]})
    assert fusion.on_group(_group([_view(1, 1, X, 0.5)])) is None
    assert fusion.on_group(_group([_view(1, 2, X, 1.0), _view(3, 2, X, 1.0)])) is None
    same = {1: CAMERAS[1], 2: CAMERAS[1]}  # two cameras in one place: parallel rays
    degenerate = Fusion(same)
    assert degenerate.on_group(_group([_view(1, 3, X, 1.5), _view(1, 3, X, 1.5)])) is None
    assert fusion.stats.too_few_views == 2 and fusion.stats.unknown_camera_views == 1
    assert fusion.stats.poses == 0
    with pytest.raises(ValueError, match="unknown method"):
        Fusion(CAMERAS, "best")  # type: ignore[arg-type]


def test_out_of_order_groups_are_tracked_as_if_they_had_come_in_order() -> None:
    rng = np.random.default_rng(3)
    ts = np.arange(20) * 0.5
    xs = [np.array([1.0 + 0.1 * t, 2.0, 0.75]) + rng.normal(0, 0.01, 3) for t in ts]
    cov = np.eye(3) * 1e-4
    order = [0, 1, 2, 4, 3, 5, 6, 9, 7, 8, *range(10, 20)]
    track = _Track(8, 0.5)
    results = {k: track.update(ts[k], k, xs[k], cov) for k in order}
    assert sum(late for _, late in results.values()) == 3  # 3, 7 and 8
    reference = RobotTracker()
    for k in range(20):
        st = reference.update(ts[k], xs[k], cov)
        if k >= 10:  # past the re-filtered window every state is the in-order one
            assert np.allclose(results[k][0].position, st.position, atol=1e-12)
    assert np.allclose(results[19][0].velocity, st.velocity, atol=1e-12)


def test_fusion_is_deterministic() -> None:
    rng = np.random.default_rng(9)
    runs = []
    for _ in range(2):
        fusion = Fusion(CAMERAS)
        out = []
        for k in range(30):
            X = np.array([1.8, 2.2, 0.75]) + rng.normal(0, 0.3, 3) * [1, 1, 0]
            out.append(fusion.on_group(_group([_view(n, k, X, k * 0.5) for n in (1, 2, 3, 4)])))
        runs.append([p.pose_record() if p else None for p in out])
        rng = np.random.default_rng(9)
    assert runs[0] == runs[1]


def test_a_revised_group_replaces_its_first_measurement_in_the_track() -> None:
    cov = np.eye(3) * 1e-4
    xs = [np.array([1.0 + 0.05 * k, 2.0, 0.75]) for k in range(6)]
    revised, reference = _Track(8, 0.5), _Track(8, 0.5)
    for k in range(6):
        if k == 3:
            revised.update(1.5, 3, xs[3] + [0.2, 0.0, 0.0], cov)  # first revision, a bad view
        last, _ = revised.update(0.5 * k, k, xs[k], cov)
        ref, _ = reference.update(0.5 * k, k, xs[k], cov)
    assert len(revised.window) == 6
    assert np.array_equal(last.position, ref.position)


def test_a_measurement_older_than_the_whole_window_does_not_break_the_track() -> None:
    cov = np.eye(3) * 1e-4
    track = _Track(4, 0.5)
    for k in range(1, 8):
        track.update(0.5 * k, k, np.array([0.1 * k, 0.0, 0.75]), cov)
    old, late = track.update(0.0, 0, np.array([0.0, 0.0, 0.75]), cov)
    assert late and not old.accepted
    assert np.array_equal(old.position, track.checkpoint.predict(old.t)[0][:3])


def test_memory_is_bounded_whatever_signatures_arrive() -> None:
    X = np.array([1.9, 2.1, 0.75])
    fusion = Fusion(CAMERAS, max_robots=5, max_tracks=12)
    for sig in range(1, 40):
        views = [_view(n, sig, X, 0.5 * sig, sig=sig) for n in (1, 2)]
        fusion.observe(views)
        assert fusion.on_group(_group(views)) is not None
    assert fusion.sizes() == {"tracks": 12, "robots": 5}


def test_a_failure_inside_the_solver_is_counted_not_raised(monkeypatch: pytest.MonkeyPatch) -> None:
    import gateway.core.fusion as fusion_module

    def broken(*args: object, **kwargs: object) -> None:
        raise np.linalg.LinAlgError("singular matrix")

    monkeypatch.setattr(fusion_module, "triangulate_views", broken)
    X = np.array([1.9, 2.1, 0.75])
    fusion = Fusion(CAMERAS)
    assert fusion.on_group(_group([_view(n, 1, X, 0.5) for n in (1, 2)])) is None
    assert fusion.stats.errors == 1 and fusion.stats.poses == 0


def test_the_now_cast_extrapolates_the_track_and_leaves_it_untouched() -> None:
    # A robot moving at 0.2 m/s along x, seen every half second: the prediction 1 s after
    # its newest pose is that pose's tracked state carried on by its velocity, with a
    # position covariance that has grown; asking for it changes nothing the fusion does next.
    def pose_at(fusion: Fusion, k: int) -> PoseEstimated:
        X = np.array([1.5 + 0.1 * k, 2.1, 0.75])
        pose = fusion.on_group(_group([_view(n, k, X, 0.5 * k) for n in (1, 2, 3)]))
        assert pose is not None
        return pose

    asked, quiet = Fusion(CAMERAS), Fusion(CAMERAS)
    assert asked.predict(1, 1.0) is None  # no track yet
    for k in range(8):
        last = pose_at(asked, k)
        pose_at(quiet, k)
    pred = asked.predict(1, last.t + 1.0)
    assert pred is not None and asked.predict(2, last.t) is None
    assert pred.t == last.t + 1.0 and pred.t_measured == last.t
    assert last.tracked is not None and last.velocity is not None
    expected = np.array(last.tracked) + np.array(last.velocity) * 1.0
    assert np.allclose(pred.position, expected, atol=1e-9)
    assert pred.velocity == last.velocity
    assert abs(pred.velocity[0] - 0.2) < 0.05  # the track did learn the motion
    at_pose = asked.predict(1, last.t)
    assert at_pose is not None and np.allclose(at_pose.position, last.tracked, atol=1e-12)
    assert np.trace(np.array(pred.covariance)) > np.trace(np.array(at_pose.covariance))
    before = asked.predict(1, last.t - 5.0)  # no back-prediction: the newest state
    assert before is not None and before.t == last.t and before.position == at_pose.position
    assert pose_at(asked, 8) == pose_at(quiet, 8)
