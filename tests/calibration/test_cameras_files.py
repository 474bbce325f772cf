"""OBS.json and CAMERAS.json, and `wmsn-gateway calibrate cameras` end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cameras_scene import ROOM_CAMERAS, SIZE, boards

from gateway.calibration.camera_files import (
    CameraFileError,
    load_cameras,
    parse_cameras,
    parse_observations,
    read_observations,
)
from gateway.cli import main

BOARDS = boards()


def obs_document(noise_px: float = 0.0, intrinsics: bool = True) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    cams = []
    for cid, cam in ROOM_CAMERAS.items():
        entry: dict[str, Any] = {"id": cid, "image_size": list(SIZE), "observations": []}
        if intrinsics:
            entry["intrinsics"] = {
                "fc": list(cam.fc),
                "cc": list(cam.cc),
                "alpha_c": cam.alpha_c,
                "kc": list(cam.kc),
            }
        for name, pts in BOARDS.items():
            pix = cam.project(pts) + rng.normal(0, noise_px, (len(pts), 2))
            pixels: list[Any] = pix.tolist()
            pixels[0] = None  # a corner this camera did not see
            entry["observations"].append({"board": name, "pixels": pixels})
        cams.append(entry)
    return {
        "boards": [{"name": n, "points": p.tolist()} for n, p in BOARDS.items()],
        "cameras": cams,
    }


def test_observations_gather_each_cameras_points() -> None:
    obs = parse_observations(obs_document())
    assert [o.camera_id for o in obs] == [1, 2, 3, 4]
    first = obs[0]
    n = len(BOARDS["A"]) + len(BOARDS["B"]) - 2
    assert first.world.shape == (n, 3)
    assert first.pixels.shape == (n, 2)
    assert first.boards.count("A") == len(BOARDS["A"]) - 1
    assert np.array_equal(first.world[0], BOARDS["A"][1])
    assert first.intrinsics is not None
    assert first.intrinsics.kc == ROOM_CAMERAS[1].kc


def test_calibrate_cameras_command_writes_cameras_json(tmp_path: Path, capsys: Any) -> None:
    obs_path = tmp_path / "OBS.json"
    out = tmp_path / "CAMERAS.json"
    obs_path.write_text(json.dumps(obs_document(noise_px=0.2)))
    assert main(["calibrate", "cameras", str(obs_path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "camera 3: rms" in printed
    doc = json.loads(out.read_text())
    assert doc["format"] == "wmsn-cameras"
    for entry in doc["cameras"]:
        assert {"id", "P", "K", "kc", "R", "t", "center", "rms_px", "world_error_mm"} <= set(entry)
        P, K = np.array(entry["P"]), np.array(entry["K"])
        Rt = np.column_stack([entry["R"], entry["t"]])
        assert np.allclose(P, K @ Rt, atol=1e-12)
        assert entry["rms_px"] <= 0.3
    cams = load_cameras(out)
    assert sorted(cams) == [1, 2, 3, 4]
    for cid, cam in cams.items():
        assert np.linalg.norm(cam.center - ROOM_CAMERAS[cid].center) < 0.02
        assert cam.kc == ROOM_CAMERAS[cid].kc
        assert cam.image_size == SIZE


def test_paper_method_and_estimated_intrinsics_run_from_the_command(tmp_path: Path) -> None:
    obs_path = tmp_path / "OBS.json"
    obs_path.write_text(json.dumps(obs_document(intrinsics=False)))
    errors = {}
    for method in ("paper", "refined"):
        out = tmp_path / f"{method}.json"
        args = ["calibrate", "cameras", str(obs_path), "--out", str(out), "--method", method]
        assert main(args) == 0
        cams = load_cameras(out)
        errors[method] = max(
            np.linalg.norm(cam.center - ROOM_CAMERAS[cid].center) for cid, cam in cams.items()
        )
    # noise-free pixels: the refinement models the distortion that the paper's linear fit ignores
    assert errors["refined"] < 1e-6
    assert 0.01 < errors["paper"] < 0.1


def test_the_installed_command_reports_bad_input_in_one_sentence(tmp_path: Path) -> None:
    doc = obs_document()
    doc["cameras"][1]["observations"][0]["pixels"].pop()
    obs_path = tmp_path / "OBS.json"
    obs_path.write_text(json.dumps(doc))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "gateway",
            "calibrate",
            "cameras",
            str(obs_path),
            "--out",
            str(tmp_path / "C.json"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        "wmsn-gateway calibrate: OBS.json: cameras[1] (id 2).observations[0].pixels: "
        "62 entries but board 'A' has 63 points"
    )
    assert not (tmp_path / "C.json").exists()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("boards"), "OBS.json: missing field 'boards'"),
        (
            lambda d: d["cameras"][0].pop("image_size"),
            "cameras[0] (id 1): missing field 'image_size'",
        ),
        (
            lambda d: d["cameras"][2]["observations"][1].update(board="C"),
            "cameras[2] (id 3).observations[1].board: no board named 'C'",
        ),
        (
            lambda d: d["cameras"][0]["intrinsics"].update(fc=[300.0]),
            "cameras[0] (id 1).intrinsics.fc: expected a list of 2 numbers",
        ),
        (
            lambda d: d["cameras"][3]["observations"][0]["pixels"].__setitem__(5, [1.0, "x"]),
            "cameras[3] (id 4).observations[0].pixels[5][1]: expected a finite number",
        ),
        (lambda d: d["cameras"][1].update(id=1), "cameras[1] (id 1): camera id 1 appears twice"),
        (lambda d: d["boards"][1].update(name="A"), "boards[1].name: board 'A' is defined twice"),
    ],
)
def test_bad_obs_json_errors_name_the_field_and_camera(edit: Any, message: str) -> None:
    doc = obs_document()
    edit(doc)
    with pytest.raises(CameraFileError) as info:
        parse_observations(doc)
    assert message in str(info.value)


def test_unreadable_files_are_named(tmp_path: Path) -> None:
    bad = tmp_path / "OBS.json"
    bad.write_text('{"boards": [')
    with pytest.raises(CameraFileError, match=r"OBS\.json: not valid JSON at line 1"):
        read_observations(bad)
    with pytest.raises(CameraFileError, match=r"missing\.json: cannot read"):
        load_cameras(tmp_path / "missing.json")


def _cameras_doc() -> dict[str, Any]:
    cam = ROOM_CAMERAS[2]
    return {
        "format": "wmsn-cameras",
        "version": 1,
        "cameras": [
            {
                "id": 2,
                "P": cam.P.tolist(),
                "K": cam.K.tolist(),
                "kc": list(cam.kc),
                "R": cam.R.tolist(),
                "t": cam.t.tolist(),
                "center": cam.center.tolist(),
            }
        ],
    }


def test_cameras_json_with_only_p_is_decomposed() -> None:
    doc = _cameras_doc()
    for key in ("K", "R", "t", "center"):
        doc["cameras"][0].pop(key)
    doc["cameras"][0]["P"] = (-2.0 * ROOM_CAMERAS[2].P).tolist()
    cam = parse_cameras(doc)[2]
    assert np.allclose(cam.center, ROOM_CAMERAS[2].center, atol=1e-12)
    assert np.allclose(cam.K, ROOM_CAMERAS[2].K, atol=1e-9)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c["P"][0].__setitem__(3, 5.0), "cameras[0] (id 2).P: is not K [R | t]"),
        (lambda c: c["R"][0].__setitem__(0, 2.0), "cameras[0] (id 2).R: not a rotation matrix"),
        (lambda c: c.update(center=[0, 0, 0]), "cameras[0] (id 2).center: does not match"),
        (lambda c: c.update(kc=[0, 0]), "cameras[0] (id 2).kc: expected a list of 5 numbers"),
        (lambda c: [c.pop(k) for k in ("K", "P")], "cameras[0] (id 2): needs K, R and t, or P"),
    ],
)
def test_bad_cameras_json_errors_name_the_field_and_camera(edit: Any, message: str) -> None:
    doc = _cameras_doc()
    edit(doc["cameras"][0])
    with pytest.raises(CameraFileError) as info:
        parse_cameras(doc)
    assert message in str(info.value)


def test_a_papers_camera_round_trips_through_cameras_json_with_its_kn(tmp_path: Path) -> None:
    obs_path = tmp_path / "OBS.json"
    out = tmp_path / "CAMERAS.json"
    obs_path.write_text(json.dumps(obs_document(noise_px=0.5)))
    assert (
        main(["calibrate", "cameras", str(obs_path), "--out", str(out), "--method", "paper"]) == 0
    )
    doc = json.loads(out.read_text())
    cams = load_cameras(out)
    for entry in doc["cameras"]:
        cam = cams[entry["id"]]
        assert cam.Kn is not None and np.allclose(cam.Kn, entry["Kn"], atol=0)
        P, K, Kn = np.array(entry["P"]), np.array(entry["K"]), np.array(entry["Kn"])
        assert np.allclose(P, K @ Kn @ np.column_stack([entry["R"], entry["t"]]), atol=1e-12)
        assert np.allclose(cam.P, P, atol=1e-12)
    entry = doc["cameras"][0]
    entry["Kn"][2][0] = 0.5
    with pytest.raises(CameraFileError, match=r"cameras\[0\] \(id 1\)\.Kn: expected"):
        parse_cameras(doc)
