"""3D fusion against the emulator's truth (docs/cameras.md): the paper's chain against ours, and
every method under coarse and fine sync.

For each case (room, trajectory, robots) and each sync mode, this runs
`wmsn-gateway emulate --fast` (nodes in that sync mode, with --truth and --calibration-obs),
calibrates the cameras from the OBS.json with `calibrate cameras` (refined; and, for the coarse
run, also `--method paper`), then replays the capture in-process through the Pipeline in the
same sync mode once per fusion method, and compares every pose with the truth.

Two tables:

- The paper's chain against ours, on the same emulated room, trajectory and seed. "paper":
  cameras from `--method paper` (M of eq. 5-11 by least squares on the normalized coordinates,
  used as it is), the paper's fusion ls / rls / ta / taa (eq. 12-18 and Bouguet's
  triangulation) on the raw block centres (no border correction, no motion compensation),
  nodes and gateway in coarse sync (the paper's beacons). "ours": refined calibration, robust
  fusion (border correction, motion compensation, reprojection fit), fine sync. Must hold 3 is
  read on this table: ours <= 1/3 of paper rls, and paper rls below paper ta.
- Every method on our (refined) cameras under coarse and fine sync, to separate what the
  calibration, the sync and the fusion each contribute.

Between the two, two diagnostics without the emulated radio: the paper's cameras on noise-free
pixels of points at growing distance from the boards (what M's 11 unknowns cost away from
them), and eq. 14's per-view weights (Zc / t_z)^2 on the true cameras, which make ls, and so
rls, barely better than two-view ta.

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

    python bench/bench_fusion.py [--duration 120] [--seed 1] [--quick] [--paper-origin room|board]
    python bench/bench_fusion.py --hard [--duration 120] [--seed 1]

--hard runs the hard rooms instead (docs/emulator.md, "Hard rooms"): paper-room1-hard and
paper-room2-hard with their one robot on the paper's cross, and paper-room1-hard with two
robots on crosses and (a control) on squares, of two colours and of one colour. Per case: the paper chain (paper cameras,
coarse sync; ls, rls, ta, taa) and ours (refined cameras, robust, fine sync), each with mean /
p90 / max error, the share of instants with a pose (final poses over robots x key-frame
instants of the run), the largest error among poses of three or more views, and the run's
coarse-sync figures from gateway.emulator.stats (t^u, true spread, Table 2's detection share
per camera at 25 and 12.5 block px). The share of poses given to the right robot: the robot the
pose's label stands for is the one nearest it at t (truth), within 150 mm. With distinct colours
a label stands for the robot of its signature; with one colour the gateway cannot know which
physical robot a track is, so each label is mapped to one robot for the whole run, one-to-one,
the mapping that makes the most poses right (`label_map`): a track that swaps robots is wrong
after the swap, and its errors are measured against the robot it was mapped to.
With one colour it also prints the same share with the labels mapped anew in each span between
two meetings of the robots (closer than MEETING_M), and how many label switches fell at a
meeting and elsewhere: robots of one colour that meet at one point are not told apart by
anything the cameras see, and this separates the identities lost there from the others.

--paper-origin board gives the paper's chain the board points from the first board's first
corner instead of the room's floor corner: m34 = 1 of eq. 5-11 then fixes another scale for
each camera, which changes both its calibration and eq. 14's weights (BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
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
from gateway.core.events import PoseEstimated
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.emulator.truth import read_truth
from gateway.geometry.camera import CameraModel
from gateway.geometry.triangulation import (
    METHODS,
    Method,
    ls_system,
    solve_ls,
    triangulate_points,
)
from gateway.io.capture import read_capture
from gateway.io.replay import CaptureFeeder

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
    sets: tuple[str, ...] = ()  # more --set name=value for the emulator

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
        one = " 1 colour" if "same_signature=true" in self.sets else ""
        return f"{self.scenario.removeprefix('paper-')} {self.trajectory} x{self.robots}{fast}{one}"


# Our cameras: ls is left out (eq. 15-18 started from the LS optimum give LS; the paper
# chain shows both).
VARIANTS: dict[str, tuple[Method, bool | None]] = {m: (m, None) for m in METHODS if m != "ls"}
VARIANTS.update({"rls+edges": ("rls", True), "ta+edges": ("ta", True)})
# The paper's chain: its four methods on raw block centres (no border correction; no motion
# compensation, the default for them).
PAPER_METHODS: tuple[Method, ...] = ("ls", "rls", "ta", "taa")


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
    """(capture, truth, OBS.json) of one emulated run."""
    stem = (
        d / f"{case.scenario}-{case.trajectory}-{case.robots}-{case.speed}-{len(case.sets)}-{sync}"
    )
    cap, truth, obs = (Path(f"{stem}.{e}") for e in ("wcap", "truth", "obs"))
    cmd = ["emulate", "--scenario", case.scenario, "--fast", "--duration", str(duration)]
    cmd += ["--sync", sync, "--seed", str(seed), "--capture", str(cap), "--truth", str(truth)]
    cmd += ["--calibration-obs", str(obs), "--set", f"trajectory={case.trajectory}"]
    cmd += ["--set", f"robots={case.robots}"]
    if case.speed is not None:
        cmd += ["--set", f"speed={case.speed}"]
    for kv in case.sets:
        cmd += ["--set", kv]
    run(cmd)
    return cap, truth, obs


def board_origin_obs(obs: Path) -> tuple[Path, np.ndarray]:
    """OBS.json with the world origin moved to the first board's first corner (Bouguet's
    toolbox puts the world frame on a calibration grid), and that corner in room coordinates."""
    d = json.loads(obs.read_text())
    o = np.array(d["boards"][0]["points"][0], dtype=np.float64)
    for b in d["boards"]:
        b["points"] = (np.array(b["points"], dtype=np.float64) - o).tolist()
    out = obs.with_suffix(".board.obs")
    out.write_text(json.dumps(d))
    return out, o


def calibrate(obs: Path, method: str) -> Path:
    cams = obs.with_suffix(f".{method}.cams")
    run(["calibrate", "cameras", str(obs), "--out", str(cams), "--method", method])
    return cams


def centre_errors_mm(
    cameras: dict[int, CameraModel], truth_path: Path, origin: np.ndarray | None = None
) -> list[float]:
    """Distance of each calibrated camera centre from the node's true position; origin: where
    the cameras' world origin lies in room coordinates."""
    o = np.zeros(3) if origin is None else origin
    out = []
    for line in truth_path.read_text().splitlines():
        r = json.loads(line)
        if r["type"] == "node" and r["node"] in cameras:
            c = cameras[r["node"]].center + o
            out.append(1000.0 * float(np.linalg.norm(c - np.array(r["position"]))))
    return out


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
    """The emulator's truth file (gateway.emulator.truth), robot positions clamped to its span."""

    def __init__(self, path: Path) -> None:
        self.truth = read_truth(path)
        self.kf = self.truth.keyframes

    def at(self, robot: int, t: float) -> np.ndarray:
        ts = self.truth.times[robot]
        p = self.truth.robot_at(robot, min(max(t, ts[0]), ts[-1]))
        assert p is not None
        return np.array(p)

    def at_sampling(self, robot: int, index: int, views: tuple[int, ...], t: float) -> np.ndarray:
        ts = [self.kf[(n, index)] for n in views if (n, index) in self.kf]
        return np.mean([self.at(robot, x) for x in ts], axis=0) if ts else self.at(robot, t)


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def evaluate(
    poses: list[PoseEstimated], truth: Truth, origin: np.ndarray | None = None
) -> dict[str, float]:
    """Errors in mm; origin: where the poses' world origin lies in room coordinates."""
    o = np.zeros(3) if origin is None else origin
    final: dict[tuple[int, int], PoseEstimated] = {}
    for p in poses:  # the last revision of each group counts
        final[(p.robot, p.index)] = p
    err, err_s, err_tr = [], [], []
    for p in final.values():
        if p.robot not in truth.truth.times:
            continue
        pos = np.array(p.position) + o
        err.append(1000.0 * float(np.linalg.norm(pos - truth.at(p.robot, p.t))))
        ts = truth.at_sampling(p.robot, p.index, p.views, p.t)
        err_s.append(1000.0 * float(np.linalg.norm(pos - ts)))
        tracked = np.array(p.tracked) + o
        err_tr.append(1000.0 * float(np.linalg.norm(tracked - truth.at(p.robot, p.t))))
    return {
        "poses": len(err),
        "mean": statistics.fmean(err) if err else float("nan"),
        "median": pct(err, 50),
        "p90": pct(err, 90),
        "mean_sampling": statistics.fmean(err_s) if err_s else float("nan"),
        "tracked_mean": statistics.fmean(err_tr) if err_tr else float("nan"),
    }


