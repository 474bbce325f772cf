"""Node markers in the emulated rooms (`--set markers=true`, SPEC.md 5.5).

Every camera node carries a marker sphere below its camera; the emulated nodes see the other
nodes' markers through their own cameras, keep them out of their DetectionReports, and send
VisionReports the way the firmware does (range from the blob's height, bearing from its x).
"""

from __future__ import annotations

import itertools
import math

from gateway.emulator.camera import CameraModel
from gateway.emulator.fast import run_fast
from gateway.emulator.scenarios import build, scenario
from protocol import layout as L
from protocol import messages as M
from protocol import xbee as X

SEED = 3
DURATION_S = 40.0


class _Rx:
    def __init__(self) -> None:
        self.records: list[tuple[str, int, bytes]] = []

    def write(
        self, direction: str, data: bytes, mono_ns: int | None = None, wall_ns: int | None = None
    ) -> None:
        assert mono_ns is not None
        self.records.append((direction, mono_ns, data))


def _messages() -> list[tuple[int, M.Message]]:
    rx = _Rx()
    run_fast(scenario("paper-room1", markers=True), SEED, DURATION_S, capture=rx)
    dec = X.FrameDecoder(2)
    out: list[tuple[int, M.Message]] = []
    for direction, t_ns, data in rx.records:
        if direction != "rx":
            continue
        for f in dec.feed(data):
            if isinstance(f, X.ReceivePacket):
                out.append((t_ns, M.decode(f.data)))
    return out


def test_markers_are_placed_below_every_other_camera() -> None:
    world = build(scenario("paper-room1", markers=True), SEED)
    cams = {n.node_id: n.camera for n in world.nodes if n.camera is not None}
    for n in world.nodes:
        assert n.camera is not None
        assert n.focal_dpx == round(n.camera.fx * 10)
        want = [
            (c.position[0], c.position[1], c.position[2] - 0.5)
            for i, c in sorted(cams.items())
            if i != n.node_id
        ]
        assert list(n.markers) == want
    assert all(not n.markers for n in build(scenario("paper-room1"), SEED).nodes)


def test_vision_reports_range_and_bear_the_markers_the_cameras_see() -> None:
    world = build(scenario("paper-room1", markers=True), SEED)
    cams: dict[int, CameraModel] = {n.node_id: n.camera for n in world.nodes if n.camera}
    markers = {n.node_id: n.markers for n in world.nodes}
    msgs = _messages()
    vision = [(t, m) for t, m in msgs if isinstance(m, M.VisionReport)]
    assert {m.node_id for _, m in vision} == set(cams)
    for _, v in vision:
        cam = cams[v.node_id]
        assert v.entries and len(v.entries) <= L.MARKERS_PER_FRAME
        for e in v.entries:
            # the marker it is: the one whose image column gives this bearing
            seen = []
            for m in markers[v.node_id]:
                uv = cam.project(m)
                if uv is None or not 0 <= uv[0] < cam.width or not 0 <= uv[1] < cam.height:
                    continue
                bearing = math.atan2(160 - uv[0], cam.fx)
                seen.append((abs(bearing - e.bearing / L.ANGLE_SCALE), m))
            err, m = min(seen)
            assert err < 0.01  # rad: integer centroids and 0.5 px noise at f = 277 px
            # Heights are whole pixels (a 5 px marker is +-20 % in range): the range must be the
            # true one up to a pixel and a half of blob height (box quantisation and noise).
            size = cam.fx * L.MARKER_DIAMETER_MM / 1000
            h_true = size / math.dist(cam.position, m)
            h_seen = size / (e.range_mm / 1000)
            assert abs(h_seen - h_true) < 1.5, (h_seen, h_true)


def test_vision_reports_come_at_most_every_period_and_markers_stay_out_of_detections() -> None:
    msgs = _messages()
    by_node: dict[int, list[int]] = {}
    for t, m in msgs:
        if isinstance(m, M.VisionReport):
            by_node.setdefault(m.node_id, []).append(t)
        if isinstance(m, M.DetectionReport):
            for kf in m.key_frames:
                assert all(b.signature != L.MARKER_SIGNATURE for b in kf.blocks)
    for times in by_node.values():
        assert len(times) >= 3
        # node-local 10 s; resonators are off by tenths of a percent
        assert all(b - a > 0.99 * L.VISION_PERIOD_MS * 1e6 for a, b in itertools.pairwise(times))
