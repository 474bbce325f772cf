"""The emulator's own PIXY camera (against OpenCV), blobs, trajectories and radio links."""

from __future__ import annotations

import math
import random

import cv2
import numpy as np
import pytest

from gateway.emulator import radio
from gateway.emulator.camera import BlobModel, CameraModel, detect
from gateway.emulator.scenarios import build, scenario
from gateway.emulator.world import Trajectory

KC = (-0.28, 0.09, 0.0006, -0.0004, 0.01)


def _camera() -> CameraModel:
    return CameraModel.pixy((0.15, 0.15, 2.3), (2.4, 3.0, 1.2), 60.0, KC, (3.0, -2.0))


def test_projection_equals_opencv_project_points_with_the_same_distortion() -> None:
    cam = _camera()
    rng = np.random.default_rng(4)
    pts = np.column_stack(
        [rng.uniform(0.5, 3.5, 200), rng.uniform(0.5, 4.4, 200), rng.uniform(0.0, 1.8, 200)]
    )
    R = np.array(cam.rotation)
    rvec, _ = cv2.Rodrigues(R)
    tvec = -R @ np.array(cam.position)
    K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
    ref, _ = cv2.projectPoints(pts, rvec, tvec, K, np.array(KC))
    ours = np.array([cam.project(tuple(p)) for p in pts])
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-6)


def test_camera_looks_at_its_target_and_sees_the_room_centre_near_the_image_centre() -> None:
    cam = CameraModel.pixy((0.15, 0.15, 2.3), (1.8, 2.25, 1.2), 60.0)
    u, v = cam.project((1.8, 2.25, 1.2))  # type: ignore[misc]
    assert (u, v) == pytest.approx((160.0, 100.0), abs=1e-9)
    assert cam.fx == pytest.approx(160.0 / math.tan(math.radians(30.0)))


def test_blob_is_the_helmet_box_with_noise_cut_at_the_edge_and_lost_when_small() -> None:
    cam = CameraModel.pixy((0.0, 0.0, 2.0), (3.0, 0.0, 2.0), 60.0)
    quiet = BlobModel(centroid_noise_px=0.0, size_noise_px=0.0, min_blob_height=3)
    rng = random.Random(1)
    (b,) = detect(cam, [(1, (3.0, 0.0, 2.0), 0.13)], quiet, rng)
    box = cam.sphere_box((3.0, 0.0, 2.0), 0.13)
    assert box is not None
    assert (b.x, b.y) == (160, 100)
    assert b.height == round(box[3] - box[1])
    # at the right edge of the image only the part inside is reported
    edge = 3.0 * math.tan(math.radians(30.0))
    (cut,) = detect(cam, [(1, (3.0, -edge, 2.0), 0.13)], quiet, rng)
    assert cut.x + cut.width / 2 <= 320 and cut.width < b.width
    # far away the blob is under min_blob_height and lost
    assert detect(cam, [(1, (7.9, 0.0, 2.0), 0.01)], quiet, rng) == []


def test_a_helmet_behind_a_nearer_one_is_hidden() -> None:
    cam = CameraModel.pixy((0.0, 0.0, 2.0), (3.0, 0.0, 2.0), 60.0)
    model = BlobModel(centroid_noise_px=0.0, size_noise_px=0.0)
    blobs = detect(
        cam, [(1, (2.0, 0.0, 2.0), 0.13), (2, (3.5, 0.0, 2.0), 0.13)], model, random.Random(0)
    )
    assert [b.signature for b in blobs] == [1]
    apart = detect(
        cam, [(1, (2.0, 0.5, 2.0), 0.13), (2, (3.5, -0.5, 2.0), 0.13)], model, random.Random(0)
    )
    assert sorted(b.signature for b in apart) == [1, 2]


@pytest.mark.parametrize(
    ("kind", "length"), [("circle", 2 * math.pi), ("cross", 8.0), ("square", 8.0), ("still", 0.0)]
)
def test_trajectories_are_closed_paths_walked_at_constant_speed(kind: str, length: float) -> None:
    t = Trajectory(kind, (1.8, 2.25), 1.0, 0.25)
    assert t.length == pytest.approx(length)
    if length:
        lap = length / 0.25
        assert t.xy(0.0) == pytest.approx(t.xy(lap))
        a, b = t.xy(1.0), t.xy(1.4)
        walked = 0.1  # 0.4 s at 0.25 m/s, on the first straight piece or along the arc
        chord = 2.0 * math.sin(walked / 2.0) if kind == "circle" else walked
        assert math.dist(a, b) == pytest.approx(chord, abs=1e-9)
    with pytest.raises(ValueError, match="unknown trajectory"):
        Trajectory("zigzag", (0.0, 0.0), 1.0, 1.0)


def test_circle_stays_on_its_radius() -> None:
    t = Trajectory("circle", (1.8, 2.25), 1.0, 0.25)
    for s in np.linspace(0.0, 30.0, 17):
        assert math.dist(t.xy(float(s)), (1.8, 2.25)) == pytest.approx(1.0)


def test_a_lost_ack_delivers_the_packet_twice() -> None:
    link = radio.Link(loss=0.0, ack_loss=1.0, mac_retries=3, jitter_ms=0.0)
    o = radio.unicast(link, 0, 72, random.Random(0))
    # every ACK is lost: each of the 4 attempts arrives, the last one counts as success
    assert len(o.deliveries) == 4 and o.success and o.retries == 3


def test_an_offline_link_delivers_nothing_and_fails_after_all_retries() -> None:
    link = radio.Link(loss=0.0, ack_loss=0.0, offline=[(0, 10**9)])
    o = radio.unicast(link, 1000, 72, random.Random(0))
    assert (o.deliveries, o.success, o.retries) == ((), False, link.mac_retries)


def test_latency_is_airtime_plus_hop_latency() -> None:
    link = radio.Link(loss=0.0, ack_loss=0.0, latency_ms=2.0, jitter_ms=0.0, hops=2)
    o = radio.unicast(link, 0, 72, random.Random(0))
    assert o.deliveries == (2 * radio.airtime_us(72) + 2 * 2000,)
    assert radio.airtime_us(72) == (72 + radio.MAC_OVERHEAD_BYTES) * 8 * 4  # 250 kbit/s


def test_bursts_take_their_share_of_time_and_lose_whole_packets() -> None:
    link = radio.Link(loss=0.0, burst_loss=1.0, burst_fraction=0.3, burst_mean_ms=400.0)
    rng = random.Random(2)
    bad = sum(link._loss_at(t, rng) == 1.0 for t in range(0, 600_000_000, 10_000))
    assert bad / 60_000 == pytest.approx(0.3, abs=0.05)


def test_scenario_links_and_clocks_come_from_the_seed() -> None:
    a, b, c = (build(scenario("paper-room1"), s) for s in (1, 1, 2))
    assert [n.clock for n in a.nodes] == [n.clock for n in b.nodes]
    assert [n.clock for n in a.nodes] != [n.clock for n in c.nodes]
    assert all(0.02 <= a.up_links[n.node_id].loss <= 0.08 for n in a.nodes)