def true_cameras(scenario: str, seed: int) -> tuple[list[CameraModel], tuple[float, float]]:
    """The emulator's cameras of the scenario's first room (as gateway models), its centre."""
    from gateway.emulator.scenarios import build
    from gateway.emulator.scenarios import scenario as make_scenario

    world = build(make_scenario(scenario), seed)
    cams = []
    for cfg in world.nodes:
        c = cfg.camera
        assert c is not None
        R = np.array(c.rotation)
        cams.append(CameraModel((c.fx, c.fy), (c.cx, c.cy), c.alpha, c.kc, R, -R @ c.position))
    return cams, world.rooms[0].centre


def paper_cameras_by_radius(scenario: str, seed: int, paper_cams: dict[int, CameraModel]) -> None:
    """How the paper's cameras (M of eq. 5-11) degrade away from the boards: ls on noise-free
    pixels of the true cameras, 64 points on circles of radius r at 0.75 m around the centre."""
    true, (cx, cy) = true_cameras(scenario, seed)
    out = []
    for r in (0.0, 0.25, 0.5, 0.75, 1.0):
        a = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
        X = np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a), np.full(len(a), 0.75)])
        pix = np.stack([c.project(X) for c in true])
        res = triangulate_points(pix, [paper_cams[i + 1] for i in range(len(true))], "ls")
        out.append(
            f"r {r:.2f} m: {1000.0 * np.mean(np.linalg.norm(res.positions - X, axis=1)):.1f}"
        )
    print(f"  {scenario}: " + ", ".join(out) + " mm")


