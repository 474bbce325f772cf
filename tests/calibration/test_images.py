"""`calibrate images` on the emulator's rendered PIXY frames, against OpenCV's solvePnP.

Images -> OBS.json -> CAMERAS.json: the camera centres must be within 1.5 x the error of
cv2.solvePnP given the true intrinsics and the same detected corners (issue's "Must hold").
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gateway.calibration.camera_files import load_cameras
from gateway.calibration.images import BoardsFileError, parse_boards
from gateway.cli import main
from gateway.emulator.scenarios import build, scenario

cv2 = pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    d = tmp_path_factory.mktemp("images")
    world = build(scenario("paper-room1"), 3)
    assert (
        main(
            [
                "emulate",
                "--scenario",
                "paper-room1",
                "--seed",
                "3",
                "--fast",
                "--duration",
                "0.1",
                "--calibration-images",
                str(d / "img"),
            ]
        )
        == 0
    )
    return d, world


def test_images_to_cameras_within_solvepnp(
    rendered: tuple[Path, object], capsys: pytest.CaptureFixture[str]
) -> None:
    d, world = rendered
    obs, cams = d / "OBS.json", d / "CAMERAS.json"
    assert main(["calibrate", "images", str(d / "img"), "--out", str(obs)]) == 0
    assert main(["calibrate", "cameras", str(obs), "--out", str(cams)]) == 0
    doc = json.loads(obs.read_text())
    points = {b["name"]: np.array(b["points"]) for b in doc["boards"]}
    calibrated = load_cameras(cams)
    ours, anchor = [], []
    for cfg in world.nodes:  # type: ignore[attr-defined]
        cam = cfg.camera
        entry = next(c for c in doc["cameras"] if c["id"] == cfg.node_id)
        X = np.vstack([points[o["board"]] for o in entry["observations"]])
        x = np.vstack([np.array(o["pixels"]) for o in entry["observations"]])
        K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
        ok, rvec, tvec = cv2.solvePnP(X, x, K, np.array(cam.kc), flags=cv2.SOLVEPNP_ITERATIVE)
        assert ok
        R, _ = cv2.Rodrigues(rvec)
        true_c = np.array(cam.position)
        anchor.append(np.linalg.norm(-R.T @ tvec.reshape(3) - true_c))
        ours.append(np.linalg.norm(calibrated[cfg.node_id].center - true_c))
    ours_rms = float(np.sqrt(np.mean(np.square(ours))))
    anchor_rms = float(np.sqrt(np.mean(np.square(anchor))))
    print(f"centre error rms: images {1000 * ours_rms:.1f} mm, solvePnP {1000 * anchor_rms:.1f} mm")
    assert len(ours) == 4
    assert ours_rms <= 1.5 * anchor_rms


def test_missing_board_is_one_sentence(
    rendered: tuple[Path, object], capsys: pytest.CaptureFixture[str]
) -> None:
    d, _ = rendered
    bad = d / "bad"
    (bad / "cam1").mkdir(parents=True)
    (bad / "BOARDS.json").write_text((d / "img" / "BOARDS.json").read_text())
    (bad / "cam1" / "A.png").write_bytes((d / "img" / "cam1" / "A.png").read_bytes())
    assert main(["calibrate", "images", str(bad), "--out", str(d / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "camera 1" in err and "at least two placed boards" in err


def test_boards_file_errors_name_the_field() -> None:
    with pytest.raises(BoardsFileError, match=r"boards\[0\]\.square"):
        parse_boards(
            {
                "boards": [
                    {
                        "name": "A",
                        "corners": [9, 6],
                        "square": -1,
                        "origin": [0, 0, 0],
                        "ex": [1, 0, 0],
                        "ey": [0, 1, 0],
                    }
                ]
            }
        )
    with pytest.raises(BoardsFileError, match="perpendicular"):
        parse_boards(
            {
                "boards": [
                    {
                        "name": "A",
                        "corners": [9, 6],
                        "square": 0.1,
                        "origin": [0, 0, 0],
                        "ex": [1, 0, 0],
                        "ey": [1, 0, 0],
                    }
                ]
            }
        )


def test_misdetected_handheld_view_is_left_out() -> None:
    """Corners projected by the emulator's camera (0.05 px noise); one hand-held view gets
    corners shifted by a pixel: it is left out with a warning and the intrinsics stay right."""
    import random

    from gateway.calibration.images import Board, BoardView, calibrate_from_views
    from gateway.emulator.render import handheld_poses

    world = build(scenario("paper-room1"), 2)
    cam = world.nodes[1].camera
    assert cam is not None
    noise = np.random.default_rng(4)
    board = Board("A", 9, 6, 0.10, (1.35, 2.0, 0.75), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    upright = Board("B", 9, 6, 0.12, (1.32, 2.25, 1.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), 2)
    boards = {"A": board, "B": upright}

    def project(points: np.ndarray) -> np.ndarray:
        px = np.array([cam.project((p[0], p[1], p[2])) for p in points])
        return px + noise.normal(0, 0.05, px.shape)

    views = [BoardView(b.name, True, project(b.world_points()), b.name) for b in (board, upright)]
    for k, b in enumerate(handheld_poses(cam, 9, 6, 0.10, 12, random.Random(1))):
        px = project(np.array(b.points()))
        if k == 3:
            px[::5] += 1.5  # every fifth corner misplaced
        views.append(BoardView("A", False, px, f"A-hand{k}"))
    r = calibrate_from_views(2, views, boards)
    assert any(w.startswith("A-hand3: left out") for w in r.warnings)
    assert "A-hand3" not in r.view_rms_px
    assert abs(r.intrinsics.fc[0] - cam.fx) < 1.0
    assert abs(r.intrinsics.cc[0] - cam.cx) < 1.0 and abs(r.intrinsics.cc[1] - cam.cy) < 1.0
