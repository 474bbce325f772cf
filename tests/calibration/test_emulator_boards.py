"""The emulator's calibration boards (OBS.json) are placed as the paper places them (section
3.1 and 4: two boards at the centre of each room, seen by the room's cameras at once), so the
paper's calibration (eq. 5-11) and ours both run on every camera of the paper's scenarios."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gateway.calibration.camera_files import load_cameras
from gateway.cli import main
from gateway.emulator.beacons import _Board, calibration_observations
from gateway.emulator.scenarios import build, scenario

SCENARIOS = ("paper-room1", "paper-room2", "paper-two-rooms")
SEEDS = (0, 1, 7, 23)
PAPER_WORLD_ERROR_MM = 25.0  # worst seen over seeds 0-39: 18.2 mm (refined: about 5 mm)


def _obs(name: str, seed: int) -> dict[str, Any]:
    return calibration_observations(build(scenario(name), seed), seed)


def _room_index(name: str, seed: int) -> dict[int, int]:
    """node id -> index of the room whose floor holds the camera."""
    world = build(scenario(name), seed)
    out = {}
    for cfg in world.nodes:
        assert cfg.camera is not None
        x = cfg.camera.position[0]
        out[cfg.node_id] = next(
            r
            for r, room in enumerate(world.rooms)
            if room.origin[0] <= x <= room.origin[0] + room.size[0]
        )
    return out


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.parametrize("seed", SEEDS)
def test_every_camera_sees_at_least_30_points_of_both_boards_of_its_room(
    name: str, seed: int
) -> None:
    doc = _obs(name, seed)
    rooms = _room_index(name, seed)
    names = [b["name"] for b in doc["boards"]]
    assert len(names) == 2 * len({r for r in rooms.values()})
    assert len(doc["cameras"]) == len(rooms)
    for cam in doc["cameras"]:
        suffix = "" if rooms[cam["id"]] == 0 else str(rooms[cam["id"]] + 1)
        seen = {o["board"]: sum(p is not None for p in o["pixels"]) for o in cam["observations"]}
        # its own room's boards, each with >= 30 of its 48 corners; walls hide the others
        assert set(seen) == {"A" + suffix, "B" + suffix}, (cam["id"], seen)
        assert min(seen.values()) >= 30, (cam["id"], seen)


def test_boards_lie_at_the_room_centre_a_flat_at_table_height_b_upright_above_it() -> None:
    doc = _obs("paper-two-rooms", 1)
    boards = {b["name"]: np.array(b["points"]) for b in doc["boards"]}
    for r, room in enumerate(build(scenario("paper-two-rooms"), 1).rooms):
        suffix = "" if r == 0 else str(r + 1)
        a, b = boards["A" + suffix], boards["B" + suffix]
        assert np.allclose(a.mean(axis=0)[:2], room.centre)
        assert np.allclose(b.mean(axis=0)[:2], room.centre)
        assert np.ptp(a[:, 2]) == 0.0 and a[0, 2] == pytest.approx(0.75)
        assert np.ptp(b[:, 2]) == pytest.approx(0.6) and b[:, 2].min() == pytest.approx(1.0)
        assert np.ptp(b[:, 1]) == 0.0  # the upright board stands across the room's centre line


def test_a_board_hides_the_points_behind_it() -> None:
    board = _Board("B", (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), 3, 3, 0.1)
    eye = (0.1, -2.0, 1.1)
    assert board.blocks(eye, (0.1, 1.0, 1.1))  # straight through the board
    assert not board.blocks(eye, (0.1, -1.0, 1.1))  # in front of it
    assert not board.blocks(eye, (0.1, 1.0, 2.0))  # seen over its top edge
    # corners span x 0-0.2 m; the physical border (5 cm around them) hides too: these rays
    # cross the board's plane at x = 0.23 (on the border) and x = 0.27 (beside the board)
    assert board.blocks(eye, (0.1 + 2 * 0.13, 2.0, 1.1))
    assert not board.blocks(eye, (0.1 + 2 * 0.17, 2.0, 1.1))


@pytest.mark.parametrize("name", SCENARIOS)
def test_the_papers_calibration_succeeds_on_every_camera(
    name: str, tmp_path: Path, capsys: Any
) -> None:
    obs = tmp_path / "OBS.json"
    obs.write_text(json.dumps(_obs(name, 3)))
    errors = {}
    for method in ("paper", "refined"):
        out = tmp_path / f"{method}.json"
        assert main(["calibrate", "cameras", str(obs), "--out", str(out), "--method", method]) == 0
        doc = json.loads(out.read_text())
        errors[method] = [c["world_error_mm"] for c in doc["cameras"]]
        assert len(load_cameras(out)) == len(_room_index(name, 3))
    capsys.readouterr()
    assert max(errors["paper"]) <= PAPER_WORLD_ERROR_MM
    assert max(errors["refined"]) <= 8.0
    # the paper's M fits the boards, but less well than the refined pose
    assert np.mean(errors["paper"]) > np.mean(errors["refined"])