def ls_weighting(scenario: str, seed: int, noise_px: float = 0.8) -> None:
    """Why eq. 14 (and so rls) is barely better than two-view ta: each view's rows of eq. 12-13
    are its normalized-coordinate error times Zc / t_z (t_z: the depth of the world origin, the
    m34 before scaling to 1), so eq. 14 weights the views by (Zc / t_z)^2, set by where the
    origin lies rather than by the noise. The emulator's true cameras, 2000 points on the circle
    trajectory, Gaussian pixel noise of `noise_px`: ls, ta, taa, robust, and eq. 14 with each
    view's rows divided by its Zc / t_z at the ls estimate."""
    cams, (cx, cy) = true_cameras(scenario, seed)
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.0, 2.0 * np.pi, 2000)
    X = np.column_stack([cx + np.cos(a), cy + np.sin(a), np.full(len(a), 0.75)])
    pix = np.stack([c.project(X) for c in cams]) + rng.normal(0.0, noise_px, (len(cams), len(X), 2))
    tz = [float(c.t[2]) for c in cams]
    w = [float(np.mean(c.depth(X))) / z for c, z in zip(cams, tz, strict=True)]
    errs = {}
    for m in ("ls", "ta", "taa", "robust"):
        res = triangulate_points(pix, cams, m)
        errs[m] = 1000.0 * float(np.mean(np.linalg.norm(res.positions - X, axis=1)))
    A, B = ls_system(
        [c.M for c in cams], np.stack([c.undistort(pix[v]) for v, c in enumerate(cams)])
    )
    X0 = solve_ls(A, B)
    inv = np.repeat(
        np.stack([z / c.depth(X0) for c, z in zip(cams, tz, strict=True)], axis=1), 2, 1
    )
    X1 = solve_ls(A * inv[..., None], B * inv)
    errs["ls reweighted"] = 1000.0 * float(np.mean(np.linalg.norm(X1 - X, axis=1)))
    print(
        f"  {scenario}: t_z {', '.join(f'{z:.2f}' for z in tz)} m; Zc/t_z "
        f"{', '.join(f'{x:.2f}' for x in w)}; mean error (mm, {noise_px} px noise, 4 views, "
        f"true cameras): " + ", ".join(f"{k} {v:.1f}" for k, v in errs.items())
    )


