"""3D fusion against the emulator's truth (issue 5), every method under coarse and fine sync.

For each case (room, trajectory, robots) and each sync mode, this runs
`wmsn-gateway emulate --fast` (nodes in that sync mode, with --truth and --calibration-obs),
calibrates the cameras from the OBS.json (`calibrate cameras`, refined), then replays the
capture in-process through the Pipeline in the same sync mode once per fusion method, and
compares every pose with the truth.

Truth: the robot's position (truth file, 10 ms steps, linearly interpolated) at the pose's
time `t`, the group's instant in gateway time (the mean of its views' estimated sampling
instants; in a --fast capture the gateway's time base is the simulation's). That is what a
pose record claims: "robot r was at this position at time t". A second figure, for the
paper's methods that do not compensate motion, compares with the mean of the robot's
positions at the views' true sampling instants (keyframe truth records), which does not
charge them for time-sync error.

Methods: the five of `--method`, plus "rls+edges" and "ta+edges", the paper's methods with
our correction of boxes cut by the image border (fusion.py), to show how much of robust's
gain is that correction. Robust uses it, motion compensation and its reprojection fit.

Cases (the paper's categories, section 5): easy = one robot, circle and cross, in room 1
and room 2; moderate = two robots on squares; hard = two robots on crosses. The paper
reports RLS mean errors only for the easy category (88.53 / 235.78 mm room 1 circle / cross,
137.48 / 183.53 mm room 2 circle / cross); for TA and TAA only that about 20 % of errors
exceed 200 mm (room 1) or 300 mm (room 2). The paper gives no robot speed; the emulator's is
0.25 m/s. One extra case (not the paper's) runs room 1's circle at 1 m/s, where time sync
matters more.

    python bench/bench_fusion.py [--duration 120] [--seed 1] [--quick]
"""

from __future__ import annotations

import argparse
import bisect
import dataclasses
import json
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gateway.calibration.camera_files import load_cameras
from gateway.commands.replay import CaptureFeeder
from gateway.core.events import PoseEstimated
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.geometry.camera import CameraModel
from gateway.geometry.triangulation import METHODS, Method
from gateway.io.capture import read_capture

PAPER_RLS_MM = {
    ("paper-room1", "circle"): 88.53,
    ("paper-room1", "cross"): 235.78,
    ("paper-room2", "circle"): 137.48,
    ("paper-room2", "cross"): 183.53,
}


@dataclass(frozen=True)
class Case:
    scenario: str
    trajectory: str
    robots: int
    speed: float | None = None  # m/s; None: the scenario's (0.25)

    @property
    def category(self) -> str:
        if self.speed is not None:
            return "extra"
        if self.robots == 1:
            return "easy"
        return "moderate" if self.trajectory == "square" else "hard"

    @property
    def name(self) -> str:
        fast = f" {self.speed:g}m/s" if self.speed is not None else ""
        return f"{self.scenario.removeprefix('paper-')} {self.trajectory} x{self.robots}{fast}"


VARIANTS: dict[str, tuple[Method, bool | None]] = {m: (m, None) for m in METHODS}
VARIANTS.update({"rls+edges": ("rls", True), "ta+edges": ("ta", True)})


def cases(quick: bool) -> list[Case]:
    if quick:
        return [Case("paper-room1", "circle", 1)]
    out = [Case(s, t, 1) for s in ("paper-room1", "paper-room2") for t in ("circle", "cross")]
    out += [Case(s, t, 2) for s in ("paper-room1", "paper-room2") for t in ("square", "cross")]
    out.append(Case("paper-room1", "circle", 1, speed=1.0))
    return out


def run(cmd: list[str]) -> None:
    subprocess.run([sys.executable, "-m", "gateway", *cmd], check=True, capture_output=True)


def emulate(d: Path, case: Case, sync: str, duration: float, seed: int) -> tuple[Path, Path, Path]:
    stem = d / f"{case.scenario}-{case.trajectory}-{case.robots}-{case.speed}-{sync}"
    cap, truth, obs, cams = (Path(f"{stem}.{e}") for e in ("wcap", "truth", "obs", "cams"))
    cmd = ["emulate", "--scenario", case.scenario, "--fast", "--duration", str(duration)]
    cmd += ["--sync", sync, "--seed", str(seed), "--capture", str(cap), "--truth", str(truth)]
    cmd += ["--calibration-obs", str(obs), "--set", f"trajectory={case.trajectory}"]
    cmd += ["--set", f"robots={case.robots}"]
    if case.speed is not None:
        cmd += ["--set", f"speed={case.speed}"]
    run(cmd)
    run(["calibrate", "cameras", str(obs), "--out", str(cams)])
    return cap, truth, cams


def replay(
    cap: Path,
    sync: str,
    cameras: dict[int, CameraModel],
    method: Method,
    edge_correction: bool | None = None,
) -> tuple[list[PoseEstimated], Pipeline]:
    capture = read_capture(cap)
    cfg = dataclasses.replace(
        PipelineConfig.for_mode(
            sync,  # type: ignore[arg-type]
            generate_beacons=False,
            cameras=cameras,
            method=method,
        ),
        edge_correction=edge_correction,
    )
    p = Pipeline(cfg)
    events = CaptureFeeder(p, int(capture.meta.get("api_mode", 2))).replay(capture.records)
    out = [e for e in events if isinstance(e, PoseEstimated)]
    return out, p


