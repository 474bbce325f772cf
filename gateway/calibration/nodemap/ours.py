"""Our node map: the thesis' pipeline, then what it leaves on the table.

1. Local maps: ID map with SMACOF refinement against the measured ranges; association about
   the node itself (it is the origin of its own vision map), robust 5-degree search, gated ICP.
   Local map coordinates are the vision map's metric positions, not the distorted MDS ones.
2. Validation against independent measurements: every range measured between two members of a
   local map must match their distance in it; contradicting IDs are pruned (validation.py).
3. Merging as in the thesis but with rigid transforms (vision maps are metric and not mirrored)
   fitted robustly, heap-driven so the merge is O(N log N) (merge.py). A merged node's heading
   is the rotation of its transform.
4. Recovery: nodes left out are placed by multilateration from placed radio neighbours; a
   node's heading, when not known from merging, comes from registering its vision map to the
   global map about its position (1-degree vote over range-compatible pairs, then a circular
   mean over the matched points).
5. Global least squares over all positions and headings: every range (sigma = range_sigma * d),
   every vision observation re-associated to the current map (2D, sigma = vision_sigma * rho),
   compass readings when given (sigma = compass_sigma); soft-L1 loss against wrong
   associations; analytic sparse Jacobian, scipy.optimize.least_squares(trf, lsmr). Three rounds
   of re-association and adjustment; vision that matched nothing before can match a recovered
   node in the next round.
6. Anchors (>= 3) move the result into the world frame.

Cost: steps 1-2 are per node on neighbourhood-sized matrices, 3 is O(N log N), 4-5 use a k-d
tree and a sparse problem with O(N) unknowns and residuals: linear in N at fixed density.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csr_matrix
from scipy.spatial import cKDTree

from gateway.calibration.nodemap.association import associate_anchored
from gateway.calibration.nodemap.idmap import RangeGraph
from gateway.calibration.nodemap.measurements import Measurements
from gateway.calibration.nodemap.merge import LocalMap, choose_base, merge_maps
from gateway.calibration.nodemap.nodemap import (
    NodeMap,
    build_local_maps,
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
    hist = np.bincount(bins, minlength=360).astype(np.float64)
    smooth = sum(np.roll(hist, s) for s in range(-3, 4))
    peak = (int(np.argmax(smooth)) + 0.5) / 360 * 2 * np.pi - np.pi
    c, s = math.cos(peak), math.sin(peak)
    pts = np.column_stack([rho * np.cos(beta), rho * np.sin(beta)]) @ np.array([[c, -s], [s, c]]).T
    d, nn = cKDTree(rel).query(pts)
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
    for k in todo:
        near = idx[tree.query_ball_point(pos[k], reach)]
        near = near[near != k]
        h, hits = register_heading(meas.vision[k], pos[near] - pos[k], unit)
        if hits >= 3:
            head[k] = h
    return head


def associate_vision(
    meas: Measurements, pos: FloatArray, head: FloatArray, gate: float
) -> tuple[IntArray, IntArray, FloatArray]:
    """Match every vision observation of a placed, oriented node to the nearest placed node.

    Returns observer (L,), target (L,) node indices and v (L, 2) the observation in the
    observer's frame, metres. Each (observer, target) pair is kept once, the closest.
    """
    placed = _placed(pos)
    obs_i: list[IntArray] = []
    obs_v: list[FloatArray] = []
    for k in np.flatnonzero(placed & np.isfinite(head)):
        v = vision_map(meas.vision[k])
        if v.shape[0]:
            obs_i.append(np.full(v.shape[0], k, dtype=np.int64))
            obs_v.append(v)
    if not obs_i:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))
    oi = np.concatenate(obs_i)
    ov = np.vstack(obs_v)
    c, s = np.cos(head[oi]), np.sin(head[oi])
    q = pos[oi] + np.column_stack([c * ov[:, 0] - s * ov[:, 1], s * ov[:, 0] + c * ov[:, 1]])
    idx = np.flatnonzero(placed)
    d, nn = cKDTree(pos[idx]).query(q)
    tj = idx[nn]
    keep = (d < gate) & (tj != oi)
    oi, tj, ov, d = oi[keep], tj[keep], ov[keep], d[keep]
    order = np.lexsort((d, tj, oi))
    oi, tj, ov = oi[order], tj[order], ov[order]
    first = np.ones(len(oi), dtype=bool)
    first[1:] = (oi[1:] != oi[:-1]) | (tj[1:] != tj[:-1])
    return oi[first], tj[first], ov[first]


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
) -> tuple[FloatArray, FloatArray]:
    """Global least squares over positions and headings of placed nodes (see module comment)."""
    placed = _placed(pos)
    idx = np.flatnonzero(placed)
    n = len(idx)
    col = np.full(meas.n, -1, dtype=np.int64)
    col[idx] = np.arange(n)
    a, b = meas.edges[:, 0], meas.edges[:, 1]
    ok = placed[a] & placed[b]
    ra, rb, rd = col[a[ok]], col[b[ok]], meas.dist[ok]
    rs = range_sigma * rd + 0.005 * unit
    oi, tj, ov = vis
    vi, vj = col[oi], col[tj]
    vs = vision_sigma * np.linalg.norm(ov, axis=1) + 0.01 * unit
    has_c = np.isfinite(meas.compass) & placed
    ci = col[np.flatnonzero(has_c)]
    cval = meas.compass[has_c]
    g = int(col[gauge])
    gauge_heading = not has_c.any()
    nr, nv, nc = len(ra), len(vi), len(ci)

    h0 = np.where(np.isfinite(head[idx]), head[idx], 0.0)
    x0 = np.concatenate([pos[idx, 0], pos[idx, 1], h0])
    anchor = x0[[g, n + g, 2 * n + g]].copy()

    # Fixed sparsity structure; the values are filled per call.
    rows = [
        np.repeat(np.arange(nr), 4),
        np.repeat(nr + 2 * np.arange(nv), 5) + np.tile([0, 0, 0, 0, 0], nv),
        np.repeat(nr + 2 * np.arange(nv) + 1, 5),
        nr + 2 * nv + np.arange(nc),
        nr + 2 * nv + nc + np.arange(3),
    ]
    cols = [
        np.column_stack([ra, n + ra, rb, n + rb]).ravel(),
        np.column_stack([vj, vi, 2 * n + vi, n + vj, n + vi]).ravel(),  # x rows: dx_j, dx_i, dh_i
        np.column_stack([n + vj, n + vi, 2 * n + vi, vj, vi]).ravel(),  # y rows: dy_j, dy_i, dh_i
        2 * n + ci,
        np.array([g, n + g, 2 * n + g]),
    ]
    row_all = np.concatenate(rows)
    col_all = np.concatenate(cols)
    m_total = nr + 2 * nv + nc + 3

    def split(x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        return x[:n], x[n : 2 * n], x[2 * n :]

    def fun(x: FloatArray) -> FloatArray:
        px, py, h = split(x)
        dx, dy = px[ra] - px[rb], py[ra] - py[rb]
        r_range = (np.hypot(dx, dy) - rd) / rs
        c, s = np.cos(h[vi]), np.sin(h[vi])
        ex = px[vj] - px[vi] - (c * ov[:, 0] - s * ov[:, 1])
        ey = py[vj] - py[vi] - (s * ov[:, 0] + c * ov[:, 1])
        r_vis = np.column_stack([ex / vs, ey / vs]).ravel()
        r_comp = wrap_angle(h[ci] - cval) / compass_sigma
        r_gauge = (x[[g, n + g, 2 * n + g]] - anchor) / (1e-3 * unit)
        if not gauge_heading:
            r_gauge[2] = 0.0
        return np.concatenate([r_range, r_vis, r_comp, r_gauge])

    def jac(x: FloatArray) -> csr_matrix:
        px, py, h = split(x)
        dx, dy = px[ra] - px[rb], py[ra] - py[rb]
        dist = np.maximum(np.hypot(dx, dy), 1e-12)
        ux, uy = dx / dist / rs, dy / dist / rs
        d_range = np.column_stack([ux, uy, -ux, -uy]).ravel()
        c, s = np.cos(h[vi]), np.sin(h[vi])
        # d/dh of -(R(h) v): -(-s vx - c vy, c vx - s vy)
        dhx = (s * ov[:, 0] + c * ov[:, 1]) / vs
        dhy = (-c * ov[:, 0] + s * ov[:, 1]) / vs
        inv = 1.0 / vs
        zero = np.zeros(nv)
        d_vx = np.column_stack([inv, -inv, dhx, zero, zero]).ravel()
        d_vy = np.column_stack([inv, -inv, dhy, zero, zero]).ravel()
        d_comp = np.full(nc, 1.0 / compass_sigma)
        d_gauge = np.full(3, 1.0 / (1e-3 * unit))
        if not gauge_heading:
            d_gauge[2] = 0.0
        data = np.concatenate([d_range, d_vx, d_vy, d_comp, d_gauge])
        return coo_matrix((data, (row_all, col_all)), shape=(m_total, 3 * n)).tocsr()

    sol = least_squares(
        fun,
        x0,
        jac=jac,
        method="trf",
        tr_solver="lsmr",
        loss="soft_l1",
        f_scale=3.0,
        max_nfev=25,
        xtol=1e-10,
        ftol=1e-10,
    )
    px, py, h = split(sol.x)
    new_pos = pos.copy()
    new_pos[idx] = np.column_stack([px, py])
    new_head = head.copy()
    oriented = np.isfinite(head[idx])
    new_head[idx[oriented]] = wrap_angle(h[oriented])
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
    raw = build_local_maps(meas, graph, associate_anchored, unit, refine=True)
    maps: list[LocalMap | None] = []
    good = np.zeros(meas.n, dtype=bool)
    for k, lm in enumerate(raw):
        if lm is None:
            maps.append(None)
            continue
        kept, ok = prune_by_ranges(lm, graph, unit=unit)
        maps.append(kept)
        good[k] = ok
    neighbours = [graph.neighbours(k) for k in range(meas.n)]
    base = choose_base(good, neighbours)
    pos = np.full((meas.n, 2), np.nan)
    head = np.full(meas.n, np.nan)
    if base is None:
        return NodeMap("relative", "ours", unit, meas.ids, pos, head, good, np.full(meas.n, np.nan))
    merged = merge_maps(maps, good, base, scale=False, reflection=False, gate=0.3 * unit)
    pos = merged.positions
    for k, t in merged.transforms.items():
        head[k] = t.angle
    reach = max((float(v[:, 0].max()) for v in meas.vision if v.shape[0]), default=unit) + unit
    for _ in range(rounds):
        pos = place_by_ranges(meas, graph, pos)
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
