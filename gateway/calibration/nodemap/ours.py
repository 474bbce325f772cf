"""Our node map: the thesis' pipeline, then what it leaves on the table.

1. Local maps on request (thesis 2.2 step 5: the merge "requests the local map from the node
   selected"), so only the maps the merge uses are built, not one per node: ID map with SMACOF
   refinement against the measured ranges; association about the node itself (it is the
   origin of its own vision map), robust 5-degree search, gated ICP. Local map coordinates are
   the vision map's metric positions, not the distorted MDS ones.
2. Validation against independent measurements: every range measured between two members of a
   local map must match their distance in it; contradicting IDs are pruned (validation.py).
3. Growing (thesis 3.3 with rigid transforms: vision maps are metric and never mirrored):
   the base is the first node, breadth first from the middle of the range graph in hops,
   whose map is good and agrees rigidly with most of its radio neighbours' maps; then the next map requested is that of the placed node nearest the base
   with unplaced nodes within two radio hops (a disc, see grow_map), fitted robustly on its
   placed IDs (gate 0.3 r, >= 3 inliers and at least half of the common IDs); its unplaced IDs
   are added and its heading is the rotation of its transform.
4. Recovery: nodes left out are placed by multilateration from placed radio neighbours, or,
   with fewer than three of those, where free blobs of several observers meet its ranges; a
   node's heading, when not known from merging, comes from registering its vision map to the
   global map about its position (1-degree vote over range-compatible pairs, then a circular
   mean over the matched points).
5. Global least squares over all positions and headings: every range (sigma = range_sigma * d),
   every vision observation re-associated to the current map (2D, sigma = vision_sigma * rho),
   compass readings when given (sigma = compass_sigma); soft-L1 loss against wrong
   associations by iteratively reweighted Gauss-Newton (Levenberg-Marquardt damping), each
   step solved by conjugate gradients on the sparse normal equations (assembled straight from
   the residual rows), preconditioned by Jacobi plus a coarse solve on 4 x 4-unit aggregates,
   each to a relative residual set by the gradient's fall (inexact Newton); the map's rotation
   is held by its farthest node, not by the base's heading (see adjust). Three rounds of
   re-association and adjustment; vision that matched nothing before can match a recovered
   node in the next round.
6. Anchors (>= 3) move the result into the world frame.

Cost: each local map is O(1) work on neighbourhood-sized matrices (it reads only its members'
rows of the range graph) and about one node in five asks for one; growing is O(N log N) with
a heap; recovery and the adjustment use a k-d tree and sparse matrices with O(N) unknowns and
residuals, the normal equations and the coarse matrix assembled by bincounts over a structure
sorted once per adjustment. The adjustment still grows faster than N (12-14 x from 1,000 to
10,000 nodes against 9-11 x for the rest; per step it is linear): on the wider map its first
round runs to its 10-step limit, the far corner coming out of growing bent and the soft-L1
reweighting straightening it slowly; BENCHMARKS.md "Node map".
"""

from __future__ import annotations

import heapq
import math

import numpy as np
import numpy.typing as npt
from scipy.sparse import csc_matrix, csr_matrix, diags
from scipy.sparse.csgraph import shortest_path
from scipy.sparse.linalg import LinearOperator, SuperLU, cg, splu
from scipy.spatial import cKDTree

from gateway.calibration.nodemap.association import associate_anchored
from gateway.calibration.nodemap.idmap import RangeGraph
from gateway.calibration.nodemap.measurements import Measurements
from gateway.calibration.nodemap.merge import LocalMap, fit_transform
from gateway.calibration.nodemap.nodemap import (
    NodeMap,
    build_local_map,
    estimate_unit,
    range_residuals,
    to_world,
)
from gateway.calibration.nodemap.validation import prune_by_ranges
from gateway.calibration.nodemap.visionmap import vision_map, wrap_angle

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


def _placed(pos: FloatArray) -> BoolArray:
    return np.asarray(np.all(np.isfinite(pos), axis=1))


def place_by_ranges(meas: Measurements, graph: RangeGraph, pos: FloatArray) -> FloatArray:
    """Multilaterate unplaced nodes with >= 3 placed radio neighbours (Gauss-Newton from their
    mean), repeating while that places anything. pos (N, 2) is not modified."""
    pos = pos.copy()
    while True:
        placed = _placed(pos)
        progress = False
        for u in np.flatnonzero(~placed):
            nb = graph.neighbours(int(u))
            w = graph.weights
            d = np.asarray(w.data[w.indptr[u] : w.indptr[u + 1]])
            ok = placed[nb]
            if ok.sum() < 3:
                continue
            anchors, d = pos[nb[ok]], d[ok]
            x = anchors.mean(axis=0)
            for _ in range(15):
                diff = x - anchors
                rr = np.linalg.norm(diff, axis=1)
                rr = np.maximum(rr, 1e-9)
                jac = diff / rr[:, None]
                step = np.linalg.lstsq(jac, d - rr, rcond=None)[0]
                x = x + step
                if np.linalg.norm(step) < 1e-9:
                    break
            pos[u] = x
            progress = True
        if not progress:
            return pos


