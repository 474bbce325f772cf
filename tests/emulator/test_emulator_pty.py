"""The emulator on a real pty, read with pyserial.

Must hold 1: AT AP / AT NP get 0x88 answers with the coordinator's values, and the 0x90 frames
decode (with `protocol`) into valid DetectionReports whose blocks are where the emulator's own
PIXY model puts the helmet at the key frame's true sampling instant.

Must hold 2 (the live half): what the pty delivered equals what the same seed produces in
process, and, up to the first byte the two gateways wrote differently, what `--fast` produces.
"""

from __future__ import annotations

import collections

from emu_live import AT_QUERIES, MIN_CHECKED_BLOCKS, ND_FRAME_ID, SEED, FastRun, LiveSession

from gateway.emulator.camera import CameraModel
from gateway.emulator.engine import CHANNEL, COORDINATOR64, PAN_ID, Emulator
from gateway.emulator.scenarios import build
from gateway.io.capture import read_capture
from protocol import layout as L
from protocol import messages as M
from protocol import xbee as X


def _answers(frames: list[X.Frame]) -> dict[int, list[X.AtCommandResponse]]:
    out: dict[int, list[X.AtCommandResponse]] = collections.defaultdict(list)
    for f in frames:
        if isinstance(f, X.AtCommandResponse):
            out[f.frame_id].append(f)
    return out


def test_first_frame_is_coordinator_started(live: LiveSession) -> None:
    first = live.frames()[0]
    assert first == X.ModemStatus(X.ModemStatusCode.COORDINATOR_STARTED)


def test_at_ap_and_np_get_0x88_answers_with_the_coordinators_values(live: LiveSession) -> None:
    answers = _answers(live.frames())
    ap = answers[AT_QUERIES.index(b"AP") + 1]
    np_ = answers[AT_QUERIES.index(b"NP") + 1]
    assert ap == [X.AtCommandResponse(AT_QUERIES.index(b"AP") + 1, b"AP", 0, b"\x02")]
    assert np_ == [X.AtCommandResponse(AT_QUERIES.index(b"NP") + 1, b"NP", 0, b"\x00\x54")]


def test_every_at_query_of_the_issue_is_answered_once_with_its_value(live: LiveSession) -> None:
    answers = _answers(live.frames())
    expected = {
        b"AP": 2,
        b"AO": 0,
        b"BD": 7,  # 115200 baud
        b"SH": COORDINATOR64 >> 32,
        b"SL": COORDINATOR64 & 0xFFFFFFFF,
        b"MY": 0,  # the coordinator's 16-bit address
        b"NP": 84,
        b"ID": PAN_ID,
        b"CH": CHANNEL,
        b"NT": 0x3C,  # node discovery time, 6 s in 100 ms units
        b"NO": 0,
        b"AI": 0,  # associated: the network is up
        b"OP": PAN_ID,
    }
    for k, cmd in enumerate(AT_QUERIES, start=1):
        (a,) = answers[k]
        assert (a.command, a.status) == (cmd, X.AtStatus.OK)
        if cmd in expected:
            assert int.from_bytes(a.data, "big") == expected[cmd], cmd
        else:  # VR, HV: firmware and hardware version, two bytes each
            assert len(a.data) == 2 and a.data != b"\x00\x00", cmd


def test_nd_answers_once_per_node_with_its_addresses_and_name(live: LiveSession) -> None:
    nd = _answers(live.frames())[ND_FRAME_ID]
    world = build(live.params, SEED)
    seen = {}
    for a in nd:
        assert (a.command, a.status) == (b"ND", X.AtStatus.OK)
        my = int.from_bytes(a.data[0:2], "big")
        addr64 = int.from_bytes(a.data[2:10], "big")
        name = a.data[10 : a.data.index(b"\x00", 10)].decode()
        assert addr64 not in seen
        seen[addr64] = (my, name)
    assert seen == {n.address64: (n.address16, f"CAM{n.node_id:02d}") for n in world.nodes}


def test_one_0x95_per_node_on_join(live: LiveSession) -> None:
    world = build(live.params, SEED)
    joins = [f for f in live.frames() if isinstance(f, X.NodeIdentification)]
    assert sorted((j.src64, j.src16, j.node_id) for j in joins) == sorted(
        (n.address64, n.address16, f"CAM{n.node_id:02d}") for n in world.nodes
    )


def test_every_0x10_sent_gets_exactly_one_0x8b(live: LiveSession) -> None:
    tx_ids = [
        f.frame_id
        for wire in live.sent
        for f in X.FrameDecoder(2).feed(wire)
        if isinstance(f, X.TransmitRequest)
    ]
    assert tx_ids, "the session sent no beacons"
    status = collections.Counter(
        f.frame_id for f in live.frames() if isinstance(f, X.TransmitStatus)
    )
    assert sorted(status.elements()) == sorted(tx_ids)


