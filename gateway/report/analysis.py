"""The numbers of a report: a capture replayed per method and sync mode, against the truth.

`replay_run` replays a capture through `replay`'s own pipeline and feeder
(`gateway.pipeline_config.replay_feeder`) and keeps what the figures need: the final pose of
every (robot, key-frame index) (the last revision counts, as a consumer of the stream would
keep it), every closed group, and each node's link counters. `summarize` turns runs into the
summary table (`summary.json`); every number in it is computed here from those poses, groups
and the truth file, never taken from elsewhere.

Conventions: errors in millimetres, the 3D distance between a pose's `position` and the
robot's true position at the pose's time `t` (the truth file's 10 ms samples, linearly
interpolated; `gateway.emulator.truth`). In an `emulate --fast` capture gateway time is the
simulation's, so no offset is applied. Percentiles are numpy's linear ones. t^u of a group is
the paper's spread of claimed timestamps (groups of two or more views, first revision only);
a node's t^u share is |its claimed time - the group's mean claimed time|.

What it does not do: estimate truth where the file has none (poses outside the truth's span
or of robots it does not know are left out of the errors, and counted).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gateway.core.events import GroupClosed, PoseEstimated
from gateway.core.pipeline import group_record
from gateway.emulator.truth import Truth
from gateway.geometry.camera import CameraModel
from gateway.io.capture import Capture
from protocol import layout as L

__all__ = [
    "Run",
    "error_stats",
    "node_t_u_ms",
    "pose_errors_mm",
    "replay_run",
    "summarize",
    "t_u_ms",
]


@dataclass(slots=True)
class Run:
    """One replay: `poses` the final pose records (one per robot and index, in time order),
    `groups` every closed group's record (revisions included), `nodes` one link record per
    node, `span_s` the capture's time span (s)."""

    method: str
    sync: str
    poses: list[dict[str, Any]]
    groups: list[dict[str, Any]]
    nodes: list[dict[str, Any]]
    span_s: float
    keyframe_period_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.method} ({self.sync})"


