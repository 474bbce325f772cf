"""The thesis grid world: deterministic, the thesis' density, measurements consistent with truth."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from gateway.emulator.grid_world import generate_grid


def test_same_seed_same_world() -> None:
    a, b = generate_grid(7), generate_grid(7)
    assert a.measurements() == b.measurements()
    assert generate_grid(8).measurements() != a.measurements()


def test_ranges_are_exactly_the_pairs_within_radio_range() -> None:
    w = generate_grid(3, n=30)
    pairs = cKDTree(w.truth.positions).query_pairs(1.95, output_type="ndarray")
    expected = {(int(a) + 1, int(b) + 1) for a, b in pairs}
    got = {(int(r[0]), int(r[1])) for r in w.ranges}
    assert got == expected
    # Average degree about 8 on 10 x 10 (thesis 4.1: 8.14), a bit more on 30 x 30 (fewer borders).
    assert 7.5 < 2 * len(got) / 900 < 10.0


def test_noise_free_vision_reproduces_truth() -> None:
    w = generate_grid(
        5, ranging_error=0.0, vision_range_error=0.0, vision_bearing_error=0.0, compass_error=0.0
    )
    p, h = w.truth.positions, w.truth.headings
    for k, seen in w.vision.items():
        i = k - 1
        pts = p[i] + seen[:, :1] * np.column_stack(
            [np.cos(h[i] + seen[:, 1]), np.sin(h[i] + seen[:, 1])]
        )
        d, _ = cKDTree(p).query(pts)
        assert d.max() < 1e-9
        assert len(seen) == int((np.linalg.norm(p - p[i], axis=1) < 3.1).sum()) - 1
    for i, j, dist in w.ranges:
        assert math.isclose(
            dist, float(np.linalg.norm(p[int(i) - 1] - p[int(j) - 1])), rel_tol=1e-12
        )
    assert w.measurements()["compass"]["1"] == float((h[0] + math.pi) % (2 * math.pi) - math.pi)


def test_field_of_view_limits_what_is_seen() -> None:
    w = generate_grid(2, field_of_view=math.radians(75.0), vision_bearing_error=0.0)
    for seen in w.vision.values():
        assert np.all(np.abs(seen[:, 1]) <= math.radians(37.5) + 1e-9)
    full = generate_grid(2)
    assert sum(len(s) for s in w.vision.values()) < sum(len(s) for s in full.vision.values()) / 3
