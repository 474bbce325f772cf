"""Hard rooms: each effect does what docs/emulator.md says, and switching effects on changes no
other random draw (the kind scenarios keep their bytes: the other tests of this directory)."""

from __future__ import annotations

import dataclasses
import math
import random
from collections.abc import Iterable

import pytest

from gateway.emulator.camera import (
    BlobModel,
    CameraEffects,
    CameraModel,
    _cut,
    detect,
    fresnel_reflectance,
)
from gateway.emulator.clock import NodeClock
from gateway.emulator.radio import Link
from gateway.emulator.scenarios import build, parse_override, scenario
from gateway.emulator.stats import group_stats

QUIET = BlobModel(centroid_noise_px=0.0, size_noise_px=0.0, min_blob_height=3)


def test_warm_up_clock_inverts_and_drifts_by_the_integral_of_its_rate() -> None:
    c = NodeClock(250_000, -3000.0, 0, warm_ppm=200.0, warm_tau_us=300e6)
    for ms in (0.5, 10.0, 5_000.0, 250_000.0, 3_600_000.0):
        t = c.true_us_at_local_ms(ms)
        assert c.local_us(t) == pytest.approx(ms * 1000.0, abs=1e-3)
    # after many time constants the rate is rate + warm: 1 s of true time, 1 - 0.0028 s local
    t0 = 250_000 + 3_000_000_000
    assert c.local_us(t0 + 1_000_000) - c.local_us(t0) == pytest.approx(1e6 * (1 - 2800e-6), 1e-6)
    # without warm-up: the linear formulas exactly
    lin = NodeClock(250_000, -3000.0, 0)
    assert lin.local_us(1_250_000) == (1_000_000) * (1.0 + -3000.0 * 1e-6)


def test_hard_resonators_stay_within_tolerance_and_shift_no_other_draw() -> None:
    kind = build(scenario("paper-room1"), 3)
    hard = build(scenario("paper-room1", clock_tolerance_pct=0.5, clock_warm_ppm=100.0), 3)
    for a, b in zip(kind.nodes, hard.nodes, strict=True):
        assert abs(b.clock.rate_ppm) <= 5000.0
        assert abs(b.clock.warm_ppm) == 100.0
        assert a.clock.rate_ppm != b.clock.rate_ppm
        assert (a.clock.boot_us, a.join_us, a.pixy_phase_us, a.pixy_rate_ppm) == (
            b.clock.boot_us,
            b.join_us,
            b.pixy_phase_us,
            b.pixy_rate_ppm,
        )
        assert a.camera == b.camera
    for n in kind.up_links:
        assert kind.up_links[n].loss == hard.up_links[n].loss


def test_outages_take_their_share_of_time_and_lose_retries() -> None:
    link = Link(outage_fraction=0.2, outage_mean_ms=8000.0, outage_rng=random.Random(7))
    on = sum(link.in_outage(t * 100_000) for t in range(200_000))  # 20,000 s in 0.1 s steps
    assert 0.15 < on / 200_000 < 0.25
    off = Link()
    assert not any(off.in_outage(t * 1_000_000) for t in range(100))


def test_fresnel_reflectance_of_glass_like_floor() -> None:
    assert fresnel_reflectance(1.0, 1.5) == pytest.approx(0.04, abs=1e-9)
    assert fresnel_reflectance(0.0, 1.5) == pytest.approx(1.0)
    assert fresnel_reflectance(math.cos(math.radians(60)), 1.5) == pytest.approx(0.089, abs=0.002)


def _xyz(coordinates: Iterable[float]) -> tuple[float, float, float]:
    """The world point (m) of three coordinates."""
    x, y, z = coordinates
    return x, y, z


def _camera() -> CameraModel:
    return CameraModel.pixy((0.0, 0.0, 2.3), (2.5, 2.5, 0.75))


