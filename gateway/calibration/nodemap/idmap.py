"""ID maps: each node's 2-hop neighbourhood laid out in 2D from ranges alone (thesis 3.1.2).

The distance matrix holds every range measured between two members of the node's 2-hop
neighbourhood (thesis 2.2); the missing pairs get shortest-path distances
(scipy.sparse.csgraph, Dijkstra on the small local graph; the thesis uses Floyd, eq. 15-16, which
gives the same distances), and classical MDS (thesis 2.3.3) turns the distance matrix into 2D
coordinates with IDs but an arbitrary rotation, reflection and translation.

`smacof_refine` is the "optional refinement step" of thesis 2.3.3 and 3.1.2 (step 4):
weighted SMACOF (Guttman transform) that fits the map to the measured ranges and only loosely to
the shortest paths, which are longer than the straight lines they stand in for.

Cost: everything is per node on matrices of the neighbourhood size (about 25-60 nodes at the
thesis' density), so all N maps cost O(N) time; no N x N matrix is ever built.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import shortest_path

from gateway.calibration.nodemap.measurements import Measurements

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class RangeGraph:
    """Symmetric range graph over node indices. weights: CSR (N, N) metres; adj: same pattern."""

    weights: csr_matrix

    @classmethod
    def from_measurements(cls, meas: Measurements) -> RangeGraph:
        n = meas.n
        a, b = meas.edges[:, 0], meas.edges[:, 1]
        w = coo_matrix(
            (
                np.concatenate([meas.dist, meas.dist]),
                (np.concatenate([a, b]), np.concatenate([b, a])),
            ),
            shape=(n, n),
        ).tocsr()
        w.sort_indices()
        return cls(weights=w)

    def neighbours(self, k: int) -> IntArray:
        w = self.weights
        return np.asarray(w.indices[w.indptr[k] : w.indptr[k + 1]], dtype=np.int64)

    def among(self, members: IntArray) -> tuple[IntArray, IntArray, FloatArray]:
        """The ranges measured between members (M,) (distinct node indices), both directions:
        rows (E,), cols (E,) positions in members, dist (E,) metres.

        Reads only the members' own rows (cost their degree times log M): unlike sparse
        fancy indexing (`weights[members][:, members]`, which walks all N columns for each
        call), it does no work in the size of the whole graph, so one call per local map
        keeps the maps' total linear in N."""
        w = self.weights
        members = np.asarray(members, dtype=np.int64)
        starts = w.indptr[members].astype(np.int64)
        counts = w.indptr[members + 1].astype(np.int64) - starts
        total = int(counts.sum())
        rows = np.repeat(np.arange(len(members), dtype=np.int64), counts)
        first = np.cumsum(counts) - counts
        at = np.arange(total, dtype=np.int64) + np.repeat(starts - first, counts)
        cols, dist = w.indices[at].astype(np.int64), np.asarray(w.data[at], dtype=np.float64)
        order = np.argsort(members, kind="stable")
        sorted_members = members[order]
        loc = np.minimum(np.searchsorted(sorted_members, cols), len(members) - 1)
        inside = sorted_members[loc] == cols
        return rows[inside], order[loc[inside]], dist[inside]


@dataclass(frozen=True, slots=True)
class IdMap:
    """One node's ID map. members: (M,) node indices, members[0] is the node itself;
    xy: (M, 2) metres in an arbitrary frame; measured: (M, M) bool, True where a range was measured;
    dist: (M, M) metres, measured or shortest-path distances."""

    members: IntArray
    xy: FloatArray
    measured: npt.NDArray[np.bool_]
    dist: FloatArray


