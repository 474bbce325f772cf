"""Map merging (thesis 3.3): grow a global map from a base node's local map, one local map at a time.

Rule (thesis 3.3, steps 1-5): the next local map merged is, among the good nodes the global
map already holds (step 1's "neighboring node" of the partial map) whose maps share at least
three IDs with it, the one with the most IDs not yet in it; it is brought into
the global frame by the best transform fitted on the common IDs (eq. in 3.3:
x' = b R x + T, R a rotation or a reflection) and its unknown IDs are added. Repeat until no
good map has anything to add.

Why only nodes already in the map: a far node whose map just touches the global map shares few
IDs with it, on the grid often three nearly on one line, which a fit that allows reflection
cannot orient (the mirror about that line fits as well). Taken because it has the most unknown
IDs, such a map put 63 % of the nodes of seed 0 at 5 % error at wrong places; at 5 % error 8 of
20 seeds failed so, against 4 of 20 (each with 2-3 nodes off) with this rule.

Cost: the thesis' "search the next best node" is a scan of all nodes per merge (quadratic).
Here a lazy max-heap keyed on the unknown count does the same selection: when IDs are placed,
only the maps that contain them are re-keyed (an inverted index id -> maps), so the whole merge
is O(sum of local map sizes * log N), linear in N for a fixed density.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class Transform:
    """x' = scale * x @ rot.T + shift. rot (2, 2) may be a reflection (det -1)."""

    rot: FloatArray
    scale: float
    shift: FloatArray

    def apply(self, xy: FloatArray) -> FloatArray:
        return np.asarray(self.scale * xy @ self.rot.T + self.shift, dtype=np.float64)

    @property
    def reflected(self) -> bool:
        return bool(np.linalg.det(self.rot) < 0.0)

    @property
    def angle(self) -> float:
        """Rotation angle in radians (meaningful when not reflected)."""
        return float(np.arctan2(self.rot[1, 0], self.rot[0, 0]))


def fit_transform(
    src: FloatArray,
    dst: FloatArray,
    *,
    scale: bool,
    reflection: bool,
    weights: FloatArray | None = None,
) -> Transform:
    """Least-squares transform taking src (K, 2) onto dst (K, 2) (Kabsch / Procrustes).

    scale allows a similarity transform; reflection allows det(rot) = -1 (thesis: "rotation
    and reflection factor"). Needs K >= 2 (K >= 3 for a meaningful reflection decision).
    """
    w = np.ones(src.shape[0]) if weights is None else weights
    wsum = float(w.sum())
    mu_s = (w[:, None] * src).sum(axis=0) / wsum
    mu_d = (w[:, None] * dst).sum(axis=0) / wsum
    a = src - mu_s
    b = dst - mu_d
    if not reflection:
        # A proper rotation in 2D in closed form (what the SVD below gives, without it): the
        # angle maximising sum w b.(R a) is atan2(sum w a x b, sum w a . b).
        wb = w[:, None] * b
        dot = float((wb * a).sum())
        cross = float((wb[:, 1] * a[:, 0] - wb[:, 0] * a[:, 1]).sum())
        theta = math.atan2(cross, dot)
        c, s_ = math.cos(theta), math.sin(theta)
        rot = np.array([[c, -s_], [s_, c]])
        s = 1.0
        if scale:
            var = float((w * (a**2).sum(axis=1)).sum())
            s = math.hypot(dot, cross) / var if var > 0.0 else 1.0
        return Transform(rot=rot, scale=s, shift=mu_d - s * mu_s @ rot.T)
    cov = (w[:, None] * b).T @ a
    u, sig, vt = np.linalg.svd(cov)
    d = np.ones(2)
    if not reflection and np.linalg.det(u @ vt) < 0.0:
        d[1] = -1.0
    rot = u @ np.diag(d) @ vt
    s = 1.0
    if scale:
        var = float((w * (a**2).sum(axis=1)).sum())
        s = float((sig * d).sum() / var) if var > 0.0 else 1.0
    shift = mu_d - s * mu_s @ rot.T
    return Transform(rot=rot, scale=s, shift=shift)


