"""The node map: where every node stands and which way it faces, from ranges and vision.

`calibrate_nodes(meas, method="ours" | "thesis") -> NodeMap`; `meas` is a MEAS.json object
(dict), a path to one, or parsed `Measurements`. See docs/nodemap.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gateway.calibration.nodemap.measurements import (
    Measurements,
    MeasurementsError,
    load_measurements,
    parse_measurements,
)
from gateway.calibration.nodemap.nodemap import NodeMap

METHODS = ("ours", "thesis")


def calibrate_nodes(
    meas: Measurements | dict[str, Any] | str | Path, method: str = "ours"
) -> NodeMap:
    """Calibrate the node map from measurements with the named method."""
    if isinstance(meas, str | Path):
        meas = load_measurements(meas)
    elif isinstance(meas, dict):
        meas = parse_measurements(meas)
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