class Truth:
    def __init__(self, path: Path) -> None:
        self.t: dict[int, list[float]] = {}
        self.p: dict[int, list[list[float]]] = {}
        self.kf: dict[tuple[int, int], float] = {}
        for line in path.read_text().splitlines():
            r = json.loads(line)
            if r["type"] == "robot":
                self.t.setdefault(r["robot"], []).append(r["t"])
                self.p.setdefault(r["robot"], []).append(r["position"])
            elif r["type"] == "keyframe":
                self.kf[(r["node"], r["index"])] = r["t_true"]

    def at(self, robot: int, t: float) -> np.ndarray:
        ts, ps = self.t[robot], self.p[robot]
        i = min(max(bisect.bisect_right(ts, t), 1), len(ts) - 1)
        t0, t1 = ts[i - 1], ts[i]
        a = 0.0 if t1 == t0 else min(max((t - t0) / (t1 - t0), 0.0), 1.0)
        return (1 - a) * np.array(ps[i - 1]) + a * np.array(ps[i])

    def at_sampling(self, robot: int, index: int, views: tuple[int, ...], t: float) -> np.ndarray:
        ts = [self.kf[(n, index)] for n in views if (n, index) in self.kf]
        return np.mean([self.at(robot, x) for x in ts], axis=0) if ts else self.at(robot, t)


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def evaluate(poses: list[PoseEstimated], truth: Truth) -> dict[str, float]:
    final: dict[tuple[int, int], PoseEstimated] = {}
    for p in poses:  # the last revision of each group counts
        final[(p.robot, p.index)] = p
    err, err_s, err_tr = [], [], []
    for p in final.values():
        if p.robot not in truth.t:
            continue
        pos = np.array(p.position)
        err.append(1000.0 * float(np.linalg.norm(pos - truth.at(p.robot, p.t))))
        ts = truth.at_sampling(p.robot, p.index, p.views, p.t)
        err_s.append(1000.0 * float(np.linalg.norm(pos - ts)))
        err_tr.append(1000.0 * float(np.linalg.norm(np.array(p.tracked) - truth.at(p.robot, p.t))))
    return {
        "poses": len(err),
        "mean": statistics.fmean(err) if err else float("nan"),
        "median": pct(err, 50),
        "p90": pct(err, 90),
        "mean_sampling": statistics.fmean(err_s) if err_s else float("nan"),
        "tracked_mean": statistics.fmean(err_tr) if err_tr else float("nan"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=120.0, help="emulated seconds per run")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="one case, 30 s: a smoke test")
    args = ap.parse_args()
    duration = 30.0 if args.quick else args.duration
    t0 = time.perf_counter()
    rows: list[tuple[Case, str, str, dict[str, float]]] = []
    with tempfile.TemporaryDirectory() as d:
        for case in cases(args.quick):
            for sync in ("coarse", "fine"):
                cap, truth_path, cams = emulate(Path(d), case, sync, duration, args.seed)
                truth = Truth(truth_path)
                cameras = load_cameras(cams)
                for name, (method, edges) in VARIANTS.items():
                    poses, _ = replay(cap, sync, cameras, method, edges)
                    rows.append((case, sync, name, evaluate(poses, truth)))
    print(f"{duration:.0f} s emulated per run, seed {args.seed}; 3D error in mm vs truth at t")
    print(
        "case                      cat       sync    method     poses   mean  median    p90"
        "   mean@sampling  tracked  paper RLS mean"
    )
    for case, sync, method, r in rows:
        easy = case.category == "easy"
        paper = PAPER_RLS_MM.get((case.scenario, case.trajectory)) if easy else None
        ptxt = f"{paper:.2f}" if paper is not None and method == "rls" else ""
        print(
            f"{case.name:25s} {case.category:9s} {sync:7s} {method:10s} {r['poses']:5.0f} "
            f"{r['mean']:7.1f} {r['median']:7.1f} {r['p90']:7.1f}  {r['mean_sampling']:10.1f}"
            f"   {r['tracked_mean']:7.1f}  {ptxt}"
        )
    print("must hold 3 (per case): robust+fine mean <= 1/3 rls+coarse mean; rls beats ta")
    by = {(c.name, s, m): r for c, s, m, r in rows}
    ok_all = True
    for case in dict.fromkeys(c for c, _, _, _ in rows):
        rf = by[(case.name, "fine", "robust")]["mean"]
        rc = by[(case.name, "coarse", "rls")]["mean"]
        rls_ta = all(
            by[(case.name, s, "rls")]["mean"] < by[(case.name, s, "ta")]["mean"]
            for s in ("coarse", "fine")
        )
        ok = rf <= rc / 3.0 and rls_ta
        ok_all &= ok
        print(
            f"  {case.name:25s} robust+fine / rls+coarse = {rf / rc:.3f}; "
            f"rls < ta (both syncs): {rls_ta}  {'ok' if ok else 'NOT MET'}"
        )
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0 if ok_all or args.quick else 1


if __name__ == "__main__":
    raise SystemExit(main())