@dataclass(frozen=True, slots=True)
class LocalMap:
    """A node's local map: ids (K,) node indices (ids[0] is the node itself), xy (K, 2) metres
    in the node's own frame (heading along +x)."""

    ids: IntArray
    xy: FloatArray


@dataclass(frozen=True, slots=True)
class MergeResult:
    """positions (N, 2) NaN where unplaced; transforms: node -> transform of its merged map;
    order: merged nodes, base first."""

    positions: FloatArray
    transforms: dict[int, Transform]
    order: list[int]


def choose_base(good: npt.NDArray[np.bool_], neighbours: list[IntArray]) -> int | None:
    """Thesis 2.2 steps 2-3: the lowest index if good, else a good node found by walking out
    through neighbours (breadth first, lowest index first, instead of the thesis' random pick)."""
    n = len(good)
    if n == 0:
        return None
    seen = np.zeros(n, dtype=bool)
    for start in range(n):
        if seen[start]:
            continue
        queue = [start]
        seen[start] = True
        while queue:
            k = queue.pop(0)
            if good[k]:
                return k
            for j in neighbours[k]:
                if not seen[j]:
                    seen[j] = True
                    queue.append(int(j))
    return None


def merge_maps(
    maps: list[LocalMap | None],
    good: npt.NDArray[np.bool_],
    base: int,
    *,
    scale: bool,
    reflection: bool,
    min_common: int = 3,
    gate: float | None = None,
) -> MergeResult:
    """Greedy merge of the good local maps into the base node's frame (thesis 3.3).

    gate (metres), when given, makes each fit robust: common IDs farther than gate from the
    global map after a first fit are left out of a second fit, and a map whose fit still leaves
    most common IDs beyond the gate is not merged.
    """
    n = len(maps)
    positions = np.full((n, 2), np.nan)
    placed = np.zeros(n, dtype=bool)
    transforms: dict[int, Transform] = {}
    order: list[int] = []
    member_of: list[list[int]] = [[] for _ in range(n)]
    for k, lm in enumerate(maps):
        if lm is not None and good[k]:
            for x in lm.ids:
                member_of[int(x)].append(k)
    unknown = np.array([len(lm.ids) if lm is not None else 0 for lm in maps], dtype=np.int64)
    common = np.zeros(n, dtype=np.int64)
    done = np.zeros(n, dtype=bool)
    heap: list[tuple[int, int]] = []

    def place(ids: IntArray, xy: FloatArray) -> None:
        new = ~placed[ids]
        for x, p in zip(ids[new], xy[new], strict=True):
            positions[x] = p
            placed[x] = True
            for k in member_of[int(x)]:
                unknown[k] -= 1
                common[k] += 1
                if not done[k] and placed[k] and common[k] >= min_common and unknown[k] > 0:
                    heapq.heappush(heap, (-int(unknown[k]), k))

    base_map = maps[base]
    if base_map is None:
        return MergeResult(positions=positions, transforms=transforms, order=order)
    done[base] = True
    transforms[base] = Transform(rot=np.eye(2), scale=1.0, shift=np.zeros(2))
    order.append(base)
    place(base_map.ids, base_map.xy)

    while heap:
        neg, k = heapq.heappop(heap)
        if done[k] or -neg != unknown[k] or unknown[k] <= 0:
            continue
        done[k] = True
        lm = maps[k]
        assert lm is not None
        mask = placed[lm.ids]
        src, dst = lm.xy[mask], positions[lm.ids[mask]]
        t = fit_transform(src, dst, scale=scale, reflection=reflection)
        if gate is not None:
            err = np.linalg.norm(t.apply(src) - dst, axis=1)
            inl = err < gate
            if inl.sum() < min_common or inl.sum() < 0.5 * len(err):
                continue
            t = fit_transform(src[inl], dst[inl], scale=scale, reflection=reflection)
        transforms[k] = t
        order.append(k)
        place(lm.ids[~mask], t.apply(lm.xy[~mask]))
    return MergeResult(positions=positions, transforms=transforms, order=order)