def _expected_centre(
    cam: CameraModel, centre: tuple[float, float, float], radius: float
) -> tuple[float, float, float, float]:
    box = cam.sphere_box(centre, radius)
    assert box is not None
    u0, v0 = max(0.0, box[0]), max(0.0, box[1])
    u1, v1 = min(cam.width - 1.0, box[2]), min(cam.height - 1.0, box[3])
    return (u0 + u1) / 2.0, (v0 + v1) / 2.0, u1 - u0, v1 - v0


def test_0x90_frames_are_valid_reports_whose_blocks_match_the_truth(live: LiveSession) -> None:
    world = live.emu.world
    robot = world.robots[0]
    cams = {n.node_id: n.camera for n in world.nodes}
    t_true = {
        (r["node"], r["index"]): r["t_true"] for r in live.emu.truth if r["type"] == "keyframe"
    }
    reports = []
    for f in live.frames():
        if isinstance(f, X.ReceivePacket):
            m = M.decode(f.data)  # raises on anything invalid
            assert not isinstance(m, M.UnknownMessage), m
            assert f.src64 == world.nodes[m.node_id - 1].address64
            if isinstance(m, M.DetectionReport):
                reports.append(m)
    assert any(m.flags & L.DR_FLAG_SYNCED for m in reports), "no report after the beacons"
    checked = 0
    for m in reports:
        for kf in m.valid_key_frames:
            index = kf.time_ms // L.DEFAULT_KEYFRAME_PERIOD_MS
            for b in kf.blocks:
                cam = cams[m.node_id]
                assert cam is not None
                u, v, w, h = _expected_centre(cam, robot.position(t_true[(m.node_id, index)]), 0.13)
                # 0.5 px centroid noise, size noise and rounding to integer pixels
                assert b.signature == robot.signature
                assert abs(b.x - u) <= 3.0 and abs(b.y - v) <= 3.0, (m.node_id, index, b, u, v)
                assert abs(b.width - w) <= 3.0 and abs(b.height - h) <= 3.0
                checked += 1
    assert checked >= MIN_CHECKED_BLOCKS


def test_live_pty_output_is_the_same_function_of_its_inputs_as_in_process(
    live: LiveSession,
) -> None:
    """The pty delivered exactly what an in-process Emulator gives for the same inputs.

    The live run's inputs are the seed and the bytes the test wrote, at the simulated instants
    run_pty handed them over (recorded by RecordingEmulator). A fresh Emulator, without truth
    recording, fed the same bytes at the same instants must output the same bytes: the pty
    adds nothing and loses nothing (its output can only stop earlier, when the run ended).
    """
    ref = Emulator(live.params, seed=SEED, api_mode=2, baud=115200, truth=False)
    out = bytearray()
    for t, data in live.emu.inbound:
        out += ref.advance(t)
        ref.write(data, t)
    out += ref.advance(live.emu.now_us)
    assert len(live.received) > 1000
    assert bytes(out[: len(live.received)]) == live.received


def test_live_frames_equal_the_fast_capture_until_the_gateways_differ(
    live: LiveSession, fast_capture: FastRun
) -> None:
    """Frames on the live pty equal those of `emulate --fast` for the same seed.

    The two runs differ only in what their gateway wrote: the live test asked AT questions at
    once and sent beacons at wall-clock instants, the fast run's stand-in gateway sends its
    beacons at exact simulated instants. AT answers draw from their own random stream and only
    add 0x88 frames, so the node traffic (every non-0x88 frame) must be identical in content
    and order until the first beacon either gateway wrote reaches the coordinator. After that
    the nodes' clocks are set by beacons written at instants that differ by real-time
    scheduling, so their timestamps may differ by a millisecond.
    """
    cap = read_capture(fast_capture.path)
    fast_tx = [r.mono_ns // 1000 for r in cap.records if r.direction == "tx"]
    live_tx = [
        t
        for t, data in live.emu.inbound
        if any(isinstance(f, X.TransmitRequest) for f in X.FrameDecoder(2).feed(data))
    ]
    t_cut = min(fast_tx[0], live_tx[0])

    def node_frames(chunks: list[tuple[int, bytes]], until_us: int) -> list[X.Frame]:
        dec = X.FrameDecoder(2)
        return [
            f
            for t, c in chunks
            if t <= until_us
            for f in dec.feed(c)
            if not isinstance(f, X.AtCommandResponse)
        ]

    fast = node_frames(
        [(r.mono_ns // 1000, r.data) for r in cap.records if r.direction == "rx"], t_cut
    )
    ref = Emulator(live.params, seed=SEED, api_mode=2, baud=115200, truth=False)
    chunks: list[tuple[int, bytes]] = []
    for t, data in live.emu.inbound:
        chunks += ref.advance_chunks(t)
        ref.write(data, t)
    chunks += ref.advance_chunks(t_cut + 100_000)
    # The live run's 0x88 answers sit in the UART queue ahead of some node frames and delay
    # them by a few ms, so take its frames a little past the cut and compare the prefix.
    live_frames = node_frames(chunks, t_cut + 100_000)
    assert len(fast) >= 8  # 0x8A, four 0x95 joins, NodeStatus and first reports
    assert live_frames[: len(fast)] == fast