def register_heading(seen: FloatArray, rel: FloatArray, unit: float) -> tuple[float, int]:
    """Heading of a node from its vision map and the map around it.

    seen (K, 2) (range_m, bearing_rad); rel (M, 2) positions of mapped nodes relative to the
    node, metres. Returns (heading radians, number of matched blobs); (nan, 0) when nothing
    matches.
    """
    if seen.shape[0] == 0 or rel.shape[0] == 0:
        return math.nan, 0
    rho, beta = seen[:, 0], seen[:, 1]
    rc = np.linalg.norm(rel, axis=1)
    ang = np.arctan2(rel[:, 1], rel[:, 0])
    ok = np.abs(rho[:, None] - rc[None, :]) < 0.15 * unit + 0.05 * rho[:, None]
    vi, mi = np.nonzero(ok)
    if len(vi) == 0:
        return math.nan, 0
    theta = wrap_angle(ang[mi] - beta[vi])
    bins = np.floor((theta + np.pi) / (2 * np.pi) * 360).astype(np.int64) % 360
    hist = np.bincount(bins, minlength=360)
    # 7-bin circular window sum (bins i-3..i+3), by a cumulative sum over the wrapped counts
    run = np.concatenate([[0], np.cumsum(np.concatenate([hist[-3:], hist, hist[:3]]))])
    smooth = run[7:] - run[:-7]
    peak = (int(np.argmax(smooth)) + 0.5) / 360 * 2 * np.pi - np.pi
    c, s = math.cos(peak), math.sin(peak)
    pts = np.column_stack([rho * np.cos(beta), rho * np.sin(beta)]) @ np.array([[c, -s], [s, c]]).T
    # nearest mapped node of each blob, by brute force over a few dozen points each
    gap = pts[:, None, :] - rel[None, :, :]
    dist = np.sqrt(gap[:, :, 0] ** 2 + gap[:, :, 1] ** 2)
    nn = np.argmin(dist, axis=1)
    d = dist[np.arange(len(nn)), nn]
    hit = d < 0.35 * unit
    if hit.sum() == 0:
        return math.nan, 0
    diffs = wrap_angle(ang[nn[hit]] - beta[hit] - peak)
    return float(wrap_angle(peak + math.atan2(np.sin(diffs).mean(), np.cos(diffs).mean()))), int(
        hit.sum()
    )


def fill_headings(
    meas: Measurements, pos: FloatArray, head: FloatArray, unit: float, reach: float
) -> FloatArray:
    """Register every placed node without a heading (see register_heading)."""
    head = head.copy()
    placed = _placed(pos)
    todo = np.flatnonzero(placed & ~np.isfinite(head))
    if len(todo) == 0:
        return head
    idx = np.flatnonzero(placed)
    tree = cKDTree(pos[idx])
    for k, found in zip(todo, tree.query_ball_point(pos[todo], reach), strict=True):
        near = idx[np.asarray(found, dtype=np.int64)]
        near = near[near != k]
        h, hits = register_heading(meas.vision[k], pos[near] - pos[k], unit)
        if hits >= 3:
            head[k] = h
    return head


def place_by_vision(
    meas: Measurements, graph: RangeGraph, pos: FloatArray, head: FloatArray, unit: float
) -> FloatArray:
    """Place nodes that multilateration cannot (fewer than three placed radio neighbours, as
    at a sparse border) where the blobs that oriented nodes see but the map does not explain
    meet their ranges.

    A free blob is an observation (visionmap.py relation) landing farther than 0.35 r from
    every placed node. An unplaced node with at least one placed radio neighbour goes to the
    mean of the free blobs, from at least two observers, within 0.3 r of a free blob that fits
    all its placed ranges d within 0.15 r + 5 % d; the best fit wins. pos is not modified.
    """
    pos = pos.copy()
    placed = _placed(pos)
    oriented = placed & np.isfinite(head)
    todo = [u for u in np.flatnonzero(~placed) if placed[graph.neighbours(int(u))].any()]
    if not todo or not oriented.any():
        return pos
    obs = [(k, vision_map(meas.vision[k])) for k in np.flatnonzero(oriented)]
    obs = [(k, v) for k, v in obs if v.shape[0]]
    if not obs:
        return pos
    oi = np.concatenate([np.full(v.shape[0], k, dtype=np.int64) for k, v in obs])
    ov = np.vstack([v for _, v in obs])
    c, s = np.cos(head[oi]), np.sin(head[oi])
    q = pos[oi] + np.column_stack([c * ov[:, 0] - s * ov[:, 1], s * ov[:, 0] + c * ov[:, 1]])
    d, _ = cKDTree(pos[placed]).query(q)
    free = d > 0.35 * unit
    q, oi = q[free], oi[free]
    if len(q) == 0:
        return pos
    tree = cKDTree(q)
    used = np.zeros(len(q), dtype=bool)
    w = graph.weights
    for u in todo:
        nb = w.indices[w.indptr[u] : w.indptr[u + 1]]
        dist = w.data[w.indptr[u] : w.indptr[u + 1]]
        ok = placed[nb]
        nb, dist = nb[ok], dist[ok]
        cand = np.unique(
            np.concatenate(
                [
                    tree.query_ball_point(pos[j], r + 0.5 * unit)
                    for j, r in zip(nb, dist, strict=True)
                ]
            ).astype(np.int64)
        )
        cand = cand[~used[cand]]
        best, best_fit = None, math.inf
        for ci in cand:
            fit = np.abs(np.linalg.norm(pos[nb] - q[ci], axis=1) - dist) - (
                0.15 * unit + 0.05 * dist
            )
            if fit.max() > 0.0:
                continue
            group = np.asarray(tree.query_ball_point(q[ci], 0.3 * unit), dtype=np.int64)
            group = group[~used[group]]
            if len(np.unique(oi[group])) < 2:
                continue
            if fit.max() < best_fit:
                best, best_fit = group, float(fit.max())
        if best is not None:
            pos[u] = q[best].mean(axis=0)
            used[best] = True
    return pos


