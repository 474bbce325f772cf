"""The Tables 2-3 local-map measure: a mirrored association is a wrong map, not a match."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.calibration.nodemap.metrics import score_local_map


def _grid() -> np.ndarray:
    return np.array([[x, y] for x in range(4) for y in range(3)], dtype=np.float64)


def test_rotated_and_shifted_map_is_right() -> None:
    truth = _grid()
    a = np.radians(37.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    s = score_local_map(truth @ rot.T + [5.0, -2.0], truth, 1.0)
    assert s.mse_r2 == pytest.approx(0.0, abs=1e-18)
    assert s.share_correct == 1.0 and not s.mirrored


def test_mirrored_map_scores_low_without_reflection_but_matches_with_it() -> None:
    truth = _grid()
    mirrored = truth * [-1.0, 1.0]  # every ID at its mirror place about x = 0
    s = score_local_map(mirrored, truth, 1.0)
    assert s.mirrored
    assert s.mse_reflect_r2 == pytest.approx(0.0, abs=1e-18)
    assert s.mse_r2 > 0.5
    assert s.share_correct < 0.5


def test_one_wrong_id_counts_once() -> None:
    truth = _grid()
    xy = truth.copy()
    xy[[0, 11]] = xy[[11, 0]]  # two IDs swapped across the map
    s = score_local_map(xy, truth, 1.0)
    assert s.share_correct == pytest.approx(10 / 12)


def test_bad_shapes_are_one_clear_error() -> None:
    with pytest.raises(ValueError, match="K >= 3"):
        score_local_map(np.zeros((2, 2)), np.zeros((2, 2)), 1.0)