def pooled_mean(rs: list[dict[str, float]]) -> float:
    """Mean error over every pose of several runs (each run's mean weighted by its poses)."""
    n = sum(r["poses"] for r in rs)
    return sum(r["mean"] * r["poses"] for r in rs) / n if n else float("nan")


HARD_CASES = [
    Case("paper-room1-hard", "cross", 1),
    Case("paper-room2-hard", "cross", 1),
    Case("paper-room1-hard", "cross", 2),
    Case("paper-room1-hard", "cross", 2, sets=("same_signature=true",)),
    # a control for identities: squares half a lap apart never bring the robots together,
    # where the crosses bring them past each other at the centre on every return, the second
    # about 1.6 s after the first (right of way, docs/emulator.md; BENCHMARKS.md)
    Case("paper-room1-hard", "square", 2),
    Case("paper-room1-hard", "square", 2, sets=("same_signature=true",)),
]


def final_poses(poses: list[PoseEstimated]) -> list[PoseEstimated]:
    final: dict[tuple[int, int], PoseEstimated] = {}
    for p in poses:
        final[(p.robot, p.index)] = p
    return list(final.values())


def label_map(
    final: list[PoseEstimated], truth: Truth, origin: np.ndarray, same_colour: bool
) -> dict[int, int]:
    """Which truth robot each pose label stands for. Distinct colours: the label's signature
    (its low 16 bits, docs/cameras.md) is the robot's, and the emulator gives robot r
    signature r. One colour:
    the gateway cannot know which physical robot a track is, so each label is mapped, once
    for the whole run and one-to-one, to the robot that makes the most of its poses within
    150 mm (the usual identity measure of multi-target tracking: a track that switches
    robots is wrong for the part after the switch); labels left over map to no robot."""
    labels = sorted({p.robot for p in final})
    robots = sorted(truth.truth.times)
    if not same_colour:
        return {lab: lab & 0xFFFF for lab in labels if lab & 0xFFFF in truth.truth.times}
    near: dict[tuple[int, int], int] = {}
    for p in final:
        pos = np.array(p.position) + origin
        for r in robots:
            ok = 1000.0 * float(np.linalg.norm(pos - truth.at(r, p.t))) <= 150.0
            near[(p.robot, r)] = near.get((p.robot, r), 0) + ok
    best: tuple[int, dict[int, int]] = (-1, {})
    for perm in itertools.permutations(robots + [0] * len(labels), len(labels)):
        m = {lab: r for lab, r in zip(labels, perm, strict=True) if r}
        score = sum(near[(lab, r)] for lab, r in m.items())
        if score > best[0]:
            best = (score, m)
    return best[1]


MEETING_M = 0.3  # two 0.13 m helmets this close nearly touch (the emulator keeps them >= 0.28 m)