def associate_vision(
    meas: Measurements, pos: FloatArray, head: FloatArray, gate: float
) -> tuple[IntArray, IntArray, FloatArray]:
    """Match every vision observation of a placed, oriented node to the nearest placed node.

    Returns observer (L,), target (L,) node indices and v (L, 2) the observation in the
    observer's frame, metres. Each (observer, target) pair is kept once, the closest.
    """
    placed = _placed(pos)
    observers = np.flatnonzero(placed & np.isfinite(head))
    seen = [meas.vision[k] for k in observers]
    counts = np.array([v.shape[0] for v in seen], dtype=np.int64)
    if counts.sum() == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))
    # every observer's vision map (visionmap.py relation) at once
    oi = np.repeat(observers, counts)
    ov = vision_map(np.concatenate(seen).reshape(-1, 2))
    c, s = np.cos(head[oi]), np.sin(head[oi])
    q = pos[oi] + np.column_stack([c * ov[:, 0] - s * ov[:, 1], s * ov[:, 0] + c * ov[:, 1]])
    idx = np.flatnonzero(placed)
    # Bounded by the gate: an observation farther than it from every node is dropped anyway,
    # and the bound lets the tree stop early (misses come back as d = inf, nn = len(idx)).
    d, nn = cKDTree(pos[idx]).query(q, distance_upper_bound=gate)
    hit = d < gate
    oi, ov, d, tj = oi[hit], ov[hit], d[hit], idx[nn[hit]]
    keep = tj != oi
    oi, tj, ov, d = oi[keep], tj[keep], ov[keep], d[keep]
    # Rows ordered by (observer, target), the closest of each pair kept: one stable sort of
    # the packed pair (the rows already run in observer order, so it is nearly sorted), then
    # the first row at its pair's least distance (what a lexsort on (d, target, observer)
    # followed by taking each pair's first row gives, row for row).
    pair = oi * meas.n + tj
    order = np.argsort(pair, kind="stable")
    pair, d = pair[order], d[order]
    new = np.ones(len(pair), dtype=bool)
    new[1:] = pair[1:] != pair[:-1]
    group = np.cumsum(new) - 1
    starts = np.flatnonzero(new)
    least = d == np.minimum.reduceat(d, starts)[group] if len(d) else new
    at = np.flatnonzero(least)
    first_least = np.ones(len(at), dtype=bool)
    first_least[1:] = group[at[1:]] != group[at[:-1]]
    rows = order[at[first_least]]
    return oi[rows], tj[rows], ov[rows]


COARSE_CELL = 4.0  # side of an aggregate of the global adjustment's preconditioner, in units
COARSE_MIN_NODES = 400  # below this many placed nodes, Jacobi alone (the coarse solve costs more)
CG_RTOL = (
    1e-5  # relative residual of the LM step's conjugate gradients: the first step, and the floor
)
CG_RTOL_MAX = 1e-2  # the loosest relative residual of a later step (see adjust)


def _unique_inverse(keys: IntArray) -> tuple[IntArray, IntArray]:
    """np.unique(keys, return_inverse=True) for non-negative int64 keys, the same arrays, by
    one sort of the keys with each one's position packed into its low bits: a value sort is
    several times faster than the argsort np.unique does (0.34 s against 1.2 s for the
    6 million keys of a 10,000-node adjustment). Falls back to np.unique when the packed
    values would not fit in 63 bits."""
    count = len(keys)
    bits = max(int(count - 1).bit_length(), 1)
    if count == 0 or int(keys.max()) >= 1 << (63 - bits):
        unique, inverse = np.unique(keys, return_inverse=True)
        return np.asarray(unique, dtype=np.int64), np.asarray(inverse, dtype=np.int64)
    packed = (keys.astype(np.int64) << bits) | np.arange(count, dtype=np.int64)
    packed.sort()
    order = packed & ((1 << bits) - 1)
    packed >>= bits
    first = np.empty(count, dtype=bool)
    first[0] = True
    np.not_equal(packed[1:], packed[:-1], out=first[1:])
    inverse = np.empty(count, dtype=np.int64)
    inverse[order] = np.cumsum(first) - 1
    return packed[first], inverse


