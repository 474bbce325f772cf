"""The whole chain: emulate --fast (capture, truth, OBS.json) -> calibrate cameras ->
replay --cameras --out, poses against the emulator's truth; and the pipeline's event order."""

from __future__ import annotations

import bisect
import json
from pathlib import Path

import numpy as np
import pytest

from gateway.calibration.camera_files import load_cameras
from gateway.cli import main
from gateway.core.events import GroupClosed, PoseEstimated
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.io.capture import read_capture
from gateway.io.replay import CaptureFeeder

DURATION_S = "30"


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("fusion")
    files = {k: d / n for k, n in [("cap", "run.wcap"), ("truth", "truth.jsonl"),
                                   ("obs", "obs.json"), ("cams", "cameras.json")]}  # fmt: skip
    args = ["emulate", "--scenario", "paper-room1", "--fast", "--duration", DURATION_S]
    args += ["--sync", "fine", "--seed", "4", "--capture", str(files["cap"])]
    args += ["--truth", str(files["truth"]), "--calibration-obs", str(files["obs"])]
    assert main(args) == 0
    assert main(["calibrate", "cameras", str(files["obs"]), "--out", str(files["cams"])]) == 0
    return files


def _truth(path: Path) -> tuple[list[float], np.ndarray]:
    ts, ps = [], []
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if r["type"] == "robot" and r["robot"] == 1:
            ts.append(r["t"])
            ps.append(r["position"])
    return ts, np.array(ps)


def _at(truth: tuple[list[float], np.ndarray], t: float) -> np.ndarray:
    ts, ps = truth
    i = min(max(bisect.bisect_right(ts, t), 1), len(ts) - 1)
    a = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
    return np.asarray((1 - a) * ps[i - 1] + a * ps[i])


@pytest.mark.parametrize(("method", "mean_mm", "p90_mm"), [("robust", 20, 35), ("rls", 60, 150)])
def test_replay_poses_are_close_to_the_truth_and_byte_identical(
    run: dict[str, Path], tmp_path: Path, method: str, mean_mm: float, p90_mm: float
) -> None:
    outs = []
    for k in range(2):
        out = tmp_path / f"poses{k}.jsonl"
        args = ["replay", str(run["cap"]), "--cameras", str(run["cams"]), "--method", method]
        assert main([*args, "--out", str(out)]) == 0
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    poses = [json.loads(line) for line in outs[0].splitlines()]
    assert len(poses) >= 30  # 60 key-frame instants, some seen by one camera only
    truth = _truth(run["truth"])
    err = [1000 * np.linalg.norm(np.array(p["position"]) - _at(truth, p["t"])) for p in poses]
    assert all(p["type"] == "pose" and p["method"] == method and p["robot"] == 1 for p in poses)
    assert all(len(p["views"]) >= 2 and len(p["tracked"]) == 3 for p in poses)
    assert np.mean(err) < mean_mm
    assert np.percentile(err, 90) < p90_mm


def test_each_pose_follows_its_group_closed_event(run: dict[str, Path]) -> None:
    cameras = load_cameras(run["cams"])
    p = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False, cameras=cameras))
    events = CaptureFeeder(p, 2).replay(read_capture(run["cap"]).records)
    poses = 0
    for i, ev in enumerate(events):
        if isinstance(ev, PoseEstimated):
            prev = events[i - 1]
            assert isinstance(prev, GroupClosed)
            assert (prev.group.signature, prev.group.index, prev.group.t) == (
                ev.robot,
                ev.index,
                ev.t,
            )
            poses += 1
    assert p.fusion is not None and poses == p.fusion.stats.poses > 0
    groups = sum(isinstance(e, GroupClosed) for e in events)
    st = p.fusion.stats
    assert st.groups == groups == st.poses + st.too_few_views + st.degenerate + st.errors


def test_a_missing_or_invalid_cameras_file_is_a_clear_error(
    run: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = str(tmp_path / "p.jsonl")
    missing = tmp_path / "nope.json"
    assert main(["replay", str(run["cap"]), "--cameras", str(missing), "--out", out]) == 2
    assert "nope.json" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    doc = json.loads(run["cams"].read_text())
    doc["cameras"][0].pop("R", None)
    doc["cameras"][0]["P"] = [[1, 2, 3]]
    bad.write_text(json.dumps(doc))
    assert main(["replay", str(run["cap"]), "--cameras", str(bad), "--out", out]) == 2
    err = capsys.readouterr().err
    assert "bad.json" in err or "CAMERAS.json" in err
    assert "P" in err


def test_replay_notes_when_the_capture_s_nodes_ran_another_sync_mode(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cap = tmp_path / "coarse.wcap"
    args = ["emulate", "--scenario", "paper-room1", "--fast", "--duration", "8"]
    assert main([*args, "--sync", "coarse", "--capture", str(cap)]) == 0
    capsys.readouterr()
    assert main(["replay", str(cap), "--sync", "fine"]) == 0  # fine: the settings' default
    out = capsys.readouterr()
    assert "fine sync" in out.out and "nodes ran coarse sync" in out.err
    assert main(["replay", str(cap)]) == 0  # without --sync: the capture's mode
    out = capsys.readouterr()
    assert "coarse sync" in out.out and "nodes ran" not in out.err
