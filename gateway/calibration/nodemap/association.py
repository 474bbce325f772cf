"""ID association: give the unidentified points of a vision map the IDs of an ID map (thesis 3.1.3).

`associate_thesis` is the thesis' algorithm: centroids aligned, rotation searched in 1-degree
steps, the reflected ID map tried too, the smaller sum of squared closest-pair distances wins
(pre-registration), then ICP (rotation + translation on closest pairs) refines it. Both maps
are compared over the disc they both cover (see the function).

`associate_anchored` is ours: the node itself is at the origin of its vision map and is a known
member of its ID map, so the maps are registered about that fixed point instead of the
centroids (which differ whenever the two maps cover different areas, e.g. at the border); the
rotation search uses a robust, truncated cost on a 5-degree grid (ICP converges from within a
few degrees), then ICP with a gate.

Both return, for each vision point, the index into the ID map's members it is associated with,
or -1. Each ID is given to at most one vision point (the closest) and never to the node itself.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from gateway.calibration.nodemap.merge import fit_transform

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_MIRROR = np.array([[1.0, 0.0], [0.0, -1.0]])


def _rotations(step_deg: float) -> FloatArray:
    """(R, 2, 2) rotations, then the same rotations composed with the mirror x, y -> x, -y."""
    th = np.deg2rad(np.arange(0.0, 360.0, step_deg))
    c, s = np.cos(th), np.sin(th)
    rots = np.stack([np.stack([c, -s], axis=1), np.stack([s, c], axis=1)], axis=1)
    return np.concatenate([rots, rots @ _MIRROR], axis=0)


_ROT_1DEG = _rotations(1.0)
_ROT_5DEG = _rotations(5.0)
_ROT_5DEG_FLAT = _ROT_5DEG.reshape(-1, 4)  # (R, 4): r00, r01, r10, r11


def _unique_assignment(
    dist: FloatArray, nearest: IntArray, gate: float, self_index: int
) -> IntArray:
    """Keep each ID for its closest vision point only; drop pairs beyond gate and the node itself."""
    out = np.where((dist < gate) & (nearest != self_index), nearest, -1).astype(np.int64)
    order = np.argsort(dist)
    ranked = out[order]  # targets from the closest vision point on
    valid = np.flatnonzero(ranked >= 0)
    _, first = np.unique(ranked[valid], return_index=True)
    keep = np.zeros(len(out), dtype=bool)
    keep[order[valid[first]]] = True
    return np.where(keep, out, -1)


def _nearest(points: FloatArray, query: FloatArray) -> tuple[FloatArray, IntArray]:
    """For each query (K, 2) the distance to and index of its nearest of points (M, 2), by
    brute force: a local map has a few dozen of each, where building a k-d tree costs more."""
    d2 = ((query[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)
    nn = np.argmin(d2, axis=1)
    return np.sqrt(d2[np.arange(len(query)), nn]), nn.astype(np.int64)


def _icp(
    id_xy: FloatArray,
    vis: FloatArray,
    *,
    iterations: int,
    gate: float,
    fixed: FloatArray | None = None,
) -> FloatArray:
    """Rigid ICP moving id_xy (M, 2) onto vis (K, 2); returns the moved id_xy.

    fixed, when given, is the ID map's point known to lie at the vision map's origin; it is
    kept in every fit as a heavily weighted pair.
    """
    cur = id_xy
    tree_prev: IntArray | None = None
    for _ in range(iterations):
        d, nn = _nearest(cur, vis)
        keep = d < gate
        if keep.sum() < 2:
            break
        src = cur[nn[keep]]
        dst = vis[keep]
        w = np.ones(int(keep.sum()))
        if fixed is not None:
            src = np.vstack([src, fixed[None, :]])
            dst = np.vstack([dst, np.zeros((1, 2))])
            w = np.append(w, float(len(w)))
        t = fit_transform(src, dst, scale=False, reflection=False, weights=w)
        cur = t.apply(cur)
        if fixed is not None:
            fixed = t.apply(fixed[None, :])[0]
        if tree_prev is not None and np.array_equal(tree_prev, nn):
            break
        tree_prev = nn
    return cur


def associate_thesis(
    id_xy: FloatArray, vis: FloatArray, self_index: int = 0, unit: float = 1.0
) -> IntArray:
    """Thesis 3.1.3: id_xy (M, 2) ID map, vis (K, 2) vision map -> (K,) ID-map indices or -1.

    Step 1 aligns the centroids of the two maps, so both must cover the same area: the thesis
    leaves implicit which points enter the centroid. We use the disc both maps cover, radius
    the smaller of the farthest blob and the farthest ID-map member from the node, and count
    the node itself in both (it is the centre of its own omnidirectional image). Comparing the
    whole 2-hop ID map (radius up to 2 x 1.95 r) with a 3.1 r vision map, or a 4.1 r vision
    map with the 2-hop ID map, shifts the centroids by about half a spacing, enough for a
    rotated grid to fit better than the right pose. The registration found on the disc then
    gives IDs to all blobs (see below).
    """
    if vis.shape[0] == 0 or id_xy.shape[0] < 2:
        return np.full(vis.shape[0], -1, dtype=np.int64)
    id_dist = np.linalg.norm(id_xy - id_xy[self_index], axis=1)
    vis_dist = np.linalg.norm(vis, axis=1)
    reach = min(float(vis_dist.max()), float(id_dist.max()))
    near = np.flatnonzero(id_dist <= reach)
    shown = vis_dist <= reach
    if len(near) < 2 or not shown.any():
        return np.full(vis.shape[0], -1, dtype=np.int64)
    sub = id_xy[near]
    pts = np.vstack([np.zeros((1, 2)), vis[shown]])  # the node itself at the origin
    # Step 1: centroids overlapped, rotation in 1-degree steps, then the reflected ID map
    # (x -> -x) in 1-degree steps; the smaller sum of squared closest-pair distances wins.
    c = pts.mean(axis=0)
    moved = (sub - sub.mean(axis=0))[None, :, :] @ _ROT_1DEG.transpose(0, 2, 1) + c  # (R, M, 2)
    d2 = ((pts[None, :, None, :] - moved[:, None, :, :]) ** 2).sum(axis=3)  # (R, K+1, M)
    cost = d2.min(axis=2).sum(axis=1)
    best = moved[int(np.argmin(cost))]
    # Step 2: ICP (rotation and translation on closest pairs).
    refined = _icp(best, pts, iterations=30, gate=np.inf)
    # The IDs: closest pairs between every blob and the whole ID map moved by the same
    # transform, so a blob at the rim whose member fell just outside the disc still finds it.
    # A blob farther than half a spacing from every member is none of them (the thesis leaves
    # unmatched blobs implicit): it stays unassociated instead of taking a neighbour's ID.
    t = fit_transform(sub, refined, scale=False, reflection=True)
    d, nn = cKDTree(t.apply(id_xy)).query(vis)
    return _unique_assignment(d, nn.astype(np.int64), 0.5 * unit, self_index)


def associate_anchored(
    id_xy: FloatArray,
    vis: FloatArray,
    self_index: int = 0,
    unit: float = 1.0,
) -> IntArray:
    """Ours: registration about the node itself; id_xy (M, 2), vis (K, 2) -> (K,) indices or -1."""
    if vis.shape[0] == 0 or id_xy.shape[0] < 2:
        return np.full(vis.shape[0], -1, dtype=np.int64)
    centred = id_xy - id_xy[self_index]
    reach = float(np.linalg.norm(vis, axis=1).max()) + 0.5 * unit
    near = np.linalg.norm(centred, axis=1) <= reach
    cand = centred[near]
    # |v - R c|^2 = |v|^2 + |c|^2 - 2 v.(R c), and v.(R c) is linear in R's four entries:
    # one (R, 4) x (4, K M') product gives every rotation's (K, M') squared distances.
    prods = (vis[:, None, :, None] * cand[None, :, None, :]).reshape(-1, 4).T  # (4, K M')
    sq = ((vis**2).sum(axis=1)[:, None] + (cand**2).sum(axis=1)[None, :]).ravel()
    d2 = (sq - 2.0 * (_ROT_5DEG_FLAT @ prods)).reshape(len(_ROT_5DEG), len(vis), len(cand))
    cost = np.minimum(d2.min(axis=2), (0.5 * unit) ** 2).sum(axis=1)
    r = int(np.argmin(cost))
    start = centred @ _ROT_5DEG[r].T
    refined = _icp(start, vis, iterations=20, gate=0.6 * unit, fixed=start[self_index].copy())
    d, nn = _nearest(refined, vis)
    return _unique_assignment(d, nn, 0.45 * unit, self_index)
