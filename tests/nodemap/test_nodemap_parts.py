"""The parts of the node map against ground truth: ID maps, association, growth, recovery."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gateway.calibration.nodemap import parse_measurements
from gateway.calibration.nodemap.association import associate_anchored, associate_thesis
from gateway.calibration.nodemap.idmap import RangeGraph, build_id_map
from gateway.calibration.nodemap.measurements import Measurements
from gateway.calibration.nodemap.merge import choose_base, fit_transform, merge_maps
from gateway.calibration.nodemap.nodemap import build_local_maps, estimate_unit
from gateway.calibration.nodemap.ours import grow_map, place_by_vision
from gateway.calibration.nodemap.validation import validate_procrustes
from gateway.calibration.nodemap.visionmap import rotation, vision_map
from gateway.emulator.grid_world import GridWorld, generate_grid


def _world(
    seed: int, error: float = 0.10, n: int = 10
) -> tuple[GridWorld, Measurements, RangeGraph]:
    w = generate_grid(seed, n=n, placement_error=error)
    meas = parse_measurements(w.measurements())
    graph = RangeGraph.from_measurements(meas)
    return w, meas, graph


def test_id_map_uses_the_ranges_between_two_hop_neighbours() -> None:
    w, _, graph = _world(0)
    p = w.truth.positions
    k = 44  # an interior node
    idm = build_id_map(graph, k, refine=False)
    hop1 = set(graph.neighbours(k).tolist())
    hop2 = [i for i, m in enumerate(idm.members) if int(m) not in hop1 and int(m) != k]
    # Some pair of two 2-hop members is measured, and its distance is the measured range.
    pairs = [(a, b) for a in hop2 for b in hop2 if a < b and idm.measured[a, b]]
    assert pairs
    a, b = pairs[0]
    got = float(idm.dist[a, b])
    row = [
        r for r in w.ranges if {int(r[0]), int(r[1])} == {idm.members[a] + 1, idm.members[b] + 1}
    ]
    assert math.isclose(got, float(row[0][2]), rel_tol=1e-12)
    # Classical MDS of that matrix is within a few hundredths of r^2 of truth (thesis Table 2:
    # 0.0176 at radio 2 r), up to a similarity with reflection.
    true = p[idm.members]
    t = fit_transform(idm.xy, true, scale=True, reflection=True)
    assert float(((t.apply(idm.xy) - true) ** 2).sum(axis=1).mean()) < 0.02


def _associations(seed: int, k: int) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Thesis and anchored associations of node k's blobs (as node indices, -1 = none) for its
    ID map as built and for the ID map rotated, mirrored and shifted; and the true indices."""
    w, meas, graph = _world(seed)
    p, h = w.truth.positions, w.truth.headings
    unit = estimate_unit(meas, graph)
    idm = build_id_map(graph, k, refine=True)
    vis = vision_map(meas.vision[k])
    truth = np.argmin(
        np.linalg.norm((p[k] + vis @ rotation(h[k]).T)[:, None] - p[None], axis=2), axis=1
    )
    thesis: list[np.ndarray] = []
    anchored: list[np.ndarray] = []
    for mirror in (1.0, -1.0):
        xy = (idm.xy * np.array([1.0, mirror])) @ rotation(1.0).T + 5.0
        for out, f in ((thesis, associate_thesis), (anchored, associate_anchored)):
            got = f(xy, vis, 0, unit)
            out.append(np.where(got >= 0, idm.members[np.maximum(got, 0)], -1))
    return thesis, anchored, truth


def test_associations_undo_rotation_and_reflection_of_the_id_map() -> None:
    for k in (24, 46, 57):
        thesis, anchored, truth = _associations(2, k)
        for got in thesis + anchored:
            hit = got >= 0
            assert hit.mean() > 0.8
            assert np.array_equal(got[hit], truth[hit])


def test_thesis_association_can_be_mirrored_by_the_grid_symmetry() -> None:
    # Node 33 of seed 2: the reflected ID map fits the vision map of a near-regular grid
    # better than the right one (thesis 4.2.2); the thesis' search returns the mirrored IDs
    # whichever way the ID map came out of MDS, the anchored one the right IDs.
    thesis, anchored, truth = _associations(2, 33)
    assert np.array_equal(thesis[0], thesis[1])
    hit = thesis[0] >= 0
    assert (thesis[0][hit] != truth[hit]).mean() > 0.5
    for got in anchored:
        hit = got >= 0
        assert hit.mean() > 0.9 and np.array_equal(got[hit], truth[hit])


@pytest.mark.slow
def test_growth_is_locally_consistent_before_any_adjustment() -> None:
    w, meas, graph = _world(5, n=24)
    unit = estimate_unit(meas, graph)
    pos, head, base = grow_map(meas, graph, unit, gate=0.3 * unit)
    assert base is not None
    placed = np.all(np.isfinite(pos), axis=1)
    assert placed.mean() > 0.98
    # Each merged node's 3 r neighbourhood matches truth up to a rigid motion.
    p = w.truth.positions
    for k in np.flatnonzero(np.isfinite(head))[::5]:
        near = np.flatnonzero(placed & (np.linalg.norm(p - p[k], axis=1) < 3.0))
        t = fit_transform(pos[near], p[near], scale=False, reflection=False)
        assert np.linalg.norm(t.apply(pos[near]) - p[near], axis=1).max() < 0.3


def test_place_by_vision_uses_blobs_the_map_does_not_explain() -> None:
    w, meas, graph = _world(1, error=0.30)
    p, h = w.truth.positions, w.truth.headings
    pos = p.copy()
    pos[91] = np.nan  # two radio neighbours only
    assert len(graph.neighbours(91)) == 2
    head = h.copy()
    head[91] = np.nan
    out = place_by_vision(meas, graph, pos, head, estimate_unit(meas, graph))
    assert np.linalg.norm(out[91] - p[91]) < 0.1
    assert np.array_equal(out[np.arange(100) != 91], pos[np.arange(100) != 91])
    # Without any oriented observer nothing is invented.
    none = place_by_vision(meas, graph, pos, np.full(100, np.nan), 1.0)
    assert not np.isfinite(none[91]).any()


@pytest.mark.slow
def test_thesis_merge_takes_only_maps_of_nodes_already_in_the_global_map() -> None:
    # Thesis 3.3 step 1: the next map is a *neighbouring* node's, one the partial global map
    # already holds. Seed 0 at 5 %: the far node 52 shares only 3 (nearly collinear, on a grid
    # line) IDs with the base map and has the most unknown IDs; merged first through a
    # reflection, it put 63 % of the nodes at wrong places.
    _, meas, graph = _world(0, error=0.05)
    unit = estimate_unit(meas, graph)
    maps = build_local_maps(meas, graph, associate_thesis, unit, refine=True)
    good = validate_procrustes(maps, graph, threshold=unit**2)
    base = choose_base(good, [graph.neighbours(k) for k in range(meas.n)])
    assert base is not None
    merged = merge_maps(maps, good, base, scale=False, reflection=True)
    assert len(merged.order) >= 5
    base_map = maps[base]
    assert base_map is not None
    held = set(base_map.ids.tolist())
    for k in merged.order[1:]:
        assert k in held
        local = maps[k]
        assert local is not None
        held |= set(local.ids.tolist())
