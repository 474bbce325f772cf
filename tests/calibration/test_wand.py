"""Wand calibration from emulated sessions: centres against the emulator's cameras, the
two-view geometry against OpenCV, and the command's errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gateway.calibration.camera_files import load_cameras
from gateway.calibration.wand import (
    WandSample,
    cut_sphere_pixel,
    relative_pose,
    still_segments,
    umeyama,
)
from gateway.cli import main
from gateway.emulator.scenarios import build, scenario
from gateway.geometry.camera import CameraModel

cv2 = pytest.importorskip("cv2")


def _session(d: Path, seed: int, room: str = "paper-room1") -> tuple[Path, Path, Path]:
    cap, pts, obs = d / f"w{seed}.wcap", d / f"p{seed}.json", d / f"o{seed}.json"
    argv = ["emulate", "--scenario", room, "--seed", str(seed), "--session", "wand"]
    argv += ["--fast", "--capture", str(cap), "--points", str(pts), "--calibration-obs", str(obs)]
    assert main(argv) == 0
    return cap, pts, obs


def _replay_error_mm(capture: Path, truth: Path, cameras: dict[int, object]) -> float:
    """Mean distance (mm) of a replay's poses (robust fusion, coarse sync) from the truth."""
    from gateway.core.events import PoseEstimated
    from gateway.core.pipeline import Pipeline, PipelineConfig
    from gateway.emulator.truth import read_truth
    from gateway.io.capture import read_capture
    from gateway.io.replay import CaptureFeeder

    cfg = PipelineConfig.for_mode("coarse", generate_beacons=False, cameras=cameras)  # type: ignore[arg-type]
    rec = read_capture(capture)
    events = CaptureFeeder(Pipeline(cfg), 2).replay(rec.records)
    final = {(e.robot, e.index): e for e in events if isinstance(e, PoseEstimated)}
    tr = read_truth(truth)
    errs = []
    for e in final.values():
        p = tr.robot_at(e.robot, e.t)
        if p is not None:
            errs.append(1000 * float(np.linalg.norm(np.array(e.position) - np.array(p))))
    assert len(errs) > 50
    return float(np.mean(errs))


@pytest.mark.parametrize("room", ["paper-room1", "paper-room2"])
@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_wand_centres_within_20_mm(tmp_path: Path, seed: int, room: str) -> None:
    """Must hold: centres within 20 mm, and a replay's poses within 1.3 x the error of the
    board-calibrated cameras (the same 40 s capture, one robot on the circle)."""
    cap, pts, obs = _session(tmp_path, seed, room)
    intr = tmp_path / "boards.json"
    assert main(["calibrate", "cameras", str(obs), "--out", str(intr)]) == 0
    out = tmp_path / "wand.json"
    argv = ["calibrate", "wand", str(cap), "--points", str(pts), "--intrinsics", str(intr)]
    assert main([*argv, "--out", str(out)]) == 0
    cams = load_cameras(out)
    world = build(scenario(room), seed)
    assert sorted(cams) == [n.node_id for n in world.nodes]
    for n in world.nodes:
        assert n.camera is not None
        err = np.linalg.norm(cams[n.node_id].center - np.array(n.camera.position))
        assert err < 0.020, f"{room} seed {seed} camera {n.node_id}: {1000 * err:.1f} mm"
    doc = json.loads(pts.read_text())
    assert len(doc["points"]) == 4
    rcap, rtruth = tmp_path / "r.wcap", tmp_path / "r.truth"
    argv = ["emulate", "--scenario", room, "--seed", str(seed), "--fast"]
    assert main([*argv, "--duration", "40", "--capture", str(rcap), "--truth", str(rtruth)]) == 0
    wand_err = _replay_error_mm(rcap, rtruth, cams)  # type: ignore[arg-type]
    board_err = _replay_error_mm(rcap, rtruth, load_cameras(intr))  # type: ignore[arg-type]
    assert wand_err <= 1.3 * board_err, f"{room} seed {seed}: {wand_err:.1f} vs {board_err:.1f} mm"


def test_relative_pose_agrees_with_opencv() -> None:
    rng = np.random.default_rng(7)
    X = rng.uniform([-1, -1, 3], [1, 1, 5], (60, 3))
    R_true, _ = cv2.Rodrigues(np.array([0.1, -0.3, 0.05]))
    t_true = np.array([1.0, 0.1, 0.2])
    x1 = X[:, :2] / X[:, 2:]
    Y = X @ R_true.T + t_true
    x2 = Y[:, :2] / Y[:, 2:] + rng.normal(0, 1e-3, (60, 2))
    R, t, inl = relative_pose(x1, x2, 3e-3, rng)
    E, _ = cv2.findEssentialMat(x1, x2, np.eye(3), method=cv2.LMEDS)
    _, Rcv, tcv, _ = cv2.recoverPose(E, x1, x2, np.eye(3))

    def angle(A: np.ndarray, B: np.ndarray) -> float:
        return float(np.degrees(np.arccos(np.clip((np.trace(A @ B.T) - 1) / 2, -1, 1))))

    # OpenCV's five-point solver is the oracle: ours is as close to the truth as it is
    assert angle(R, R_true) <= max(0.5, 1.5 * angle(Rcv, R_true))
    assert angle(R, Rcv) < 1.0
    assert float(t @ tcv.reshape(3)) > 0.999
    assert float(t @ t_true) / np.linalg.norm(t_true) > 0.999
    assert inl.sum() >= 55


