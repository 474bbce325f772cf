"""Reading the emulator's ground truth (`emulate --truth FILE`, docs/emulator.md "Ground truth").

JSON lines: robot positions every 10 ms of simulated time, one record per sampled key frame
(claimed and true instants) and one per node. `read_truth` tolerates a last line still being
written (the file of a running emulator), so `demo` can read it while the emulator runs.
"""

from __future__ import annotations

import bisect
import json
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Truth", "read_truth"]


@dataclass(slots=True)
class Truth:
    times: dict[int, list[float]] = field(default_factory=dict)  # robot -> t (s), ascending
    positions: dict[int, list[list[float]]] = field(default_factory=dict)  # robot -> [x, y, z]
    keyframes: dict[tuple[int, int], float] = field(default_factory=dict)  # (node, k) -> t_true
    nodes: dict[int, list[float]] = field(default_factory=dict)  # node -> [x, y, z]

    def robot_at(self, robot: int, t: float) -> list[float] | None:
        """Linear interpolation between the samples around t; None outside the recorded span."""
        ts = self.times.get(robot)
        if not ts or t < ts[0] or t > ts[-1]:
            return None
        i = bisect.bisect_left(ts, t)
        if ts[i] == t or i == 0:
            return self.positions[robot][i]
        a, b = ts[i - 1], ts[i]
        w = (t - a) / (b - a)
        pa, pb = self.positions[robot][i - 1], self.positions[robot][i]
        return [pa[k] + w * (pb[k] - pa[k]) for k in range(3)]


def read_truth(path: str | Path) -> Truth:
    truth = Truth()
    path = Path(path)
    if not path.exists():
        return truth
    with path.open(encoding="utf-8") as f:
        for line in f:
            if not line.endswith("\n"):
                break  # the emulator may be writing this line right now
            rec = json.loads(line)
            kind = rec.get("type")
            if kind == "robot":
                truth.times.setdefault(rec["robot"], []).append(rec["t"])
                truth.positions.setdefault(rec["robot"], []).append(rec["position"])
            elif kind == "keyframe":
                truth.keyframes[(rec["node"], rec["index"])] = rec["t_true"]
            elif kind == "node":
                truth.nodes[rec["node"]] = rec["position"]
    return truth