def meetings(truth: Truth) -> list[tuple[float, float]]:
    """(start, end) s of the spans in which two of the truth's robots are within MEETING_M of
    each other (on the truth file's 10 ms steps)."""
    robots = sorted(truth.truth.times)
    if len(robots) < 2:
        return []
    ts = truth.truth.times[robots[0]]
    out: list[tuple[float, float]] = []
    for t in ts:
        pos = [truth.at(r, t) for r in robots]
        close = any(
            float(np.linalg.norm(a - b)) < MEETING_M for a, b in itertools.combinations(pos, 2)
        )
        if close and out and t - out[-1][1] < 0.05:
            out[-1] = (out[-1][0], t)
        elif close:
            out.append((t, t))
    return out


def identity_between_meetings(
    final: list[PoseEstimated], truth: Truth, origin: np.ndarray
) -> tuple[float, int, int]:
    """One colour: (share of poses right with each label mapped anew, one-to-one, in every
    span between two meetings of the robots (`meetings`; poses during a meeting go with the
    span after it), switches of a label's robot across a meeting, switches elsewhere). A
    switch: two consecutive poses of one label whose nearest robots (within 150 mm) differ.
    Two robots of one colour that meet at one point are not told apart by anything the
    cameras see; this separates the identities lost there from those lost elsewhere."""
    spans = meetings(truth)
    ends = [e for _, e in spans]

    def span_of(t: float) -> int:
        return sum(e < t for e in ends)

    by_span: dict[int, list[PoseEstimated]] = {}
    for p in final:
        by_span.setdefault(span_of(p.t), []).append(p)
    right = total = 0
    for poses in by_span.values():
        res = hard_errors(poses, truth, 1, 1.0, origin, True)
        right += round(res["right"] * res["poses"]) if res["poses"] else 0
        total += int(res["poses"])
    at_meeting = elsewhere = 0
    last: dict[int, tuple[float, int]] = {}
    for p in sorted(final, key=lambda p: p.t):
        pos = np.array(p.position) + origin
        d = {k: float(np.linalg.norm(pos - truth.at(k, p.t))) for k in truth.truth.times}
        r = min(d, key=lambda k: d[k])
        if d[r] > 0.15:
            continue
        prev = last.get(p.robot)
        if prev is not None and prev[1] != r:
            met = any(s <= p.t and e >= prev[0] for s, e in spans)
            at_meeting += met
            elsewhere += not met
        last[p.robot] = (p.t, r)
    return (right / total if total else float("nan"), at_meeting, elsewhere)


def hard_errors(
    poses: list[PoseEstimated],
    truth: Truth,
    robots: int,
    duration: float,
    origin: np.ndarray,
    same_colour: bool = False,
) -> dict[str, float]:
    """Errors (mm) against the robot the label stands for (`label_map`; a label that stands
    for none: against the nearest robot); share of instants with a pose; the largest error of
    poses from 3+ views; the share given to the right robot (the label's robot is the one
    nearest the pose at t, within 150 mm)."""
    final = final_poses(poses)
    to_robot = label_map(final, truth, origin, same_colour)
    err, err3, near, right = [], [], [], 0
    for p in final:
        pos = np.array(p.position) + origin
        d = {r: 1000.0 * float(np.linalg.norm(pos - truth.at(r, p.t))) for r in truth.truth.times}
        mine = to_robot.get(p.robot)
        if mine is None and not same_colour:
            continue
        e = d[mine] if mine is not None else min(d.values())
        err.append(e)
        near.append(min(d.values()))
        if len(p.views) >= 3:
            err3.append(e)
        right += mine is not None and min(d, key=lambda r: d[r]) == mine and e <= 150.0
    instants = robots * duration / 0.5
    return {
        "poses": len(err),
        "mean": statistics.fmean(err) if err else float("nan"),
        "p90": pct(err, 90),
        "max": max(err, default=float("nan")),
        "max3": max(err3, default=float("nan")),
        "share_instants": len({(p.robot, p.index) for p in final}) / instants,
        "right": right / len(err) if err else float("nan"),
        "mean_nearest": statistics.fmean(near) if near else float("nan"),
    }