def test_cut_sphere_pixel_against_the_emulators_camera() -> None:
    """A helmet's box cut by one image border: the pixel of its centre from the three uncut
    edges, against the emulator's own projection code (independent of gateway.geometry)."""
    world = build(scenario("paper-room2"), 1)
    rng = np.random.default_rng(5)
    errs, naive = [], []
    for n in world.nodes:
        ec = n.camera
        assert ec is not None
        R = np.array(ec.rotation)
        cam = CameraModel((ec.fx, ec.fy), (ec.cx, ec.cy), ec.alpha, ec.kc, R, -R @ ec.position)
        for _ in range(300):
            p = (rng.uniform(0.2, 3.1), rng.uniform(0.2, 4.3), rng.uniform(0.6, 1.6))
            b = ec.sphere_box(p, 0.13)
            if b is None:
                continue
            cut = (b[0] < 0, b[1] < 0, b[2] > 319, b[3] > 199)
            box = (max(b[0], 0), max(b[1], 0), min(b[2], 319), min(b[3], 199))
            if sum(cut) != 1 or min(box[2] - box[0], box[3] - box[1]) < 3:
                continue
            truth = cam.project(np.array([p]))[0]
            errs.append(np.hypot(*(np.array(cut_sphere_pixel(cam, box, cut)) - truth)))
            w, h = box[2] - box[0], box[3] - box[1]  # re-centred as a circle, fusion's way
            u = box[2] - h / 2 if cut[0] else box[0] + h / 2 if cut[2] else (box[0] + box[2]) / 2
            v = box[3] - w / 2 if cut[1] else box[1] + w / 2 if cut[3] else (box[1] + box[3]) / 2
            naive.append(np.hypot(u - truth[0], v - truth[1]))
    assert len(errs) > 100
    rms = float(np.sqrt(np.mean(np.square(errs))))
    assert rms < 0.06 and max(errs) < 0.3, (rms, max(errs))
    assert rms < 0.25 * float(np.sqrt(np.mean(np.square(naive))))


def test_umeyama_recovers_similarity() -> None:
    rng = np.random.default_rng(3)
    src = rng.normal(size=(4, 3))
    src[:, 2] = 0.0  # coplanar marks, as floor points are
    R, _ = cv2.Rodrigues(np.array([0.3, 0.2, -1.0]))
    dst = 2.5 * src @ R.T + np.array([1.0, 2.0, 3.0])
    s, Rf, T = umeyama(src, dst)
    assert s == pytest.approx(2.5) and np.allclose(Rf, R) and np.allclose(T, [1, 2, 3])


def test_still_segments_found_in_order() -> None:
    samples = []
    t = 0.0
    for k in range(3):
        for _ in range(10):  # moving: 20 px per sample
            t += 0.5
            samples.append(WandSample(t, {1: (20.0 * t, 50.0), 2: (100.0, 10 * t)}))
        for j in range(8):  # held still, 0.5 px jitter
            t += 0.5
            samples.append(WandSample(t, {1: (float(k), 0.5 * (j % 2)), 2: (5.0, 5.0)}))
    runs = still_segments(samples)
    assert len(runs) == 3
    assert all(len(r) == 8 for r in runs)


def test_too_few_points_is_one_sentence(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pts = tmp_path / "p.json"
    pts.write_text(json.dumps({"points": [{"name": "P1", "position": [0, 0, 1]}]}))
    assert (
        main(
            [
                "calibrate",
                "wand",
                str(tmp_path / "none.wcap"),
                "--points",
                str(pts),
                "--out",
                str(tmp_path / "c.json"),
            ]
        )
        == 2
    )
    assert "at least 3 points" in capsys.readouterr().err


def test_wand_figure_draws_each_cameras_wand_points(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cap, pts, obs = _session(tmp_path, 2)
    intr = tmp_path / "boards.json"
    assert main(["calibrate", "cameras", str(obs), "--out", str(intr)]) == 0
    fig = tmp_path / "room.png"
    argv = ["calibrate", "wand", str(cap), "--points", str(pts), "--intrinsics", str(intr)]
    capsys.readouterr()
    assert main([*argv, "--out", str(tmp_path / "wand.json"), "--figure", str(fig)]) == 0
    printed = capsys.readouterr().out
    assert f"drew {fig}" in printed
    data = fig.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 20_000
