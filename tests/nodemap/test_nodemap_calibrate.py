"""Both calibration methods on the thesis grid, scored against the grid world's truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gateway.calibration.nodemap import calibrate_nodes
from gateway.calibration.nodemap.idmap import classical_mds
from gateway.calibration.nodemap.metrics import score_map
from gateway.emulator.grid_world import generate_grid


def test_classical_mds_recovers_exact_distances() -> None:
    pts = np.random.default_rng(0).normal(size=(12, 2))
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    xy = classical_mds(d)
    assert np.allclose(np.linalg.norm(xy[:, None] - xy[None], axis=2), d, atol=1e-9)


@pytest.mark.parametrize("seed", [1, 4])
def test_ours_at_ten_percent_is_exact_to_the_thesis_standard(seed: int) -> None:
    w = generate_grid(seed, placement_error=0.10)
    nm = calibrate_nodes(w.measurements(), method="ours")
    s = score_map(nm.positions, nm.headings, w.truth.positions, w.truth.headings, 1.0)
    assert s.map_correct
    assert s.mse_r2 < 0.002
    assert s.heading_median_deg < 1.0
    assert nm.frame == "relative"


def test_ours_base_map_is_confirmed_by_its_neighbours() -> None:
    # Seed 7 at 5 %: the corner node's map (lowest id) is mirrored (a reflection fits truth),
    # which no range can tell; taken as base, 100 % of the nodes ended wrong.
    w = generate_grid(7, placement_error=0.05)
    nm = calibrate_nodes(w.measurements())
    s = score_map(nm.positions, nm.headings, w.truth.positions, w.truth.headings, 1.0)
    assert s.map_correct and s.mse_r2 < 0.002 and s.heading_median_deg < 1.0


def test_ours_at_thirty_percent_still_correct() -> None:
    w = generate_grid(2, placement_error=0.30)
    nm = calibrate_nodes(w.measurements())
    s = score_map(nm.positions, nm.headings, w.truth.positions, w.truth.headings, 1.0)
    assert s.map_correct and s.mse_r2 < 0.005


# Seeds 0 and 11 at 5 %: every node wrong before merging kept to nodes in the global map.
@pytest.mark.slow
@pytest.mark.parametrize(
    ("seed", "error"), [(0, 0.05), (11, 0.05), (0, 0.10), (3, 0.10), (1, 0.20)]
)
def test_thesis_method_global_map(seed: int, error: float) -> None:
    w = generate_grid(seed, placement_error=error)
    nm = calibrate_nodes(w.measurements(), method="thesis")
    s = score_map(nm.positions, nm.headings, w.truth.positions, w.truth.headings, 1.0)
    assert s.share_placed == 1.0
    # Every ID lands on its own grid place.
    assert s.map_correct
    # Same order as the thesis' Table 7 (0.031 at 10 %, 0.046 at 20 %).
    assert 0.002 < s.mse_r2 < 0.1


def test_ours_places_a_node_with_two_radio_neighbours_by_vision() -> None:
    # Seed 1 at 30 %: node 92 has only two radio neighbours, too few to multilaterate; the
    # blobs its neighbours see and the map does not explain put it in place.
    w = generate_grid(1, placement_error=0.30)
    assert sum(92 in (int(r[0]), int(r[1])) for r in w.ranges) == 2
    nm = calibrate_nodes(w.measurements())
    s = score_map(nm.positions, nm.headings, w.truth.positions, w.truth.headings, 1.0)
    assert s.map_correct and s.share_placed == 1.0


@pytest.mark.slow
def test_ours_on_a_thousand_nodes() -> None:
    w = generate_grid(4, n=32, placement_error=0.10)
    nm = calibrate_nodes(w.measurements())
    s = score_map(nm.positions, nm.headings, w.truth.positions, w.truth.headings, 1.0)
    assert s.map_correct and s.mse_r2 < 0.002 and s.heading_median_deg < 1.0
    assert nm.good.mean() > 0.99


def test_anchors_give_world_frame_and_compass_is_fused(tmp_path: Path) -> None:
    w = generate_grid(3, n=8, placement_error=0.10, anchors=4, compass_error=math.radians(2.0))
    f = tmp_path / "MEAS.json"
    f.write_text(json.dumps(w.measurements()))
    nm = calibrate_nodes(f)
    assert nm.frame == "world"
    err = np.linalg.norm(nm.positions - w.truth.positions, axis=1)
    assert err.max() < 0.1
    herr = np.abs((nm.headings - w.truth.headings + math.pi) % (2 * math.pi) - math.pi)
    assert np.degrees(np.median(herr)) < 1.0
    out = tmp_path / "NODEMAP.json"
    nm.write(out)
    doc = json.loads(out.read_text())
    assert doc["frame"] == "world" and len(doc["nodes"]) == 64
    first = doc["nodes"][0]
    assert set(first) == {"id", "position", "heading", "good", "residual_m"}
    assert first["id"] == 1 and len(first["position"]) == 2


def test_unknown_method_is_rejected() -> None:
    with pytest.raises(ValueError, match="unknown method 'best'"):
        calibrate_nodes({"nodes": [1], "ranges": []}, method="best")
