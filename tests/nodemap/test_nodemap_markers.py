"""The node map's inputs from what real nodes can give: their VisionReports of each other's
markers (SPEC.md 5.5) as the gateway received them, and the ranges a tape measure gave.

The emulated paper room with markers (`--set markers=true`) plays the nodes; the gateway's
pipeline keeps their vision rounds; `calibrate nodes` merges them with a hand-written ranges
file and says what it took from each.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import pytest

from gateway.calibration.nodemap.received import measurements_from_nodes
from gateway.cli import main
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.emulator.fast import run_fast
from gateway.emulator.scenarios import build, scenario
from protocol import xbee as X

SEED = 3


class _Rx:
    def __init__(self) -> None:
        self.records: list[tuple[str, int, bytes]] = []

    def write(
        self, direction: str, data: bytes, mono_ns: int | None = None, wall_ns: int | None = None
    ) -> None:
        assert mono_ns is not None
        self.records.append((direction, mono_ns, data))


def _received_measurements() -> dict[str, object]:
    rx = _Rx()
    run_fast(scenario("paper-room1", markers=True), SEED, 40.0, capture=rx)
    pipeline = Pipeline(PipelineConfig.for_mode("coarse", generate_beacons=False))
    dec = X.FrameDecoder(2)
    for direction, t_ns, data in rx.records:
        if direction == "rx":
            for frame in dec.feed(data):
                pipeline.feed_received(t_ns / 1e9, frame)
    return measurements_from_nodes(pipeline.registry.nodes)


def test_calibrate_nodes_merges_received_vision_with_taped_ranges(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    live = _received_measurements()
    world = build(scenario("paper-room1", markers=True), SEED)
    spots = {n.node_id: n.camera.position for n in world.nodes if n.camera is not None}
    assert live["nodes"] == sorted(spots) and live["ranges"] == []
    vision = live["vision"]
    assert isinstance(vision, list) and {v["node"] for v in vision} == set(spots)
    tape = {
        "nodes": sorted(spots),
        "ranges": [
            [a, b, round(math.dist(spots[a][:2], spots[b][:2]), 3)]
            for a, b in itertools.combinations(sorted(spots), 2)
        ],
    }
    (tmp_path / "received.json").write_text(json.dumps(live))
    (tmp_path / "tape.json").write_text(json.dumps(tape))
    out = tmp_path / "NODEMAP.json"
    argv = ["calibrate", "nodes", str(tmp_path / "received.json"), str(tmp_path / "tape.json")]
    assert main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"using {tmp_path / 'received.json'}: 0 ranges, vision of 4 nodes" in printed
    assert f"using {tmp_path / 'tape.json'}: 6 ranges, vision of 0 nodes" in printed
    # Four corner nodes that each see one marker are too few for either method to place (a
    # heading needs three seen neighbours, docs/nodemap.md): the map lists them, unplaced.
    doc = json.loads(out.read_text())
    assert [n["id"] for n in doc["nodes"]] == sorted(spots)


def test_vision_of_one_node_in_two_files_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = {"nodes": [1, 2, 3], "ranges": [[1, 2, 1.0]], "vision": [{"node": 1, "seen": []}]}
    b = {"nodes": [1, 2, 3], "ranges": [[2, 3, 1.0]], "vision": [{"node": 1, "seen": []}]}
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    argv = ["calibrate", "nodes", str(tmp_path / "a.json"), str(tmp_path / "b.json")]
    assert main([*argv, "--out", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err
    assert "vision of node 1 is also in" in err and "a.json" in err