def local_distances(
    graph: RangeGraph, k: int
) -> tuple[IntArray, FloatArray, npt.NDArray[np.bool_]]:
    """2-hop neighbourhood of node k with its distance matrix (shortest paths for missing pairs).

    Thesis 2.2 and 3.1.2: the node "can construct a distance matrix for its 2-hop communication
    neighborhood", so every range measured between two members is used, including the ranges
    between two 2-hop neighbours (they reach k through the 1-hop neighbours); only pairs out of
    radio range get shortest-path distances (eq. 15-16). Leaving the 2-hop to 2-hop ranges out
    makes most of the matrix shortest paths and the MDS map about 60 times worse in true MSE
    (0.2 r^2 instead of 0.004 r^2 at 10 % placement error). Returns members (M,) with k
    first, dist (M, M) metres, measured (M, M) bool.
    """
    w = graph.weights
    hop1 = graph.neighbours(k)
    inner = np.concatenate([[k], hop1])
    rows = [w.indices[w.indptr[j] : w.indptr[j + 1]] for j in inner]
    hop2 = np.setdiff1d(np.concatenate(rows), inner) if len(rows) else np.zeros(0, np.int64)
    members = np.concatenate([inner, hop2]).astype(np.int64)
    m = len(members)
    row, col, d = graph.among(members)  # rows in order: CSR directly
    indptr = np.searchsorted(row, np.arange(m + 1))
    local = csr_matrix((d, col, indptr), shape=(m, m))
    measured = np.zeros((m, m), dtype=bool)
    measured[row, col] = True
    dist = shortest_path(local, method="D", directed=False)
    return members, np.asarray(dist, dtype=np.float64), measured


def classical_mds(dist: FloatArray, dim: int = 2) -> FloatArray:
    """Classical (Torgerson) MDS: dist (M, M) -> (M, dim) centred coordinates (thesis 2.3.3)."""
    m = dist.shape[0]
    d2 = dist**2
    # Double centring B = -1/2 J D^2 J without forming J.
    b = -0.5 * (d2 - d2.mean(axis=0)[None, :] - d2.mean(axis=1)[:, None] + d2.mean())
    vals, vecs = np.linalg.eigh(b)
    top = np.argsort(vals)[::-1][:dim]
    scale = np.sqrt(np.clip(vals[top], 0.0, None))
    out = vecs[:, top] * scale[None, :]
    if out.shape[1] < dim or m < dim:
        out = np.pad(out, ((0, 0), (0, dim - out.shape[1])))
    return np.asarray(out, dtype=np.float64)


def smacof_refine(
    xy: FloatArray,
    dist: FloatArray,
    measured: npt.NDArray[np.bool_],
    *,
    path_weight: float = 0.02,
    iterations: int = 30,
) -> FloatArray:
    """Weighted SMACOF: refine xy (M, 2) so its distances fit dist (M, M).

    Measured pairs have weight 1, shortest-path pairs path_weight (they only hold the map
    together where ranges are sparse). Returns the refined (M, 2) coordinates.
    """
    m = xy.shape[0]
    if m < 3:
        return xy
    wts = np.where(measured, 1.0, path_weight)
    np.fill_diagonal(wts, 0.0)
    v = -wts
    np.fill_diagonal(v, wts.sum(axis=1))
    ones = np.ones((m, m)) / m
    v_pinv = np.linalg.inv(v + ones) - ones / m
    # Guttman transform x <- V^+ B(x) x with B(x) = diag(rowsum(q)) - q, q = w d / |x_i - x_j|
    # (0 where two points coincide and on the diagonal, where w is 0).
    target = wts * dist
    x = xy.copy()
    for _ in range(iterations):
        dx = x[:, 0, None] - x[None, :, 0]
        dy = x[:, 1, None] - x[None, :, 1]
        cur = np.sqrt(dx * dx + dy * dy)
        ratio = np.divide(target, cur, out=np.zeros_like(cur), where=cur > 1e-12)
        x = v_pinv @ (ratio.sum(axis=1)[:, None] * x - ratio @ x)
    return np.asarray(x, dtype=np.float64)


def build_id_map(graph: RangeGraph, k: int, *, refine: bool) -> IdMap:
    """The ID map of node k: MDS over its 2-hop distances, optionally SMACOF-refined."""
    members, dist, measured = local_distances(graph, k)
    if not np.all(np.isfinite(dist)):
        # Cannot happen inside a 2-hop neighbourhood (all paths go through k); be safe anyway.
        dist = np.where(
            np.isfinite(dist), dist, np.nanmax(np.where(np.isfinite(dist), dist, 0)) * 2
        )
    xy = classical_mds(dist)
    if refine:
        xy = smacof_refine(xy, dist, measured)
    return IdMap(members=members, xy=xy, measured=measured, dist=dist)
