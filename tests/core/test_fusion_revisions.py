"""Provisional poses (fusion.provisional_poses): earlier than the closed groups' poses, and the
closed groups' poses exactly those of a run without them, on an emulated capture."""

from __future__ import annotations

import dataclasses
import statistics
from pathlib import Path

import pytest

from gateway.calibration.camera_files import load_cameras
from gateway.cli import main
from gateway.core.clustering import ClusterConfig
from gateway.core.events import Event, GroupClosed, PoseEstimated
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.io.capture import read_capture
from gateway.io.replay import CaptureFeeder


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("revisions")
    cap, obs, cams = d / "run.wcap", d / "obs.json", d / "cameras.json"
    args = ["emulate", "--scenario", "paper-room1", "--fast", "--duration", "40", "--seed", "2"]
    args += ["--capture", str(cap), "--calibration-obs", str(obs)]
    assert main(args) == 0
    assert main(["calibrate", "cameras", str(obs), "--out", str(cams)]) == 0
    return cap, cams


def _replay(capture: tuple[Path, Path], provisional: bool) -> list[Event]:
    cap, cams = capture
    base = PipelineConfig.for_mode("coarse", generate_beacons=False, cameras=load_cameras(cams))
    config = dataclasses.replace(base, cluster=ClusterConfig(provisional=provisional))
    feeder = CaptureFeeder(Pipeline(config), 2)
    return feeder.replay(read_capture(cap).records)


def test_closed_groups_and_their_poses_are_the_same_with_provisional_poses(
    capture: tuple[Path, Path],
) -> None:
    off, on = _replay(capture, False), _replay(capture, True)
    final = [e for e in on if isinstance(e, GroupClosed | PoseEstimated) and not _prov(e)]
    assert final == [e for e in off if isinstance(e, GroupClosed | PoseEstimated)]
    assert not any(_prov(e) for e in off)
    provisional = [e for e in on if isinstance(e, PoseEstimated) and e.provisional]
    assert len(provisional) > 20
    closed = {(e.robot, e.index): e for e in final if isinstance(e, PoseEstimated)}
    for p in provisional:  # each is followed by its closed group's pose, later, with more views
        c = closed[(p.robot, p.index)]
        assert p.closed_at <= c.closed_at and set(p.views) <= set(c.views)
    firsts: dict[tuple[int, int], float] = {}
    for e in on:
        if isinstance(e, PoseEstimated):
            firsts.setdefault((e.robot, e.index), e.closed_at - e.t)
    median_first = statistics.median(firsts.values())
    median_final = statistics.median(c.closed_at - c.t for c in closed.values())
    assert median_first < median_final


def _prov(e: Event) -> bool:
    return isinstance(e, PoseEstimated) and e.provisional


def test_poses_are_the_objects_their_constructor_makes(capture: tuple[Path, Path]) -> None:
    """Fusion builds its poses through PoseEstimated's slots (protocol.messages.unchecked),
    which is the same object only while the class checks nothing when built."""
    assert not hasattr(PoseEstimated, "__post_init__")
    poses = [e for e in _replay(capture, True) if isinstance(e, PoseEstimated)]
    assert any(p.provisional for p in poses) and any(not p.provisional for p in poses)
    for p in poses:
        again = PoseEstimated(**{f.name: getattr(p, f.name) for f in dataclasses.fields(p)})
        assert again == p and hash(again) == hash(p)
