"""Node markers and VisionReports from the firmware (SPEC.md 5.5).

A node sees the other nodes' marker spheres (PIXY signature MARKER_SIGNATURE) and reports them
as range and bearing in a VisionReport, at most every VISION_PERIOD_MS, right after a report in
its slot. The host build checks the packing against `protocol` and the range and bearing
against the formulas of SPEC.md 5.5 written out here; the real ELF in simavr checks the whole
path: PIXY frames with markers in, VisionReports out, through the gateway's pipeline into the
measurements `calibrate nodes` reads.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.calibration.nodemap import load_measurements
from gateway.calibration.nodemap.received import measurements_from_nodes
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.core.timesync import TimeSync, TimesyncConfig
from gateway.emulator.firmware_node import FirmwareNode
from gateway.emulator.node import marker_observation
from protocol import layout as L
from protocol import pixy, xbee
from protocol.messages import (
    Block,
    DetectionReport,
    VisionEntry,
    VisionReport,
    decode,
    encode,
)

if TYPE_CHECKING:
    from conftest import HostDriver

pytestmark = pytest.mark.firmware


def expected_entry(block: Block, focal_dpx: int, pixy_type: int = L.PIXY_CMUCAM5) -> VisionEntry:
    """SPEC.md 5.5: range = f D / height, rounded; bearing = atan2(cx - x, f) in 1e-4 rad."""
    h = block.height
    range_mm = min(0xFFFF, (focal_dpx * L.MARKER_DIAMETER_MM + 5 * h) // (10 * h))
    cx = 158 if pixy_type == L.PIXY_PIXY2 else 160
    bearing = round(math.atan2((cx - block.x) * 10, focal_dpx) * L.ANGLE_SCALE)
    return VisionEntry(range_mm, bearing)


# --- host build ---------------------------------------------------------------------------
vision_entries = st.builds(
    VisionEntry, range_mm=st.integers(0, 0xFFFF), bearing=st.integers(-31416, 31416)
)


@settings(max_examples=100, deadline=None)
@given(
    node_id=st.integers(1, 254),
    seq=st.integers(0, 0xFFFF),
    entries=st.lists(vision_entries, max_size=L.MARKERS_PER_FRAME),
)
def test_vision_report_bytes_match_protocol(
    host: HostDriver, node_id: int, seq: int, entries: list[VisionEntry]
) -> None:
    args = " ".join(f"{e.range_mm} {e.bearing}" for e in entries)
    wire = bytes.fromhex(host.one(f"vision {node_id} {seq} {len(entries)} {args}"))
    report = VisionReport(node_id, seq, tuple(entries))
    assert wire == encode(report)
    assert decode(wire) == report


@pytest.mark.parametrize("pixy_type", [L.PIXY_CMUCAM5, L.PIXY_PIXY2])
@pytest.mark.parametrize("focal_dpx", [L.DEFAULT_FOCAL_DPX, 2771, 1500])
def test_marker_range_and_bearing_follow_spec(
    host: HostDriver, pixy_type: int, focal_dpx: int
) -> None:
    # Every column of the image and a spread of heights: the integer CORDIC in the firmware
    # stays within one unit (1e-4 rad) of atan2, the range is exact.
    width = 316 if pixy_type == L.PIXY_PIXY2 else 320
    worst = 0
    for x in range(width):
        for h in (1, 3, 9, 40, 200):
            b = Block(L.MARKER_SIGNATURE, x, 100, h, h)
            got = host.one(f"marker {pixy_type} {focal_dpx} 7 {x} 100 {h} {h} 0").split()
            want = expected_entry(b, focal_dpx, pixy_type)
            assert int(got[0]) == want.range_mm, (x, h)
            worst = max(worst, abs(int(got[1]) - want.bearing))
    assert worst <= 1


def test_marker_of_zero_height_is_not_an_observation(host: HostDriver) -> None:
    assert host.one(f"marker 1 {L.DEFAULT_FOCAL_DPX} 7 10 10 5 0 0") == "none"


def test_pixy_keeps_markers_apart_from_detections(host: HostDriver) -> None:
    # Two helmets, three markers, two more helmets: detections keep the first three helmets
    # and count one dropped; markers are neither kept as detections nor counted as dropped,
    # and at most MARKERS_PER_FRAME of them are kept.
    sig = L.MARKER_SIGNATURE
    blocks = [Block(1, 10, 10, 4, 4), Block(2, 20, 20, 4, 4)]
    blocks += [Block(sig, 100 + i, 50, 6, 6) for i in range(L.MARKERS_PER_FRAME + 1)]
    blocks += [Block(3, 30, 30, 4, 4), Block(4, 40, 40, 4, 4)]
    stream = pixy.encode_frame(blocks) + bytes(4)  # idle words end the frame
    lines = host.ask("pixy " + stream.hex())
    assert lines[0] == "frame 3 1 1 10 10 4 4 0 2 20 20 4 4 0 3 30 30 4 4 0"
    kept = " ".join(f"{sig} {100 + i} 50 6 6 0" for i in range(L.MARKERS_PER_FRAME))
    assert lines[1] == f"markers {L.MARKERS_PER_FRAME} {kept}"
    assert lines[2] == "errors 0 frames 1 type 1"


# --- the real ELF in simavr ---------------------------------------------------------------
NODE_ID = 4
NODE64 = 0x0013A20040000004
COORDINATOR64 = 0x0013A20040B0C0DE
EPOCH_MS = 500_000
SYNC_PERIOD_MS = 2000
SIM_MS = 24_000
STEP_MS = 250
FOCAL_DPX = 2771  # the emulator's 60-degree PIXY, written to EEPROM by the harness (-F)
HELMET = Block(1, 120, 80, 20, 22)
MARKERS = (Block(L.MARKER_SIGNATURE, 40, 90, 9, 9), Block(L.MARKER_SIGNATURE, 250, 95, 14, 13))


@pytest.fixture(scope="module")
def sent(harness: Path, firmware_elf: Path) -> list[tuple[int, xbee.TransmitRequest]]:
    decoder = xbee.FrameDecoder(api_mode=2)
    out: list[tuple[int, xbee.TransmitRequest]] = []
    timesync = TimeSync(TimesyncConfig(mode="fine", sync_period_ms=SYNC_PERIOD_MS))
    with FirmwareNode(firmware_elf, NODE_ID, harness=harness, focal_dpx=FOCAL_DPX) as node:
        node.deliver(50_000, xbee.encode_frame(xbee.ModemStatus(2), api_mode=2))
        node.set_pixy_frame(0, [HELMET, *MARKERS])
        for t_ms in range(0, SIM_MS, STEP_MS):
            if t_ms >= SYNC_PERIOD_MS:
                now_s = (EPOCH_MS + t_ms) / 1000
                for req in timesync.due_beacons(now_s, [(NODE_ID, NODE64, 0x1004)]):
                    rx = xbee.ReceivePacket(COORDINATOR64, 0x0000, 0x01, req.data)
                    node.deliver(t_ms * 1000 + 6_000, xbee.encode_frame(rx, api_mode=2))
            for t_us, data in node.advance_to((t_ms + STEP_MS) * 1000):
                for f in decoder.feed(data):
                    assert isinstance(f, xbee.TransmitRequest), f
                    out.append((t_us, f))
    assert decoder.stats.discarded_bytes == 0
    return out


def test_vision_reports_carry_the_markers_seen(
    sent: list[tuple[int, xbee.TransmitRequest]],
) -> None:
    messages = [decode(f.data) for _, f in sent]
    vision = [m for m in messages if isinstance(m, VisionReport)]
    # 24 s: one soon after the first report, then every VISION_PERIOD_MS.
    assert len(vision) == 1 + (SIM_MS - 4_000) // L.VISION_PERIOD_MS
    want = tuple(expected_entry(b, FOCAL_DPX) for b in MARKERS)
    for v in vision:
        assert v.node_id == NODE_ID and v.compass is None and (v.part, v.parts) == (0, 1)
        assert [e.range_mm for e in v.entries] == [e.range_mm for e in want]
        assert all(abs(e.bearing - w.bearing) <= 1 for e, w in zip(v.entries, want, strict=True))
    assert [v.seq for v in vision] == list(range(len(vision)))


def test_vision_reports_follow_a_report_at_most_every_period(
    sent: list[tuple[int, xbee.TransmitRequest]],
) -> None:
    kinds = [type(decode(f.data)) for _, f in sent]
    times = [t for (t, f), k in zip(sent, kinds, strict=True) if k is VisionReport]
    for i, k in enumerate(kinds):
        if k is VisionReport:
            assert kinds[i - 1] is DetectionReport
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert all(g >= L.VISION_PERIOD_MS * 1000 for g in gaps)


def test_markers_never_appear_in_detection_reports(
    sent: list[tuple[int, xbee.TransmitRequest]],
) -> None:
    reports = [m for _, f in sent if isinstance(m := decode(f.data), DetectionReport)]
    seen = [b for r in reports for kf in r.key_frames for b in kf.blocks]
    assert seen and all(b == HELMET for b in seen)
    assert all(kf.dropped == 0 for r in reports for kf in r.key_frames)


def test_calibrate_nodes_reads_the_firmware_vision_through_the_pipeline(
    sent: list[tuple[int, xbee.TransmitRequest]], tmp_path: Path
) -> None:
    # What the coordinator hands the gateway: each 0x10 the node sent arrives as a 0x90.
    pipeline = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False))
    for t_us, f in sent:
        rx = xbee.ReceivePacket(NODE64, 0x1004, 0x01, f.data)
        pipeline.feed_received(EPOCH_MS / 1000 + t_us / 1e6, rx)
    meas = measurements_from_nodes(pipeline.registry.nodes)
    assert meas["nodes"] == [NODE_ID]
    (seen,) = meas["vision"]
    want = [expected_entry(b, FOCAL_DPX) for b in MARKERS]
    assert seen["node"] == NODE_ID
    assert [r for r, _ in seen["seen"]] == [e.range_mm / 1000 for e in want]
    path = tmp_path / "MEAS.json"
    path.write_text(json.dumps(meas))
    loaded = load_measurements(path)
    k = loaded.index_of(NODE_ID)
    assert loaded.vision[k].shape == (len(MARKERS), 2)
    assert loaded.vision[k][:, 0].tolist() == [e.range_mm / 1000 for e in want]


@pytest.mark.parametrize("focal_dpx", [L.DEFAULT_FOCAL_DPX, 2771])
def test_emulator_node_model_computes_markers_as_the_firmware(
    host: HostDriver, focal_dpx: int
) -> None:
    # gateway/emulator/node.py models the firmware's integer arithmetic exactly (CMUcam5).
    for x in range(0, 320, 3):
        for h in (1, 5, 9, 40, 200):
            got = host.one(f"marker 1 {focal_dpx} 7 {x} 100 {h} {h} 0").split()
            model = marker_observation(Block(L.MARKER_SIGNATURE, x, 100, h, h), focal_dpx)
            assert model is not None
            assert (model.range_mm, model.bearing) == (int(got[0]), int(got[1])), (x, h)
