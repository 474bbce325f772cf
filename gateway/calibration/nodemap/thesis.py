"""The thesis' location calibration (chapters 2.2 and 3), reproduced as written.

1. Local maps (3.1): ID map by classical MDS over the distance matrix of the 2-hop
   neighbourhood (every range measured between two of its members, shortest paths for the
   rest, eq. 15-16), with the "optional refinement step" that 3.1.2 lists as step 4 of ID
   map generation (SMACOF here); vision map; ID association by centroid alignment and a
   1-degree rotation search with the reflected ID map tried too, then ICP.
2. Validation (3.2): Procrustes against neighbours' maps, good when the MSE < 1 r^2.
3. Merging (3.3): base = lowest id that validates (else the nearest good neighbour); merge the
   good map, of a node the global map already holds (step 1's "neighboring node"), with the
   most unknown IDs and >= 3 common IDs by the best transform of 3.3 step 3,
   "R a combination of the rotation and reflection factor and T the translation factor" (no
   scale: the local maps are the vision maps' metric coordinates; with a fitted scale, which
   shrinks a little at each merge, seed 1 at 10 % ended 0.28 r off truth in median and 2 % of
   its nodes off their grid place), until nothing is left to add.

Headings: the thesis takes them from a compass (assumption 2). With compass readings they are
reported as given; without, a merged node's heading is the rotation of its merge transform
(its local map is in its own orientation) and is unknown (NaN) for nodes never merged or
merged through a reflection. Nodes in no good local map stay unplaced (NaN), as in the thesis.
Choices the thesis leaves open are named where they are made: which points enter the
centroids of the association (association.py), the worst neighbour decides in validation,
breadth-first instead of random base fallback, closest-point conflicts by distance, and a
vote on the global map's chirality (below).
"""

from __future__ import annotations

import numpy as np

from gateway.calibration.nodemap.association import associate_thesis
from gateway.calibration.nodemap.idmap import RangeGraph
from gateway.calibration.nodemap.measurements import Measurements
from gateway.calibration.nodemap.merge import choose_base, merge_maps
from gateway.calibration.nodemap.nodemap import (
    NodeMap,
    build_local_maps,
    estimate_unit,
    range_residuals,
    to_world,
)
from gateway.calibration.nodemap.validation import validate_procrustes


def calibrate_thesis(meas: Measurements, *, good_mse: float = 1.0, refine: bool = True) -> NodeMap:
    """Run the thesis' algorithm; good_mse is the validation threshold in r^2, refine runs the
    optional least-squares refinement of the ID map (thesis 3.1.2 step 4)."""
    graph = RangeGraph.from_measurements(meas)
    unit = estimate_unit(meas, graph)
    maps = build_local_maps(meas, graph, associate_thesis, unit, refine=refine)
    good = validate_procrustes(maps, graph, threshold=good_mse * unit**2)
    neighbours = [graph.neighbours(k) for k in range(meas.n)]
    base = choose_base(good, neighbours)
    positions = np.full((meas.n, 2), np.nan)
    headings = np.full(meas.n, np.nan)
    if base is not None:
        merged = merge_maps(maps, good, base, scale=False, reflection=True)
        positions = merged.positions
        rots = [t.rot for t in merged.transforms.values()]
        # Symmetry (thesis 4.2.2): a local map merged through a reflection has a mirrored ID
        # association (a camera image is never mirrored). When such maps outnumber the others,
        # the base map was the mirrored one: mirror the global map back.
        if sum(bool(np.linalg.det(r) < 0.0) for r in rots) > len(rots) / 2:
            flip = np.diag([1.0, -1.0])
            positions = positions @ flip.T
            rots = [flip @ r for r in rots]
        for k, r in zip(merged.transforms, rots, strict=True):
            if np.linalg.det(r) > 0.0:
                headings[k] = float(np.arctan2(r[1, 0], r[0, 0]))
    has_compass = np.isfinite(meas.compass)
    if has_compass.any():
        headings = np.where(has_compass, meas.compass, np.nan)
        frame, positions, _ = to_world(meas, positions, headings)
    else:
        frame, positions, headings = to_world(meas, positions, headings)
    return NodeMap(
        frame=frame,
        method="thesis",
        unit_m=unit,
        ids=meas.ids,
        positions=positions,
        headings=headings,
        good=good,
        residual_m=range_residuals(meas, positions),
    )
