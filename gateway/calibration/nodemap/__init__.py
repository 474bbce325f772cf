"""The node map: where every node stands and which way it faces, from ranges and vision.

`calibrate_nodes(meas, method="ours" | "thesis") -> NodeMap`; `meas` is a MEAS.json object
(dict), a path to one, or parsed `Measurements`. See docs/nodemap.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, get_args

from gateway.calibration.nodemap.measurements import (
    Measurements,
    MeasurementsError,
    load_measurements,
    parse_measurements,
)
from gateway.calibration.nodemap.nodemap import NodeMap

# The node-map methods' registry: CLI choices, the API's request model and docs derive from it.
NodeMapMethod = Literal["ours", "thesis"]
METHODS: tuple[NodeMapMethod, ...] = get_args(NodeMapMethod)
DEFAULT_METHOD: NodeMapMethod = "ours"


def calibrate_nodes(
    meas: Measurements | dict[str, Any] | str | Path, method: str = "ours"
) -> NodeMap:
    """Calibrate the node map from measurements with the named method.

    Runs with one BLAS thread: the work is thousands of small eigen-decompositions and solves,
    which threads only slow down (1,024 nodes: about 3 s on one thread, 11 s with the default
    threads on a loaded 2-core machine; BENCHMARKS.md "Node map")."""
    from threadpoolctl import threadpool_limits

    if isinstance(meas, str | Path):
        meas = load_measurements(meas)
    elif isinstance(meas, dict):
        meas = parse_measurements(meas)
    with threadpool_limits(limits=1, user_api="blas"):
        return _calibrate(meas, method)


def _calibrate(meas: Measurements, method: str) -> NodeMap:
    if method == "thesis":
        from gateway.calibration.nodemap.thesis import calibrate_thesis

        return calibrate_thesis(meas)
    if method == "ours":
        from gateway.calibration.nodemap.ours import calibrate_ours

        return calibrate_ours(meas)
    raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")


__all__ = [
    "METHODS",
    "Measurements",
    "MeasurementsError",
    "NodeMap",
    "calibrate_nodes",
    "load_measurements",
    "parse_measurements",
]
