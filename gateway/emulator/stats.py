"""What a scenario produces as the gateway would see it: views per group and t^u.

    python -m gateway.emulator.stats [--scenario paper-room1] [--seed 0] [--duration 300]
                                     [--set name=value ...]

Runs the scenario in fast mode (stand-in gateway beacons), decodes the port output with
`protocol` only, drops duplicate reports (same node and seq), and groups the valid key frames
that have at least one block by key-frame index (SYNCED reports only). For each group of two or
more views it prints how many views it has and t^u, the spread (max - min) of the claimed
timestamps (the paper's measure, Figs. 11-13), and, from the ground truth, the spread of the
true sampling instants of the same key frames. It also prints, per node, the paper's Table 2
measure: the share of samples (valid key frames with a block) whose helmet block is at least
25 px high, in the PIXY's 320 x 200 block coordinates and, since the paper does not say in
which image it counts pixels, at least 12.5 block px (25 px of the 640 x 400 frame the PIXY
processes). The helmet block is the block nearest the helmet's true projection at the key
frame's true sampling instant (within its own height, at least 6 px): a floor reflection or
a static object of the helmet's colour is a sample, but not a detection. The figures in docs/emulator.md come from here.
"""

from __future__ import annotations

import argparse
import collections
import math
import statistics
from typing import Any

from gateway.emulator.camera import CameraModel
from gateway.emulator.fast import run_fast
from gateway.emulator.scenarios import ScenarioParams, build, parse_override, scenario
from gateway.emulator.world import Robot
from protocol import layout as L
from protocol import messages as M
from protocol import xbee as X


class _Collect:
    def __init__(self) -> None:
        self.rx: list[bytes] = []

    def write(
        self, direction: str, data: bytes, mono_ns: int | None = None, wall_ns: int | None = None
    ) -> None:
        if direction == "rx":
            self.rx.append(data)


def group_stats(params: ScenarioParams, seed: int, duration_s: float) -> dict[str, Any]:
    col = _Collect()
    true_t: dict[tuple[int, int], float] = {}

    def sink(rec: dict[str, Any]) -> None:
        if rec["type"] == "keyframe":
            true_t[(rec["node"], rec["index"])] = rec["t_true"]

    run_fast(params, seed, duration_s, capture=col, truth=_Sink(sink))
    world = build(params, seed)
    cams = {n.node_id: n.camera for n in world.nodes if n.camera is not None}
    dec = X.FrameDecoder(2)
    seen: set[tuple[int, int]] = set()
    groups: dict[int, dict[int, int]] = collections.defaultdict(dict)
    heights: dict[int, list[int]] = collections.defaultdict(list)
    reports = duplicates = 0
    for chunk in col.rx:
        for f in dec.feed(chunk):
            if not isinstance(f, X.ReceivePacket | X.ExplicitRxIndicator):
                continue
            m = M.decode(f.data)
            if not isinstance(m, M.DetectionReport):
                continue
            if (m.node_id, m.seq) in seen:
                duplicates += 1
                continue
            seen.add((m.node_id, m.seq))
            reports += 1
            if not m.flags & L.DR_FLAG_SYNCED:
                continue
            for k, kf in enumerate(m.key_frames):
                valid = m.flags & (L.DR_FLAG_KF0_VALID if k == 0 else L.DR_FLAG_KF1_VALID)
                if valid and kf.blocks:
                    groups[kf.time_ms // 500][m.node_id] = kf.time_ms
                    t = true_t.get((m.node_id, kf.time_ms // 500))
                    cam = cams.get(m.node_id)
                    if t is not None and cam is not None:
                        heights[m.node_id].append(_helmet_height(cam, world.robots, kf.blocks, t))
    views = collections.Counter(len(g) for g in groups.values())
    tu = [max(g.values()) - min(g.values()) for g in groups.values() if len(g) >= 2]
    spread = [
        1000.0 * (max(ts) - min(ts))
        for idx, g in groups.items()
        if len(g) >= 2
        for ts in [[true_t[(n, idx)] for n in g if (n, idx) in true_t]]
        if len(ts) >= 2
    ]
    return {
        "reports": reports,
        "duplicates": duplicates,
        "groups": dict(sorted(views.items())),
        "t_u_mean_ms": statistics.fmean(tu) if tu else 0.0,
        "t_u_over_20ms": sum(1 for v in tu if v > 20) / len(tu) if tu else 0.0,
        "t_u_max_ms": max(tu, default=0),
        "true_spread_mean_ms": statistics.fmean(spread) if spread else 0.0,
        "true_spread_over_20ms": sum(1 for v in spread if v > 20) / len(spread) if spread else 0.0,
        "true_spread_max_ms": max(spread, default=0.0),
        "table2_25px": {
            n: round(sum(h >= 25 for h in hs) / len(hs), 3) for n, hs in sorted(heights.items())
        },
        "table2_12.5px": {
            n: round(sum(2 * h >= 25 for h in hs) / len(hs), 3) for n, hs in sorted(heights.items())
        },
        "samples": {n: len(hs) for n, hs in sorted(heights.items())},
    }


def _helmet_height(
    cam: CameraModel, robots: list[Robot], blocks: tuple[M.Block, ...], t: float
) -> int:
    """Height (px) of the block that is a helmet at true time t, 0 when none is."""
    best = 0
    for r in robots:
        uv = cam.project(r.position(t))
        if uv is None:
            continue
        for b in blocks:
            if b.signature != r.signature:
                continue
            if math.hypot(b.x - uv[0], b.y - uv[1]) <= max(6.0, float(b.height)):
                best = max(best, b.height)
    return best


class _Sink:
    def __init__(self, fn: Any) -> None:
        self.fn = fn

    def write(self, line: str) -> int:
        import json

        self.fn(json.loads(line))
        return len(line)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m gateway.emulator.stats", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--scenario", default="paper-room1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args(argv)
    over = dict(parse_override(s) for s in args.set)
    s = group_stats(scenario(args.scenario, **over), args.seed, args.duration)
    print(f"scenario {args.scenario} seed {args.seed} duration {args.duration:g} s")
    for k, v in s.items():
        print(f"  {k}: {v:.3f}" if isinstance(v, float) else f"  {k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