class _NormalEquations:
    """J^T W J and J^T W r of a least-squares problem whose residual rows each touch a few
    unknowns, assembled straight from the rows (no sparse J, no sparse products).

    The residuals come in blocks of rows with the same number k of unknowns: cols (R, k) of
    each block, an unknown at most once in a row. The sparsity of the normal matrix is found
    once (one sort of the k (k + 1) / 2 pairs a <= b of every row); each assembly is then a
    bincount of those pairs' products into the upper triangle, linear in their number, and
    the lower triangle is its copy, so the matrix is symmetric to the last bit. Each entry
    sums the same products in the same order as a bincount over all k^2 pairs would."""

    def __init__(self, cols: list[IntArray], nx: int) -> None:
        self.pairs = [np.triu_indices(c.shape[1]) for c in cols]
        keys = np.concatenate(
            [
                (np.minimum(c[:, a], c[:, b]) * nx + np.maximum(c[:, a], c[:, b])).ravel()
                for c, (a, b) in zip(cols, self.pairs, strict=True)
            ]
        )
        upper, self.slot = _unique_inverse(keys)
        self.n_upper = len(upper)
        row, col = upper // nx, upper % nx
        off = np.flatnonzero(row != col)
        full, where = _unique_inverse(np.concatenate([upper, col[off] * nx + row[off]]))
        self.gather = np.empty(len(full), dtype=np.int64)
        self.gather[where] = np.concatenate([np.arange(self.n_upper), off])
        self.indices = (full % nx).astype(np.int32)
        self.indptr = np.searchsorted(full // nx, np.arange(nx + 1)).astype(np.int32)
        self.diagonal = np.searchsorted(full, np.arange(nx) * (nx + 1))
        self.cols = np.concatenate([c.ravel() for c in cols])
        self.nx = nx

    def assemble(
        self, jac: list[FloatArray], w: list[FloatArray], r: list[FloatArray]
    ) -> tuple[FloatArray, FloatArray]:
        """jac: (R, k) derivatives per block, w (R,) weights, r (R,) residuals. Returns the
        normal matrix's data (in the fixed structure) and the gradient (nx,)."""
        prods = np.concatenate(
            [
                ((j[:, a] * j[:, b]) * wb[:, None]).ravel()
                for j, wb, (a, b) in zip(jac, w, self.pairs, strict=True)
            ]
        )
        upper = np.bincount(self.slot, weights=prods, minlength=self.n_upper)
        wr = np.concatenate(
            [(j * (wb * rb)[:, None]).ravel() for j, wb, rb in zip(jac, w, r, strict=True)]
        )
        grad = np.bincount(self.cols, weights=wr, minlength=self.nx)
        return np.asarray(upper[self.gather], dtype=np.float64), np.asarray(grad, dtype=np.float64)

    def matrix(self, data: FloatArray) -> csr_matrix:
        return csr_matrix((data, self.indices, self.indptr), shape=(self.nx, self.nx))


class _CoarseSpace:
    """The aggregates of the two-level preconditioner (see `_solve_spd`): aggregate (nx,) of
    every unknown, and the coarse matrix C^T A C of a matrix A with a fixed structure (indices,
    indptr) assembled by one bincount over A's entries; `lu`, its factor once made."""

    def __init__(
        self, aggregate: IntArray, indices: npt.NDArray[np.int32], indptr: npt.NDArray[np.int32]
    ) -> None:
        self.aggregate = aggregate
        self.m = m = int(aggregate.max()) + 1
        row = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
        unique, self.slot = _unique_inverse(aggregate[row] * m + aggregate[indices])
        self.indices = unique % m
        self.indptr = np.searchsorted(unique // m, np.arange(m + 1))
        self.lu: SuperLU | None = None

    def factor(self, data: FloatArray) -> SuperLU:
        """LU of C^T A C for A's entries `data` (symmetric: its CSR arrays read as CSC)."""
        coarse = np.bincount(self.slot, weights=data, minlength=len(self.indices))
        return splu(
            csc_matrix((coarse, self.indices, self.indptr), shape=(self.m, self.m)),
            permc_spec="MMD_AT_PLUS_A",
            options={"SymmetricMode": True},
        )


def _solve_spd(
    a: csr_matrix,
    b: FloatArray,
    inv_diag: FloatArray,
    coarse: _CoarseSpace | None = None,
    guess: FloatArray | None = None,
    rtol: float = CG_RTOL,
) -> FloatArray:
    """Solve a x = b for a sparse symmetric positive definite a: conjugate gradients
    preconditioned by Jacobi plus, with `coarse`, an exact solve on the aggregates (two-level
    additive Schwarz: M^-1 = D^-1 + C (C^T a C)^-1 C^T). Jacobi alone needs a number of
    iterations that grows with the map's diameter (about n^0.5 for n nodes, so n^1.5 in all);
    the coarse solve removes the smooth error that Jacobi cannot, and the count stays near
    constant. A sparse direct solve (SuperLU) of the whole 30,000-unknown system of a
    10,000-node map takes 12-50 s (the vision rows make it dense: 66 entries a row).
    `guess` (the previous LM step: in the slow last iterations the steps keep their shape)
    starts the iteration at its best multiple. The coarse matrix is factored at the first
    solve with `coarse` and kept for the later ones (one adjustment round): a preconditioner
    need not be exact, a stale one only costs iterations (here fewer than refactoring would),
    and the answer is still held to the tolerance."""
    if coarse is None:
        precond: LinearOperator | csr_matrix = diags(inv_diag)
    else:
        if coarse.lu is None:
            coarse.lu = coarse.factor(a.data)
        lu = coarse.lu
        agg, m = coarse.aggregate, coarse.m

        def apply(r: FloatArray) -> FloatArray:
            out: FloatArray = inv_diag * r + lu.solve(np.bincount(agg, weights=r, minlength=m))[agg]
            return out

        precond = LinearOperator(a.shape, matvec=apply, dtype=np.float64)
    x0 = None
    if guess is not None:
        # The best multiple of the guess (least A-norm error along it): the start costs one
        # product, and the tolerance is still relative to b, so the answer is as exact.
        ag = a @ guess
        curv = float(guess @ ag)
        if curv > 0.0:
            x0 = guess * (float(guess @ b) / curv)
    x, _ = cg(a, b, x0=x0, rtol=rtol, maxiter=20 * len(b), M=precond)
    return np.asarray(x, dtype=np.float64)


def _aggregates(xy: FloatArray, kinds: IntArray, cell: float) -> IntArray:
    """(nx,) the aggregate of each unknown: the square of side `cell` its node lies in, and
    its kind (0 x, 1 y, 2 heading), numbered 0..m-1. xy (nx, 2) the unknown's node."""
    ij = np.floor((xy - xy.min(axis=0)) / cell).astype(np.int64)
    key = (ij[:, 0] * (ij[:, 1].max() + 1) + ij[:, 1]) * 3 + kinds
    _, agg = np.unique(key, return_inverse=True)
    return np.asarray(agg, dtype=np.int64)


def hop_centre(graph: RangeGraph) -> int:
    """A node near the middle of the range graph's part that holds node 0, in radio hops: the
    node whose larger hop count to the two ends of a long path is least (two breadth-first
    sweeps find the ends: the farthest node from node 0, then the farthest from that); ties
    go to the lowest index. Linear in the number of ranges."""
    adj = graph.weights
    if adj.shape[0] == 0:
        return 0

    def hops(k: int) -> FloatArray:
        return np.asarray(
            shortest_path(adj, directed=False, unweighted=True, indices=k), dtype=np.float64
        )

    def farthest(d: FloatArray) -> int:
        return int(np.argmax(np.where(np.isfinite(d), d, -1.0)))

    end_a = farthest(hops(0))
    from_a = hops(end_a)
    from_b = hops(farthest(from_a))
    return int(np.argmin(np.maximum(from_a, from_b)))


def grow_map(
    meas: Measurements, graph: RangeGraph, unit: float, *, gate: float, min_new: int = 6
) -> tuple[FloatArray, FloatArray, int | None]:
    """Steps 1-3 of the module comment. Returns positions (N, 2) (NaN = unplaced), headings
    (N,) (NaN = unknown) in the base node's frame, and the base node (None: no good map)."""
    n = meas.n
    w = graph.weights
    pos = np.full((n, 2), np.nan)
    head = np.full(n, np.nan)
    placed = np.zeros(n, dtype=bool)
    tried = np.zeros(n, dtype=bool)
    cache: dict[int, LocalMap | None] = {}

    def build(k: int) -> LocalMap | None:
        if k not in cache:
            raw = build_local_map(meas, graph, k, associate_anchored, unit, refine=True)
            cache[k] = None
            if raw is not None:
                kept, ok = prune_by_ranges(raw, graph, unit=unit)
                cache[k] = kept if ok else None
        return cache[k]

    def local(k: int) -> LocalMap | None:
        tried[k] = True
        return build(k)

    def two_hop(k: int) -> IntArray:
        nb = w.indices[w.indptr[k] : w.indptr[k + 1]]
        rows = [w.indices[w.indptr[j] : w.indptr[j + 1]] for j in nb]
        return np.unique(np.concatenate([nb, *rows])) if len(nb) else nb.astype(np.int64)

    def agrees(a: LocalMap, b: LocalMap) -> bool | None:
        """Whether two maps fit by a rigid motion on their common IDs (None: < 3 common)."""
        _, ia, ib = np.intersect1d(a.ids, b.ids, assume_unique=True, return_indices=True)
        if len(ia) < 3:
            return None
        t = fit_transform(b.xy[ib], a.xy[ia], scale=False, reflection=False)
        inl = np.linalg.norm(t.apply(b.xy[ib]) - a.xy[ia], axis=1) < gate
        return bool(inl.sum() >= 3 and inl.sum() >= 0.5 * len(inl))

    def confirmed(k: int, lm: LocalMap) -> bool:
        """A base must agree with most of its radio neighbours' good maps. The range check
        cannot see a mirrored or rotated association that a near-regular grid fits as well
        as the right one (distances are the same; at 5 % placement error 2 seeds in 20 of a
        corner base), but its neighbours' maps, mostly right, do not fit it rigidly."""
        votes = [agrees(lm, m) for j in graph.neighbours(k) if (m := build(int(j))) is not None]
        yes, no = sum(v is True for v in votes), sum(v is False for v in votes)
        return yes >= 2 and yes > no

    # Base (thesis 2.2 steps 2-3): a node with a good, confirmed map, the first found breadth
    # first through radio neighbours from the middle of the network (`hop_centre`), then from
    # the lowest index of each part the search has not reached. Grown from a corner, the map's
    # far side is twice as far from the base as from the middle, and comes out bent by the
    # drift of the longer chains of merges.
    base: int | None = None
    base_map: LocalMap | None = None
    seen = np.zeros(n, dtype=bool)
    for start in [hop_centre(graph), *range(n)]:
        if seen[start] or base is not None:
            continue
        queue = [start]
        seen[start] = True
        while queue and base is None:
            k = queue.pop(0)
            candidate = build(k)
            if candidate is not None and confirmed(k, candidate):
                base, base_map = k, candidate
                tried[k] = True
                break
            for j in graph.neighbours(k):
                if not seen[j]:
                    seen[j] = True
                    queue.append(int(j))
    if base is None or base_map is None:
        return pos, head, None

    # Growth as a disc about the base: the next map requested is the placed node nearest the
    # base with at least min_new unplaced nodes within two radio hops (then, once none is
    # left, with at least one). Growing where the most nodes are unknown (the thesis' rule)
    # sends out arms that meet later with the drift of their separate chains between them: a
    # seam of wrong vision associations that no adjustment repairs (13 % of the nodes of a
    # 10,000-node map); a disc's frontier is always tied to its recent interior.
    heap: list[tuple[float, int]] = []  # (distance from the base, at the origin; node)

    def unplaced_near(k: int) -> int:
        return int((~placed[two_hop(k)]).sum())

    def place(ids: IntArray, xy: FloatArray) -> None:
        pos[ids] = xy
        placed[ids] = True
        for x in ids:
            if not tried[x]:
                heapq.heappush(heap, (float(np.hypot(pos[x, 0], pos[x, 1])), int(x)))

    head[base] = 0.0
    place(base_map.ids, base_map.xy)
    deferred: list[tuple[float, int]] = []
    for threshold in (min_new, 1):
        if threshold == 1:
            heap.extend(deferred)
            heapq.heapify(heap)
        while heap:
            dist, k = heapq.heappop(heap)
            if tried[k]:
                continue
            unknown = unplaced_near(k)
            if unknown == 0:
                continue
            if unknown < threshold:
                deferred.append((dist, k))
                continue
            lm = local(k)
            if lm is None:
                continue
            mask = placed[lm.ids]
            if mask.sum() < 3:
                continue
            src, dst = lm.xy[mask], pos[lm.ids[mask]]
            t = fit_transform(src, dst, scale=False, reflection=False)
            inl = np.linalg.norm(t.apply(src) - dst, axis=1) < gate
            if inl.sum() < 3 or inl.sum() < 0.5 * len(inl):
                continue
            t = fit_transform(src[inl], dst[inl], scale=False, reflection=False)
            head[k] = t.angle
            if (~mask).any():
                place(lm.ids[~mask], t.apply(lm.xy[~mask]))
    return pos, head, base


def adjust(
    meas: Measurements,
    pos: FloatArray,
    head: FloatArray,
    vis: tuple[IntArray, IntArray, FloatArray],
    *,
    unit: float,
    gauge: int,
    range_sigma: float,
    vision_sigma: float,
    compass_sigma: float,
    f_scale: float = 3.0,
    iterations: int = 10,
) -> tuple[FloatArray, FloatArray]:
    """Global least squares over positions and headings of placed nodes (step 5).

    Unknowns: x, y of every placed node, the heading of every placed node that has vision
    observations or a compass reading. Residuals, each divided by its sigma: ranges
    |p_a - p_b| - d; vision p_j - p_i - R(h_i) v (observer i, target j, v in i's frame, the
    relation of visionmap.py); compass wrap(h - c); the gauge (base x, y, and without a
    compass the map's rotation, see below; the result keeps the base's start heading). Loss soft-L1 with scale f_scale (in sigmas), by reweighting.
    """
    placed = _placed(pos)
    idx = np.flatnonzero(placed)
    n = len(idx)
    col = np.full(meas.n, -1, dtype=np.int64)
    col[idx] = np.arange(n)
    oi, tj, ov = vis
    has_c = np.isfinite(meas.compass) & placed
    oriented = np.zeros(meas.n, dtype=bool)
    oriented[oi] = True
    oriented |= has_c
    hidx = np.flatnonzero(oriented)
    hcol = np.full(meas.n, -1, dtype=np.int64)
    hcol[hidx] = 2 * n + np.arange(len(hidx))
    nx = 2 * n + len(hidx)

    a, b = meas.edges[:, 0], meas.edges[:, 1]
    ok = placed[a] & placed[b]
    ra, rb, rd = col[a[ok]], col[b[ok]], meas.dist[ok]
    rs = range_sigma * rd + 0.005 * unit
    vi, vj, vh = col[oi], col[tj], hcol[oi]
    vs = vision_sigma * np.linalg.norm(ov, axis=1) + 0.01 * unit
    cidx = np.flatnonzero(has_c)
    ch, cval = hcol[cidx], meas.compass[cidx]
    nc = len(ch)
    x = np.concatenate([pos[idx, 0], pos[idx, 1], np.nan_to_num(head[hidx])])
    # The gauge: the base's x, y and, without a compass, the map's rotation, each held by a row
    # coefficient . x[columns] = its start value (sigma gsig). The rotation is held by the
    # position of the placed node farthest from the base across the line to it, not by the
    # base's heading: held by its heading, the map turns about the base against only the
    # base's own few observations, a mode so soft that Gauss-Newton crept along it (0.97 of
    # the step before, step after step, on a 100 x 100 map). Every residual but the gauge is
    # unchanged by turning the whole map and every heading about the base, so the minimum is
    # the same; the result is turned afterwards to give the base its start heading.
    g = int(col[gauge])
    gauge_cols = [[g, n + g], [g, n + g]]
    gauge_coef = [[1.0, 0.0], [0.0, 1.0]]
    gsig = 1e-3 * unit
    far = int(np.argmax(np.hypot(x[:n] - x[g], x[n : 2 * n] - x[n + g])))
    reach_far = math.hypot(x[far] - x[g], x[n + far] - x[n + g])
    if not has_c.any() and reach_far > 0.0:
        gauge_cols.append([far, n + far])
        gauge_coef.append([-(x[n + far] - x[n + g]) / reach_far, (x[far] - x[g]) / reach_far])
    gcols = np.array(gauge_cols, dtype=np.int64)
    gcoef = np.array(gauge_coef)
    ng = len(gcols)
    anchor = (gcoef * x[gcols]).sum(axis=1)
    base_heading = float(x[hcol[gauge]]) if hcol[gauge] >= 0 and not has_c.any() else None

    # Residual rows in blocks of the same unknowns (ranges 4, vision x and y 3, compass 1,
    # gauge 2): the normal equations' structure, fixed; the values are filled per iteration.
    normal_eq = _NormalEquations(
        [
            np.column_stack([ra, n + ra, rb, n + rb]),
            np.column_stack([vj, vi, vh]),
            np.column_stack([n + vj, n + vi, vh]),
            ch[:, None],
            gcols,
        ],
        nx,
    )

    def residuals(x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        px, py, h = x[:n], x[n : 2 * n], x[2 * n :]
        hv = h[vh - 2 * n]
        c, s = np.cos(hv), np.sin(hv)
        r_range = (np.hypot(px[ra] - px[rb], py[ra] - py[rb]) - rd) / rs
        ex = (px[vj] - px[vi] - (c * ov[:, 0] - s * ov[:, 1])) / vs
        ey = (py[vj] - py[vi] - (s * ov[:, 0] + c * ov[:, 1])) / vs
        r_comp = wrap_angle(h[ch - 2 * n] - cval) / compass_sigma
        r_gauge = ((gcoef * x[gcols]).sum(axis=1) - anchor) / gsig
        return r_range, ex, ey, np.concatenate([r_comp, r_gauge])

    def weights(
        r_range: FloatArray, ex: FloatArray, ey: FloatArray, rest: FloatArray
    ) -> tuple[list[FloatArray], float]:
        # soft-L1: rho(z) = 2 (sqrt(1 + z) - 1), z = (r / f)^2; IRLS weight rho'(z).
        z_r = (r_range / f_scale) ** 2
        z_v = (ex**2 + ey**2) / f_scale**2
        wv = 1.0 / np.sqrt(1.0 + z_v)
        wr = 1.0 / np.sqrt(1.0 + z_r)
        w = [wr, wv, wv, np.ones(nc), np.ones(ng)]
        cost = float(
            2.0 * (np.sqrt(1.0 + z_r) - 1.0).sum()
            + 2.0 * (np.sqrt(1.0 + z_v) - 1.0).sum()
            + (rest**2).sum() / f_scale**2
        )
        return w, cost

    def jacobian(x: FloatArray) -> list[FloatArray]:
        """The derivatives of each block's rows, (R, k) in normal_eq's column order."""
        px, py, h = x[:n], x[n : 2 * n], x[2 * n :]
        dx, dy = px[ra] - px[rb], py[ra] - py[rb]
        dist = np.maximum(np.hypot(dx, dy), 1e-12)
        ux, uy = dx / dist / rs, dy / dist / rs
        hv = h[vh - 2 * n]
        c, s = np.cos(hv), np.sin(hv)
        inv = 1.0 / vs
        # d/dh of -R(h) v = -(-s vx - c vy, c vx - s vy)
        dhx = (s * ov[:, 0] + c * ov[:, 1]) * inv
        dhy = (-c * ov[:, 0] + s * ov[:, 1]) * inv
        return [
            np.column_stack([ux, uy, -ux, -uy]),
            np.column_stack([inv, -inv, dhx]),
            np.column_stack([inv, -inv, dhy]),
            np.full((nc, 1), 1.0 / compass_sigma),
            gcoef / gsig,
        ]

    def blocks(
        r_range: FloatArray, ex: FloatArray, ey: FloatArray, rest: FloatArray
    ) -> list[FloatArray]:
        return [r_range, ex, ey, rest[:nc], rest[nc:]]

    # aggregates of the two-level preconditioner: squares of COARSE_CELL units
    node_xy = np.concatenate([pos[idx], pos[idx], pos[hidx]])
    node_xy = np.where(np.isfinite(node_xy), node_xy, np.nanmean(pos[idx], axis=0))
    kinds = np.repeat(np.arange(3), [n, n, len(hidx)])
    coarse = (
        _CoarseSpace(
            _aggregates(node_xy, kinds, COARSE_CELL * unit), normal_eq.indices, normal_eq.indptr
        )
        if n > COARSE_MIN_NODES
        else None
    )

    parts = residuals(x)
    wts, cost = weights(*parts)
    mu = 1e-6
    step: FloatArray | None = None
    gnorm_prev = None
    for _ in range(iterations):
        normal, grad = normal_eq.assemble(jacobian(x), wts, blocks(*parts))
        # Inexact Newton (Eisenstat and Walker's forcing term, their choice 2): each step's
        # conjugate gradients stop at a relative residual of 0.9 (|g_k| / |g_k-1|)^2 of the
        # gradients' norms, the tighter the faster the gradient falls, between CG_RTOL and
        # CG_RTOL_MAX (the result is the map, so no step is solved worse than to 1 %).
        gnorm = float(np.linalg.norm(grad))
        eta = CG_RTOL
        if gnorm_prev is not None and gnorm_prev > 0.0:
            eta = min(CG_RTOL_MAX, max(CG_RTOL, 0.9 * (gnorm / gnorm_prev) ** 2))
        gnorm_prev = gnorm
        d = np.maximum(normal[normal_eq.diagonal], 1e-12)
        while True:
            damped = normal.copy()
            damped[normal_eq.diagonal] += mu * d
            step = _solve_spd(
                normal_eq.matrix(damped), -grad, 1.0 / ((1.0 + mu) * d), coarse, step, eta
            )
            x_new = x + step
            parts_new = residuals(x_new)
            wts_new, cost_new = weights(*parts_new)
            if cost_new <= cost or mu > 1e6:
                break
            mu *= 10.0
        if cost_new > cost:
            break
        x, parts, wts = x_new, parts_new, wts_new
        improvement = cost - cost_new
        cost = cost_new
        mu = max(mu / 10.0, 1e-9)
        if np.abs(step).max() < 1e-6 * unit or improvement < 1e-9 * max(cost, 1.0):
            break
    if base_heading is not None:
        turn = base_heading - float(x[hcol[gauge]])
        ct, st = math.cos(turn), math.sin(turn)
        rx, ry = x[:n] - x[g], x[n : 2 * n] - x[n + g]
        x = np.concatenate(
            [x[g] + ct * rx - st * ry, x[n + g] + st * rx + ct * ry, x[2 * n :] + turn]
        )
    new_pos = pos.copy()
    new_pos[idx] = np.column_stack([x[:n], x[n : 2 * n]])
    new_head = head.copy()
    new_head[hidx] = wrap_angle(x[2 * n :])
    return new_pos, new_head


def calibrate_ours(
    meas: Measurements,
    *,
    range_sigma: float = 0.02,
    vision_sigma: float = 0.03,
    compass_sigma: float = math.radians(3.0),
    rounds: int = 3,
) -> NodeMap:
    """Our calibration (module comment); sigmas are relative (range, vision) or radians."""
    graph = RangeGraph.from_measurements(meas)
    unit = estimate_unit(meas, graph)
    pos, head, base = grow_map(meas, graph, unit, gate=0.3 * unit)
    if base is None:
        nothing = np.zeros(meas.n, dtype=bool)
        return NodeMap(
            "relative", "ours", unit, meas.ids, pos, head, nothing, np.full(meas.n, np.nan)
        )
    reach = max((float(v[:, 0].max()) for v in meas.vision if v.shape[0]), default=unit) + unit
    for _ in range(rounds):
        pos = place_by_ranges(meas, graph, pos)
        head = fill_headings(meas, pos, head, unit, reach)
        pos = place_by_vision(meas, graph, pos, head, unit)
        head = fill_headings(meas, pos, head, unit, reach)
        vis = associate_vision(meas, pos, head, gate=0.35 * unit)
        pos, head = adjust(
            meas,
            pos,
            head,
            vis,
            unit=unit,
            gauge=base,
            range_sigma=range_sigma,
            vision_sigma=vision_sigma,
            compass_sigma=compass_sigma,
        )
    # A node without vision takes its compass reading as heading.
    head = np.where(np.isfinite(head), head, meas.compass)
    residual = range_residuals(meas, pos)
    vis = associate_vision(meas, pos, head, gate=0.35 * unit)
    matched = np.bincount(vis[0], minlength=meas.n)
    final_good = (
        _placed(pos)
        & np.isfinite(head)
        & (np.nan_to_num(residual, nan=np.inf) < 0.1 * unit)
        & ((matched >= 3) | np.array([v.shape[0] == 0 for v in meas.vision]))
    )
    frame, pos, head = to_world(meas, pos, head)
    return NodeMap(frame, "ours", unit, meas.ids, pos, head, final_good, residual)