def identity_line(poses: list[PoseEstimated], truth: Truth, origin: np.ndarray) -> str:
    share, met, elsewhere = identity_between_meetings(final_poses(poses), truth, origin)
    n = len(meetings(truth))
    return (
        f"right with labels mapped anew between the robots' {n} meetings (< {MEETING_M} m) "
        f"{share:.1%}; label switches at a meeting {met}, elsewhere {elsewhere}"
    )


def hard_main(duration: float, seed: int, extra: tuple[str, ...] = (), only: str = "") -> int:
    from gateway.emulator.scenarios import parse_override
    from gateway.emulator.scenarios import scenario as make_scenario
    from gateway.emulator.stats import group_stats

    t0 = time.perf_counter()
    out: list[tuple[Case, dict[str, dict[str, float]], dict[str, object]]] = []
    notes: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as d:
        for case in HARD_CASES:
            if only not in case.name:
                continue
            case = dataclasses.replace(case, sets=case.sets + extra)
            one_colour = "same_signature=true" in case.sets
            res: dict[str, dict[str, float]] = {}
            cap, truth_path, obs = emulate(Path(d), case, "coarse", duration, seed)
            truth = Truth(truth_path)
            paper_cams = load_cameras(calibrate(obs, "paper"))
            for method in PAPER_METHODS:
                poses, _ = replay(cap, "coarse", paper_cams, method, False)
                res[f"paper {method}"] = hard_errors(
                    poses, truth, case.robots, duration, np.zeros(3), one_colour
                )
            cap, truth_path, obs = emulate(Path(d), case, "fine", duration, seed)
            truth = Truth(truth_path)
            cams = load_cameras(calibrate(obs, "refined"))
            poses, _ = replay(cap, "fine", cams, "robust", None)
            res["ours"] = hard_errors(poses, truth, case.robots, duration, np.zeros(3), one_colour)
            if one_colour:
                notes[case.name] = identity_line(poses, truth, np.zeros(3))
            over = dict(parse_override(kv) for kv in case.sets)
            params = make_scenario(
                case.scenario, trajectory=case.trajectory, robots=case.robots, **over
            )
            stats = group_stats(params, seed, duration)
            out.append((case, res, stats))
    print(
        f"hard rooms, {duration:.0f} s emulated per run, seed {seed}; 3D error in mm vs truth at t"
    )
    print(
        "case                          chain       poses  instants   mean    p90     max  max(3+v)  right"
    )
    for case, res, _ in out:
        for name, r in res.items():
            print(
                f"{case.name:29s} {name:10s} {r['poses']:6.0f}  {r['share_instants']:7.1%} "
                f"{r['mean']:7.1f} {r['p90']:6.1f} {r['max']:7.0f} {r['max3']:8.0f}  {r['right']:6.1%}"
            )
        ratio = res["ours"]["mean"] / res["paper rls"]["mean"]
        print(
            f"{'':29s} ours / paper rls {ratio:.3f}; ours p90 / mean "
            f"{res['ours']['p90'] / res['ours']['mean']:.2f}; ours' mean against the nearest "
            f"robot, whichever it is: {res['ours']['mean_nearest']:.1f}"
        )
        if case.name in notes:
            print(f"{'':29s} ours: {notes[case.name]}")
    print()
    print("coarse-sync figures of each case (gateway.emulator.stats, same seed and duration)")
    for case, _, st in out:
        print(
            f"{case.name:29s} groups {st['groups']}  t^u mean {st['t_u_mean_ms']:.2f} ms, "
            f"> 20 ms {st['t_u_over_20ms']:.1%}, max {st['t_u_max_ms']} ms; true spread mean "
            f"{st['true_spread_mean_ms']:.1f} ms, > 20 ms {st['true_spread_over_20ms']:.1%}, "
            f"max {st['true_spread_max_ms']:.0f} ms"
        )
        print(
            f"{'':29s} Table 2 share per camera: >= 25 block px {st['table2_25px']}; "
            f">= 12.5 block px {st['table2_12.5px']}; samples {st['samples']}"
        )
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=120.0, help="emulated seconds per run")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="one case, 30 s: a smoke test")
    ap.add_argument(
        "--paper-origin",
        choices=("room", "board"),
        default="room",
        help="world origin of the paper's chain: the room's floor corner (the emulator's frame) "
        "or the first board's first corner (m34 = 1 of eq. 5-11 then fixes another scale)",
    )
    ap.add_argument("--hard", action="store_true", help="the hard rooms instead (see above)")
    ap.add_argument(
        "--set", action="append", default=[], help="--hard: one more name=value for every case"
    )
    ap.add_argument("--only", default="", help="--hard: only the cases whose name contains this")
    args = ap.parse_args()
    if args.hard:
        duration = 30.0 if args.quick else args.duration
        return hard_main(duration, args.seed, tuple(args.set), args.only)
    duration = 30.0 if args.quick else args.duration
    t0 = time.perf_counter()
    rows: list[tuple[Case, str, str, dict[str, float]]] = []
    paper: dict[tuple[str, str], dict[str, float]] = {}
    paper_cams_of: dict[str, dict[int, CameraModel]] = {}
    centres: dict[tuple[str, str], list[float]] = {}
    with tempfile.TemporaryDirectory() as d:
        for case in cases(args.quick):
            for sync in ("coarse", "fine"):
                cap, truth_path, obs = emulate(Path(d), case, sync, duration, args.seed)
                truth = Truth(truth_path)
                cameras = load_cameras(calibrate(obs, "refined"))
                centres.setdefault((case.name, "refined"), []).extend(
                    centre_errors_mm(cameras, truth_path)
                )
                for name, (method, edges) in VARIANTS.items():
                    poses, _ = replay(cap, sync, cameras, method, edges)
                    rows.append((case, sync, name, evaluate(poses, truth)))
                if sync != "coarse":
                    continue
                origin = np.zeros(3)
                paper_obs = obs
                if args.paper_origin == "board":
                    paper_obs, origin = board_origin_obs(obs)
                paper_cams = load_cameras(calibrate(paper_obs, "paper"))
                if args.paper_origin == "room":  # the radius diagnostic is in room coordinates
                    paper_cams_of.setdefault(case.scenario, paper_cams)
                centres[(case.name, "paper")] = centre_errors_mm(paper_cams, truth_path, origin)
                for method in PAPER_METHODS:
                    poses, _ = replay(cap, sync, paper_cams, method, False)
                    paper[(case.name, method)] = evaluate(poses, truth, origin)
    by = {(c.name, s, m): r for c, s, m, r in rows}
    all_cases = list(dict.fromkeys(c for c, _, _, _ in rows))
    print(
        f"{duration:.0f} s emulated per run, seed {args.seed}; 3D error in mm vs truth at t; "
        f"paper chain world origin: {args.paper_origin} corner"
    )
    print()
    print(
        "The paper's chain (paper cameras, raw centres, coarse sync) vs ours (refined, robust, fine)"
    )
    print(
        "case                      cat       poses  paper ls  paper rls  paper ta  paper taa"
        "   ours   ours/rls  rls<ta  cam centre err mm paper / refined  paper RLS reported"
    )
    ok_all = True
    n_ratio = n_rls_ta = 0
    for case in all_cases:
        pr = {m: paper[(case.name, m)] for m in PAPER_METHODS}
        ours = by[(case.name, "fine", "robust")]
        ratio = ours["mean"] / pr["rls"]["mean"]
        rls_ta = pr["rls"]["mean"] < pr["ta"]["mean"]
        ok_all &= ratio <= 1.0 / 3.0 and rls_ta
        n_ratio += ratio <= 1.0 / 3.0
        n_rls_ta += rls_ta
        case_rls = PAPER_RLS_MM.get((case.scenario, case.trajectory))
        rtxt = f"{case_rls:.2f}" if case_rls is not None and case.category == "easy" else ""
        cp = statistics.fmean(centres[(case.name, "paper")])
        cr = statistics.fmean(centres[(case.name, "refined")])
        print(
            f"{case.name:25s} {case.category:9s} {pr['rls']['poses']:5.0f} "
            + " ".join(f"{pr[m]['mean']:9.1f}" for m in PAPER_METHODS)
            + f"  {ours['mean']:6.1f}   {ratio:6.3f}   {rls_ta!s:5s}"
            + f"   {cp:10.0f} / {cr:4.1f}   {rtxt}"
        )
    main_cases = [c for c in all_cases if c.category != "extra"]
    p_rls = pooled_mean([paper[(c.name, "rls")] for c in main_cases])
    p_ta = pooled_mean([paper[(c.name, "ta")] for c in main_cases])
    o_all = pooled_mean([by[(c.name, "fine", "robust")] for c in main_cases])
    print(
        f"overall (every pose of the paper's cases): paper rls {p_rls:.1f}, paper ta {p_ta:.1f}, "
        f"ours {o_all:.1f} mm; ours / paper rls = {o_all / p_rls:.3f}"
    )
    easy = [c for c in main_cases if c.category == "easy"]
    reported = [PAPER_RLS_MM[(c.scenario, c.trajectory)] for c in easy]
    if len(reported) == len(PAPER_RLS_MM):
        e_rls = pooled_mean([paper[(c.name, "rls")] for c in easy])
        e_ours = pooled_mean([by[(c.name, "fine", "robust")] for c in easy])
        print(
            f"easy cases: paper chain rls {e_rls:.1f} mm (the paper reports "
            f"{statistics.fmean(reported):.1f}, the mean of its four), ours {e_ours:.1f} mm"
        )
    print()
    if paper_cams_of:
        print("The paper's cameras away from the boards: paper ls on noise-free pixels, 4 views")
        for sc, pcams in paper_cams_of.items():
            paper_cameras_by_radius(sc, args.seed, pcams)
    print()
    print("Why rls is barely better than ta: the per-view weights of eq. 12-14")
    for sc in dict.fromkeys(c.scenario for c in all_cases):
        ls_weighting(sc, args.seed)
    print()
    print("Every method on our (refined) cameras, coarse and fine sync")
    print(
        "case                      cat       sync    method     poses   mean  median    p90"
        "   mean@sampling  tracked  paper RLS mean"
    )
    for case, sync, row_method, r in rows:
        is_easy = case.category == "easy"
        paper_rls = PAPER_RLS_MM.get((case.scenario, case.trajectory)) if is_easy else None
        ptxt = f"{paper_rls:.2f}" if paper_rls is not None and row_method == "rls" else ""
        print(
            f"{case.name:25s} {case.category:9s} {sync:7s} {row_method:10s} {r['poses']:5.0f} "
            f"{r['mean']:7.1f} {r['median']:7.1f} {r['p90']:7.1f}  {r['mean_sampling']:10.1f}"
            f"   {r['tracked_mean']:7.1f}  {ptxt}"
        )
    print()
    print("must hold 3 on the paper's chain vs ours (every case): ours <= 1/3 paper rls; rls < ta")
    n = len(all_cases)
    print(
        f"  ours <= 1/3 paper rls in {n_ratio} of {n} cases; paper rls < paper ta in {n_rls_ta} of {n}"
    )
    print(f"  {'met' if ok_all else 'NOT MET'}")
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0 if ok_all or args.quick else 1


if __name__ == "__main__":
    raise SystemExit(main())
