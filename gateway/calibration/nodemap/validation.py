"""Local map validation: which nodes can trust their local map.

`validate_procrustes` is the thesis' rule (3.2): a node compares its local map with each radio
neighbour's on their common IDs by Procrustes (rotation, reflection, scaling, translation) and
is good when the mean squared error is below a threshold (1 r; the thesis writes "1r units"
and compares squared errors with it, so the threshold is in r^2). Every neighbour with at
least three common IDs must agree (the worst MSE decides; the thesis compares "the node and its
neighbor" without saying how several neighbours combine).

`prune_by_ranges` is ours: a local map puts IDs at metric positions (the vision map), so every
range measured between two of its members must match the distance between their positions.
An ID whose positions disagree with most of its measured ranges was associated to the wrong
blob and is removed; a map that loses too much, or keeps fewer than three IDs, is bad. This
checks each map against independent measurements rather than against other maps built the
same way.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from gateway.calibration.nodemap.idmap import RangeGraph
from gateway.calibration.nodemap.merge import LocalMap, fit_transform

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def procrustes_mse(a: FloatArray, b: FloatArray) -> float:
    """Mean squared residual of b (K, 2) fitted onto a (K, 2) by a similarity with reflection."""
    t = fit_transform(b, a, scale=True, reflection=True)
    return float(((t.apply(b) - a) ** 2).sum(axis=1).mean())


def validate_procrustes(
    maps: list[LocalMap | None],
    graph: RangeGraph,
    threshold: float,
    min_common: int = 3,
) -> BoolArray:
    """Thesis 3.2: good[k] when the worst Procrustes MSE against neighbours' maps < threshold."""
    n = len(maps)
    good = np.zeros(n, dtype=bool)
    for k, lm in enumerate(maps):
        if lm is None:
            continue
        errs: list[float] = []
        for j in graph.neighbours(k):
            other = maps[int(j)]
            if other is None:
                continue
            _, ia, ib = np.intersect1d(lm.ids, other.ids, assume_unique=True, return_indices=True)
            if len(ia) < min_common:
                continue
            errs.append(procrustes_mse(lm.xy[ia], other.xy[ib]))
        good[k] = bool(errs) and float(np.max(errs)) < threshold
    return good


def prune_by_ranges(
    lm: LocalMap,
    graph: RangeGraph,
    *,
    unit: float,
    rel_tol: float = 0.08,
    abs_tol: float = 0.12,
    max_loss: float = 0.25,
) -> tuple[LocalMap, bool]:
    """Ours: drop IDs that contradict measured ranges; returns (pruned map, good).

    A measured range d between members disagrees when |distance in the map - d| exceeds
    rel_tol * d + abs_tol * unit. An ID goes when more than half of its checked ranges
    disagree (or its range to the node itself does). The map is good when it keeps at least
    three IDs besides the node and loses at most max_loss of them.
    """
    ids = lm.ids
    m = len(ids)
    if m < 2:
        return lm, False
    rows, cols, dist = graph.among(ids)
    upper = rows < cols
    r, c, d = rows[upper], cols[upper], dist[upper]
    got = np.linalg.norm(lm.xy[r] - lm.xy[c], axis=1)
    bad = np.abs(got - d) > rel_tol * d + abs_tol * unit
    checked = np.bincount(r, minlength=m) + np.bincount(c, minlength=m)
    wrong = np.bincount(r, weights=bad, minlength=m) + np.bincount(c, weights=bad, minlength=m)
    self_bad = np.zeros(m, dtype=bool)
    to_self = (r == 0) | (c == 0)
    other = np.where(r == 0, c, r)
    self_bad[other[to_self & bad]] = True
    drop = self_bad | (wrong > 0.5 * checked)
    drop[0] = False
    kept = LocalMap(ids=ids[~drop], xy=lm.xy[~drop])
    n_members = m - 1
    good = (len(kept.ids) - 1) >= 3 and drop.sum() <= max_loss * n_members
    return kept, bool(good)
