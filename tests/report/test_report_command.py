"""`wmsn-gateway report` on a 120 s paper-room1 capture with truth, checked from outside.

Every figure must exist as a non-empty PNG and be embedded in report.html, and every number of
the summary table must equal what this test computes on its own from `replay --out` /
`--groups` (the same capture, method and sync, run as a user would) and the truth file
parsed here with numpy (not with gateway.emulator.truth or gateway.report).
"""

from __future__ import annotations

import base64
import json
import math
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from report_rooms import Room

from gateway.cli import main
from gateway.io.capture import read_capture

METHODS = ("robust", "rls")
FIGURES = {
    "error_cdf.png",
    "error_time.png",
    "error_views.png",
    "trajectory_top.png",
    "trajectory_xyz.png",
    "views_per_group.png",
    "t_u_cdf.png",
    "latency.png",
    "links.png",
}


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    w, h = struct.unpack(">II", data[16:24])
    return w, h


def jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def truth_tracks(path: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    rows: dict[int, list[list[float]]] = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if r["type"] == "robot":
            rows.setdefault(r["robot"], []).append([r["t"], *r["position"]])
    return {k: (np.array(v)[:, 0], np.array(v)[:, 1:]) for k, v in rows.items()}


def last_revisions(poses: list[dict[str, Any]]) -> list[dict[str, Any]]:
    final = {(p["robot"], p["index"]): p for p in poses}
    return list(final.values())


def errors_mm(poses: list[dict[str, Any]], tracks: dict[int, Any]) -> np.ndarray:
    out = []
    for p in poses:
        ts, ps = tracks[p["robot"]]
        if ts[0] <= p["t"] <= ts[-1]:
            true = [np.interp(p["t"], ts, ps[:, k]) for k in range(3)]
            out.append(1000.0 * math.dist(p["position"], true))
    return np.array(out)


def same(got: float | None, want: float, tol: float = 2e-6) -> bool:
    return got is not None and abs(got - want) <= tol * max(1.0, abs(want))


@pytest.fixture(scope="module")
def report(room1: Room, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report")
    args = ["report", str(room1.capture), "--cameras", str(room1.cameras)]
    args += ["--truth", str(room1.truth), "--method", *METHODS, "--out", str(out)]
    assert main(args) == 0
    return out


def test_every_figure_is_written_and_embedded(report: Path) -> None:
    summary = json.loads((report / "summary.json").read_text())
    assert set(summary["figures"]) == FIGURES
    html = (report / "report.html").read_text()
    for name in FIGURES:
        w, h = png_size(report / name)
        assert w >= 400 and h >= 300 and (report / name).stat().st_size > 5000
        assert base64.b64encode((report / name).read_bytes()).decode() in html, name
    # Self-contained: nothing is loaded from anywhere, and the summary table comes first.
    assert re.findall(r'(?:src|href)="(?!data:)', html) == []
    assert html.index('id="summary"') < html.index("<figure")


def test_summary_numbers_equal_those_of_replay_and_truth(
    report: Path, room1: Room, tmp_path: Path
) -> None:
    summary = json.loads((report / "summary.json").read_text())
    tracks = truth_tracks(room1.truth)
    records = read_capture(room1.capture).records
    span = (records[-1].mono_ns - records[0].mono_ns) / 1e9
    assert same(summary["span_s"], span)
    assert [(r["method"], r["sync"]) for r in summary["runs"]] == [(m, "fine") for m in METHODS]
    for row in summary["runs"]:
        poses_path, groups_path = tmp_path / f"{row['method']}.jsonl", tmp_path / "groups.jsonl"
        args = ["replay", str(room1.capture), "--cameras", str(room1.cameras)]
        args += ["--method", row["method"], "--out", str(poses_path), "--groups", str(groups_path)]
        args += ["--sync", row["sync"]]  # the run's sync (replay's own default is the capture's)
        assert main(args) == 0
        poses = last_revisions(jsonl(poses_path))
        groups = jsonl(groups_path)
        assert row["poses"] == len(poses) > 150
        assert row["groups"] == len(groups)
        assert same(row["coverage"], len(poses) / (math.floor(span / 0.5) * len(tracks)))
        assert same(row["views_mean"], float(np.mean([len(p["views"]) for p in poses])))

        err = errors_mm(poses, tracks)
        assert row["error_mm"]["n"] == err.size == len(poses) - row["poses_without_truth"]
        for key, want in (
            ("mean", err.mean()),
            ("median", np.median(err)),
            ("p90", np.percentile(err, 90)),
            ("max", err.max()),
            ("rms", math.sqrt((err**2).mean())),
        ):
            assert same(row["error_mm"][key], float(want), 1e-5), (row["method"], key)

        t_u = np.array([g["t_u_ms"] for g in groups if not g["late"] and len(g["views"]) >= 2])
        assert row["t_u_ms"]["n"] == t_u.size
        assert same(row["t_u_ms"]["mean"], float(t_u.mean()))
        assert same(row["t_u_ms"]["p90"], float(np.percentile(t_u, 90)))
        latency = np.array([p["latency_s"] for p in poses])
        assert same(row["latency_s"]["median"], float(np.median(latency)))

    cams = json.loads(room1.cameras.read_text())["cameras"]
    assert summary["calibration"]["cameras"] == len(cams)
    assert same(summary["calibration"]["rms_px_mean"], float(np.mean([c["rms_px"] for c in cams])))


def test_replay_prints_the_error_summary_of_the_same_poses(
    room1: Room, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "poses.jsonl"
    args = ["replay", str(room1.capture), "--cameras", str(room1.cameras), "--out", str(out)]
    assert main([*args, "--truth", str(room1.truth)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("3D error"))
    err = errors_mm(last_revisions(jsonl(out)), truth_tracks(room1.truth))
    assert f"over {err.size} poses: mean {err.mean():.1f} mm" in line
    assert f"median {np.median(err):.1f} mm, p90 {np.percentile(err, 90):.1f} mm" in line


def test_bad_inputs_get_one_sentence_and_exit_2(
    room1: Room, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["report", str(room1.capture), "--out", str(tmp_path / "r")]
    assert main([*base, "--cameras", str(tmp_path / "none.json")]) == 2
    assert "cannot read cameras file" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main([*base, "--cameras", str(bad)]) == 2
    assert "is not JSON" in capsys.readouterr().err
    args = [*base, "--cameras", str(room1.cameras), "--truth", str(tmp_path / "t.jsonl")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such truth file" in err
    assert not (tmp_path / "r").exists()


def test_node_map_against_truth(tmp_path: Path) -> None:
    """A thesis-grid run: the node map figure, and its score from NODEMAP.json + truth."""
    cap, truth, meas = (tmp_path / n for n in ("g.wcap", "t.jsonl", "m.json"))
    args = ["emulate", "--scenario", "thesis-grid", "--fast", "--duration", "2", "--capture"]
    args += [str(cap), "--truth", str(truth), "--measurements", str(meas)]
    assert main(args) == 0
    cams = tmp_path / "cams.json"
    cams.write_text(json.dumps({"format": "wmsn-cameras", "version": 1, "cameras": []}))
    nodemap = tmp_path / "nodemap.json"
    assert main(["calibrate", "nodes", str(meas), "--out", str(nodemap)]) == 0
    out = tmp_path / "r"
    args = ["report", str(cap), "--cameras", str(cams), "--truth", str(truth)]
    assert main([*args, "--measurements", str(meas), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert "nodemap.png" in summary["figures"] and png_size(out / "nodemap.png")[0] >= 400
    nm = json.loads(nodemap.read_text())
    score = summary["nodemap"]["score"]
    assert score["nodes"] == len(nm["nodes"]) == 100
    assert score["placed"] == sum(n["position"] is not None for n in nm["nodes"])
    assert score["good"] == sum(n["good"] for n in nm["nodes"])
    # The aligned map is the estimate moved rigidly: distances between nodes are kept.
    est = {n["id"]: n for n in summary["nodemap"]["nodes"] if n["aligned_position"]}
    a, b = sorted(est)[:2]
    d_est = math.dist(est[a]["position"], est[b]["position"])
    assert abs(math.dist(est[a]["aligned_position"], est[b]["aligned_position"]) - d_est) < 1e-5
    true = {}
    for line in truth.read_text().splitlines():
        r = json.loads(line)
        if r["type"] == "node":
            true[r["node"]] = r["position"][:2]
    errs = [math.dist(n["aligned_position"], true[i]) for i, n in est.items()]
    assert same(score["error_m"]["mean"], float(np.mean(errs)), 1e-5)
