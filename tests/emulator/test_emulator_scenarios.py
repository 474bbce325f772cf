"""Scenarios: paper-room1's tuning (Must hold 3), reproducibility, overrides, every preset runs."""

from __future__ import annotations

import dataclasses
import json

import pytest
from emu_live import TextLines

from gateway.emulator.fast import run_fast
from gateway.emulator.scenarios import SCENARIOS, ScenarioParams, build, parse_override, scenario
from gateway.emulator.stats import group_stats
from protocol import layout as L
from protocol import messages as M
from protocol import xbee as X


class _Rx:
    def __init__(self) -> None:
        self.records: list[tuple[str, int, bytes]] = []

    def write(
        self, direction: str, data: bytes, mono_ns: int | None = None, wall_ns: int | None = None
    ) -> None:
        assert mono_ns is not None
        self.records.append((direction, mono_ns, data))


@pytest.mark.slow
def test_paper_room1_coarse_mixes_2_3_4_views_with_the_papers_t_u() -> None:
    """Must hold 3, on the figures docs/emulator.md quotes (seed 0, 600 simulated seconds).

    t^u is the spread of the claimed timestamps of one instant's views, what the gateway sees.
    By SPEC.md 5.3 a claimed timestamp lies in [K, K + 25 ms), so t^u < 25 ms always; the
    clock errors show in the true sampling instants, which the truth file gives.
    """
    s = group_stats(scenario("paper-room1"), seed=0, duration_s=600.0)
    groups = s["groups"]
    multi = sum(n for views, n in groups.items() if views >= 2)
    assert multi > 800
    for views in (2, 3, 4):
        assert groups.get(views, 0) >= 0.05 * multi, groups
    assert groups[4] < groups[3] and groups[4] < groups[2]  # not always 4 views
    assert 6.0 <= s["t_u_mean_ms"] <= 15.0
    assert s["t_u_over_20ms"] > 0.0  # some groups above 20 ms
    assert s["t_u_max_ms"] < L.SAMPLE_TOLERANCE_MS
    assert 6.0 <= s["true_spread_mean_ms"] <= 20.0
    assert s["true_spread_over_20ms"] > 0.05


def test_same_seed_same_capture_and_truth_another_seed_another() -> None:
    runs = []
    for seed in (5, 5, 6):
        rx, truth = _Rx(), TextLines()
        run_fast(scenario("paper-room1"), seed, 8.0, capture=rx, truth=truth)
        runs.append((rx.records, truth.lines))
    assert runs[0] == runs[1]
    assert runs[0][0] != runs[2][0]


def test_recording_the_truth_changes_nothing_the_port_outputs() -> None:
    with_truth, without = _Rx(), _Rx()
    run_fast(scenario("paper-room1"), 4, 12.0, capture=with_truth, truth=TextLines())
    run_fast(scenario("paper-room1"), 4, 12.0, capture=without)
    assert with_truth.records == without.records


def test_truth_file_has_robot_keyframe_and_node_records_as_the_issue_defines() -> None:
    truth = TextLines()
    run_fast(scenario("paper-room1"), 2, 4.0, truth=truth)
    recs = [json.loads(line) for line in truth.lines]
    robots = [r for r in recs if r["type"] == "robot"]
    kfs = [r for r in recs if r["type"] == "keyframe"]
    nodes = [r for r in recs if r["type"] == "node"]
    assert [r["t"] for r in robots[:3]] == [0.0, 0.01, 0.02]  # every 10 ms
    assert set(robots[0]) == {"type", "robot", "t", "position"} and len(robots[0]["position"]) == 3
    assert {r["node"] for r in nodes} == {1, 2, 3, 4}
    assert all(len(r["position"]) == 3 and isinstance(r["heading"], float) for r in nodes)
    assert kfs and all(set(r) == {"type", "node", "index", "t_claimed", "t_true"} for r in kfs)
    assert all(r["index"] == int(r["t_claimed"] * 1000) // 500 for r in kfs)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_preset_runs_and_its_reports_decode(name: str) -> None:
    rx = _Rx()
    run_fast(scenario(name), 1, 12.0, capture=rx)
    frames = list(X.FrameDecoder(2).feed(b"".join(d for k, _, d in rx.records if k == "rx")))
    msgs = [M.decode(f.data) for f in frames if isinstance(f, X.ReceivePacket)]
    world = build(scenario(name), 1)
    senders = {m.node_id for m in msgs if hasattr(m, "node_id")}
    assert senders == {n.node_id for n in world.nodes}
    if name == "thesis-grid":
        assert len(world.nodes) == 100
        assert any(isinstance(m, M.RangingReport) for m in msgs)
        assert any(isinstance(m, M.VisionReport) for m in msgs)
    else:
        assert any(isinstance(m, M.DetectionReport) and m.flags & L.DR_FLAG_SYNCED for m in msgs)


def test_preset_geometry_matches_the_paper() -> None:
    assert [r.size for r in build(scenario("paper-room1"), 0).rooms] == [(3.6, 4.5, 2.5)]
    assert [r.size for r in build(scenario("paper-room2"), 0).rooms] == [(3.3, 4.5, 2.5)]
    two = build(scenario("paper-two-rooms"), 0)
    assert len(two.nodes) == 8 and len(two.robots) == 2
    for n in build(scenario("paper-room1"), 0).nodes:
        assert n.camera is not None and n.camera.position[2] == pytest.approx(2.3)


def test_set_overrides_are_typed_and_unknown_names_are_refused() -> None:
    assert parse_override("speed=0.5") == ("speed", 0.5)
    assert parse_override("robots=2") == ("robots", 2)
    assert parse_override("beacons=false") == ("beacons", False)
    assert parse_override("loss=0.1,0.2") == ("loss", (0.1, 0.2))
    assert scenario("paper-room1", trajectory="cross").trajectory == "cross"
    with pytest.raises(ValueError, match="unknown scenario parameter 'nope'"):
        parse_override("nope=1")
    with pytest.raises(ValueError, match="bad value for robots"):
        parse_override("robots=two")
    with pytest.raises(KeyError, match="unknown scenario"):
        scenario("room9")


def test_every_parameter_is_documented() -> None:
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "emulator.md").read_text()
    missing = [f.name for f in dataclasses.fields(ScenarioParams) if f"`{f.name}`" not in doc]
    assert missing == []