def test_partial_occlusion_cuts_the_covered_side_and_moves_the_centroid() -> None:
    assert _cut((10, 10, 30, 30), (25, 0, 40, 40)) == (10, 10, 25, 30)
    assert _cut((10, 10, 30, 30), (0, 5, 40, 15)) == (10, 15, 30, 30)
    assert _cut((10, 10, 30, 30), (15, 15, 20, 20)) == (10, 10, 30, 30)  # inside: no change
    cam = _camera()
    far = (2.4, 2.6, 0.75)
    box_far = cam.sphere_box(far, 0.13)
    assert box_far is not None
    right = cam.rotation[0]  # the image's u direction in the world
    mid = _xyz(cam.position[k] + 0.5 * (far[k] - cam.position[k]) for k in range(3))
    near = mid
    for step in range(1, 60):
        cand = _xyz(mid[k] + 0.004 * step * right[k] for k in range(3))
        nb = cam.sphere_box(cand, 0.13)
        assert nb is not None
        ov = (min(nb[2], box_far[2]) - max(nb[0], box_far[0])) / (box_far[2] - box_far[0])
        if 0.1 < ov < 0.4 and nb[1] <= box_far[1] and nb[3] >= box_far[3]:
            near = cand
            break
    assert near != mid
    helmets = [(1, far, 0.13), (2, near, 0.13)]
    plain = detect(cam, helmets, QUIET, random.Random(1))
    fx = CameraEffects(random.Random(1), partial_occlusion=True)
    cut = detect(cam, helmets, QUIET, random.Random(1), fx, 0)
    a = next(b for b in plain if b.signature == 1)
    b = next(b for b in cut if b.signature == 1)
    assert b.width < a.width and b.x != a.x


def test_reflection_and_decoy_add_blocks_of_the_helmets_colour() -> None:
    cam = _camera()
    helmet = [(1, (3.0, 3.0, 0.75), 0.13)]
    fx = CameraEffects(random.Random(2), floor_index=1.5, reflection_min=0.0)
    blobs = detect(cam, helmet, QUIET, random.Random(2), fx, 0)
    assert [b.signature for b in blobs] == [1, 1]
    assert blobs[1].y > blobs[0].y  # the mirror image lies lower in the image
    dim = dataclasses.replace(fx, reflection_min=0.5)  # a floor that reflects too little
    assert len(detect(cam, helmet, QUIET, random.Random(2), dim, 0)) == 1
    fx_decoy = CameraEffects(random.Random(2), decoys=((1, (3.0, 1.0, 0.3), 0.12),))
    assert len(detect(cam, helmet, QUIET, random.Random(2), fx_decoy, 0)) == 2


def test_lighting_episodes_take_their_share_and_shrink_the_blob() -> None:
    fx = CameraEffects(random.Random(3), lighting_loss=0.3, lighting_episode_ms=800.0)
    share = sum(fx.in_lighting_episode(t * 20_000) for t in range(500_000)) / 500_000
    assert 0.27 < share < 0.33
    cam = _camera()
    helmet = [(1, (2.0, 2.2, 0.75), 0.13)]
    full = detect(cam, helmet, QUIET, random.Random(4))[0]
    always = CameraEffects(random.Random(3), lighting_loss=1.0)
    lit = detect(cam, helmet, QUIET, random.Random(4), always, 0)
    assert not lit or lit[0].height <= round(0.8 * full.height) + 1


def test_hard_presets_and_overrides() -> None:
    w = build(scenario("paper-room1-hard"), 0)
    assert w.robots[0].trajectory.kind == "cross"
    assert (w.robots[0].trajectory.size, w.robots[0].trajectory.size_y) == (1.5, 1.95)
    assert all(n.effects is not None for n in w.nodes)
    assert parse_override("lighting_loss=0.1,0.2") == ("lighting_loss", (0.1, 0.2))
    assert parse_override("same_signature=true") == ("same_signature", True)
    two = build(scenario("paper-room1-hard", robots=2, same_signature=True), 0)
    assert [r.signature for r in two.robots] == [1, 1]
    with pytest.raises(ValueError, match="cross_arms"):
        build(scenario("paper-room1", cross_arms=(1.0,)), 0)
    assert build(scenario("paper-room1"), 0).nodes[0].effects is None


def test_paper_room1_hard_under_coarse_sync() -> None:
    """What docs/emulator.md reports for paper-room1-hard (seed 0, 600 s): the claimed t^u
    stays under SPEC.md 5.3's bound while the true sampling instants spread past 100 ms, and
    the per-camera detection shares (25 px of the 640 x 400 frame) lie in Table 2's range."""
    s = group_stats(scenario("paper-room1-hard"), seed=0, duration_s=600.0)
    assert s["t_u_max_ms"] < 25
    assert s["true_spread_max_ms"] >= 100.0
    assert s["true_spread_over_20ms"] > 0.2
    shares = s["table2_12.5px"]
    assert all(0.2632 <= v <= 0.9955 for v in shares.values()), shares
    assert min(shares.values()) < 0.85  # the lighting of camera 1 shows