def final_poses(poses: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The last revision of each (robot, index), ordered by time then robot."""
    last: dict[tuple[int, int], dict[str, Any]] = {}
    for p in poses:
        last[(int(p["robot"]), int(p["index"]))] = p
    return sorted(last.values(), key=lambda p: (p["t"], p["robot"]))


def replay_run(
    capture: Capture,
    cameras: Mapping[int, CameraModel],
    method: str,
    sync: str,
    api_mode: int | None = None,
) -> Run:
    """Replay `capture` as `wmsn-gateway replay --cameras ... --method M --sync S` does."""
    from gateway.pipeline_config import replay_feeder

    mode = api_mode or int(capture.meta.get("api_mode", 2))
    feeder = replay_feeder(capture, mode, sync, cameras, method)  # type: ignore[arg-type]
    poses: list[dict[str, Any]] = []
    groups: list[dict[str, Any]] = []
    for ev in feeder.replay(capture.records):
        if isinstance(ev, PoseEstimated):
            poses.append(ev.pose_record())
        elif isinstance(ev, GroupClosed):
            groups.append(group_record(ev.group))
    pipeline = feeder.pipeline
    period_s = pipeline.config.cluster.keyframe_period_ms / 1000.0
    report_period_s = period_s * L.KEYFRAMES_PER_REPORT
    nodes = []
    for nid, rec in sorted(pipeline.registry.nodes.items()):
        last = rec.last_report_time
        expected = 0 if last is None else round((last - rec.first_seen) / report_period_s) + 1
        nodes.append(
            {
                "node": nid,
                "reports": rec.reports,
                "expected_reports": expected,
                "lost_reports": max(0, expected - rec.reports),
                "duplicates": rec.duplicates,
                "beacons_sent": rec.beacons_sent,
                "beacons_delivered": rec.beacons_delivered,
                "beacons_failed": rec.beacons_failed,
                "beacon_retries": rec.beacon_retries,
                "reboots": rec.reboots,
            }
        )
    times = [r.mono_ns for r in capture.records]
    span = (max(times) - min(times)) / 1e9 if times else 0.0
    return Run(method, sync, final_poses(poses), groups, nodes, span, period_s)


def pose_errors_mm(
    poses: Sequence[dict[str, Any]], truth: Truth
) -> tuple[list[dict[str, Any]], np.ndarray]:
    """(poses that have truth, their 3D errors in mm (N,))."""
    kept, errors = [], []
    for p in poses:
        true = truth.robot_at(int(p["robot"]), float(p["t"]))
        if true is not None:
            kept.append(p)
            errors.append(1000.0 * math.dist(p["position"], true))
    return kept, np.asarray(errors, dtype=np.float64)


def _num(v: float) -> float | None:
    return round(float(v), 6) if math.isfinite(v) else None


def error_stats(errors: np.ndarray) -> dict[str, Any]:
    """n, mean, median, p90, max and RMS of errors (any unit; None when there are none)."""
    if errors.size == 0:
        return {"n": 0, "mean": None, "median": None, "p90": None, "max": None, "rms": None}
    return {
        "n": int(errors.size),
        "mean": _num(float(errors.mean())),
        "median": _num(float(np.percentile(errors, 50))),
        "p90": _num(float(np.percentile(errors, 90))),
        "max": _num(float(errors.max())),
        "rms": _num(float(np.sqrt((errors**2).mean()))),
    }


def _first_revisions(groups: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    return [g for g in groups if not g["late"] and len(g["views"]) >= 2]


def t_u_ms(groups: Sequence[dict[str, Any]]) -> np.ndarray:
    """t^u (ms) of every group of 2+ views, first revision only."""
    return np.asarray([g["t_u_ms"] for g in _first_revisions(groups)], dtype=np.float64)


def node_t_u_ms(groups: Sequence[dict[str, Any]]) -> dict[int, np.ndarray]:
    """Per node: |claimed time - the group's mean claimed time| (ms) over groups of 2+ views."""
    out: dict[int, list[float]] = {}
    for g in _first_revisions(groups):
        ts = [v["t_claimed"] for v in g["views"]]
        mean = sum(ts) / len(ts)
        for v in g["views"]:
            out.setdefault(int(v["node"]), []).append(1000.0 * abs(v["t_claimed"] - mean))
    return {n: np.asarray(xs, dtype=np.float64) for n, xs in sorted(out.items())}


def coverage(run: Run, robots: int) -> float:
    """Share of the capture's key-frame instants (times robots) that got a pose."""
    instants = math.floor(run.span_s / run.keyframe_period_s) * max(robots, 1)
    return len(run.poses) / instants if instants else 0.0


def camera_quality(cameras_doc: Mapping[str, Any]) -> dict[str, Any]:
    """Calibration quality of a CAMERAS.json document (what `calibrate cameras` wrote)."""
    cams = cameras_doc.get("cameras", [])
    rms = np.asarray([c["rms_px"] for c in cams if "rms_px" in c], dtype=np.float64)
    werr = np.asarray(
        [c["world_error_mm"] for c in cams if "world_error_mm" in c], dtype=np.float64
    )
    return {
        "cameras": len(cams),
        "rms_px_mean": _num(float(rms.mean())) if rms.size else None,
        "rms_px_max": _num(float(rms.max())) if rms.size else None,
        "world_error_mm_mean": _num(float(werr.mean())) if werr.size else None,
    }


def summarize(
    runs: Sequence[Run],
    truth: Truth | None,
    cameras_doc: Mapping[str, Any],
    capture_path: Path,
    nodemap: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The summary table: one row per run, then the cameras and the node map."""
    rows = []
    for run in runs:
        robots = len(truth.times) if truth is not None and truth.times else 0
        robots = robots or len({p["robot"] for p in run.poses})
        row: dict[str, Any] = {
            "method": run.method,
            "sync": run.sync,
            "poses": len(run.poses),
            "groups": len(run.groups),
            "coverage": _num(coverage(run, robots)),
            "views_mean": _num(float(np.mean([len(p["views"]) for p in run.poses])))
            if run.poses
            else None,
            "t_u_ms": error_stats(t_u_ms(run.groups)),
            "latency_s": error_stats(np.asarray([p["latency_s"] for p in run.poses])),
            "lost_reports": sum(n["lost_reports"] for n in run.nodes),
            "duplicates": sum(n["duplicates"] for n in run.nodes),
        }
        if truth is not None:
            kept, err = pose_errors_mm(run.poses, truth)
            row["error_mm"] = error_stats(err)
            row["poses_without_truth"] = len(run.poses) - len(kept)
        rows.append(row)
    out: dict[str, Any] = {
        "capture": capture_path.name,
        "span_s": _num(runs[0].span_s) if runs else None,
        "runs": rows,
        "calibration": camera_quality(cameras_doc),
    }
    if nodemap is not None:
        out["nodemap"] = nodemap
    return out


def node_truth(path: Path) -> dict[int, tuple[float, float, float]]:
    """Each node's true (x, y, heading rad) from an emulator truth file (`node` records)."""
    import json

    out: dict[int, tuple[float, float, float]] = {}
    with path.open(encoding="utf-8") as f:
        for line in f:
            if '"node"' not in line or not line.endswith("\n"):
                continue
            rec = json.loads(line)
            if rec.get("type") == "node":
                pos = rec["position"]
                out[int(rec["node"])] = (
                    float(pos[0]),
                    float(pos[1]),
                    float(rec.get("heading", float("nan"))),
                )
    return out


def nodemap_against_truth(
    node_map: dict[str, Any], truth: Mapping[int, tuple[float, float, float]]
) -> dict[str, Any]:
    """A NODEMAP.json object with each node's true position, and its estimate aligned to
    the truth: a relative map by the best rigid motion (no scale, no reflection) over its good
    placed nodes (all placed ones if fewer than 3 are good), a world map as it is.

    Adds per node `true_position`, `aligned_position`, `aligned_heading`, `error_m`,
    `heading_error_deg`, and a `score` (placed, good, error mean / median / max, heading
    median) over the nodes with truth."""
    from gateway.calibration.nodemap.merge import fit_transform
    from gateway.calibration.nodemap.visionmap import wrap_angle

    nodes = [dict(n) for n in node_map["nodes"]]
    both = [n for n in nodes if n["position"] is not None and n["id"] in truth]
    use = [n for n in both if n["good"]]
    if len(use) < 3:
        use = both
    rot, shift, angle = np.eye(2), np.zeros(2), 0.0
    if node_map.get("frame") != "world" and len(use) >= 2:
        src = np.asarray([n["position"] for n in use], dtype=np.float64)
        dst = np.asarray([truth[n["id"]][:2] for n in use], dtype=np.float64)
        t = fit_transform(src, dst, scale=False, reflection=False)
        rot, shift, angle = t.rot, t.shift, t.angle
    errors, herrors = [], []
    for n in nodes:
        true = truth.get(n["id"])
        n["true_position"] = None if true is None else [true[0], true[1]]
        n["true_heading"] = None if true is None or not math.isfinite(true[2]) else true[2]
        n["aligned_position"] = n["aligned_heading"] = n["error_m"] = None
        n["heading_error_deg"] = None
        if n["position"] is None:
            continue
        p = np.asarray(n["position"], dtype=np.float64) @ rot.T + shift
        n["aligned_position"] = [round(float(p[0]), 6), round(float(p[1]), 6)]
        if n["heading"] is not None:
            n["aligned_heading"] = round(float(wrap_angle(n["heading"] + angle)), 6)
        if true is not None:
            n["error_m"] = round(float(math.dist(p, true[:2])), 6)
            errors.append(n["error_m"])
            if n["aligned_heading"] is not None and math.isfinite(true[2]):
                he = abs(float(wrap_angle(n["aligned_heading"] - true[2])))
                n["heading_error_deg"] = round(math.degrees(he), 4)
                herrors.append(n["heading_error_deg"])
    err = np.asarray(errors, dtype=np.float64)
    score = {
        "nodes": len(nodes),
        "placed": sum(1 for n in nodes if n["position"] is not None),
        "good": sum(1 for n in nodes if n["good"]),
        "error_m": error_stats(err),
        "heading_error_deg": error_stats(np.asarray(herrors, dtype=np.float64)),
    }
    return {**node_map, "nodes": nodes, "score": score}


def check_truth_file(path: Path | None) -> None:
    """Raise CommandError (one sentence) when `path` is given and is not a readable file."""
    from gateway.commands import CommandError

    if path is not None and not path.is_file():
        raise CommandError(f"no such truth file: {path}")


def truth_summary(poses: Sequence[dict[str, Any]], truth_path: Path) -> str:
    """The line `replay --truth` prints: the 3D error of the final poses against the truth."""
    from gateway.emulator.truth import read_truth

    _, err = pose_errors_mm(final_poses(poses), read_truth(truth_path))
    if err.size == 0:
        return f"3D error against {truth_path}: no pose falls within the truth's robots and span"
    s = error_stats(err)
    return (
        f"3D error against {truth_path} over {s['n']} poses: mean {s['mean']:.1f} mm, "
        f"median {s['median']:.1f} mm, p90 {s['p90']:.1f} mm, max {s['max']:.1f} mm"
    )
