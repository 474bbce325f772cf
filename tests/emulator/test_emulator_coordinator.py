"""The emulated XBee coordinator, in process: 0x8A, 0x8B statuses against the link, 0x95, ND, AO.

Each test writes real API frames (built with `protocol`) into the Emulator at chosen simulated
instants and decodes what its serial port outputs, like a gateway would.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import pytest

from gateway.emulator.engine import Emulator
from gateway.emulator.scenarios import scenario
from protocol import messages as M
from protocol import xbee as X

CLEAN: dict[str, Any] = {
    "loss": (0.0, 0.0),
    "burst_fraction": (0.0, 0.0),
    "ack_loss": 0.0,
    "reorder_prob": 0.0,
}


def _emu(seed: int = 3, api_mode: int = 2, ao: int = 0, **over: Any) -> Emulator:
    return Emulator(scenario("paper-room1", **over), seed=seed, api_mode=api_mode, ao=ao)


def _run(
    emu: Emulator, writes: Sequence[tuple[int, X.Frame]], until_us: int
) -> list[tuple[int, X.Frame]]:
    """Write each frame at its instant; the frames the port outputs up to until_us, timed."""
    chunks: list[tuple[int, bytes]] = []
    for t, frame in sorted(writes, key=lambda w: w[0]):
        chunks += emu.advance_chunks(t)
        emu.write(X.encode_frame(frame, emu.coordinator.api_mode), t)
    chunks += emu.advance_chunks(until_us)
    dec = X.FrameDecoder(emu.coordinator.api_mode)
    return [(t, f) for t, c in chunks for f in dec.feed(c)]


def _beacon(node_id: int, seq: int, t_us: int) -> bytes:
    return M.encode(M.SyncBeacon(beacon_seq=seq, gateway_time_ms=t_us // 1000, node_id=node_id))


def _sync(rf: bytes) -> M.SyncBeacon:
    beacon = M.decode(rf)
    assert isinstance(beacon, M.SyncBeacon)
    return beacon


def _beacons_to_all(
    emu: Emulator, t0: int, rounds: int, period: int
) -> list[tuple[int, X.TransmitRequest]]:
    out: list[tuple[int, X.TransmitRequest]] = []
    fid = 0
    for r in range(rounds):
        for node_id, rt in sorted(emu.nodes.items()):
            fid += 1
            t = t0 + r * period + node_id * 2000
            out.append(
                (t, X.TransmitRequest(fid, rt.cfg.address64, 0xFFFE, 0, 0, _beacon(node_id, r, t)))
            )
    return out


def _record_beacons(emu: Emulator) -> dict[int, list[int]]:
    """Per node id, the beacon_seq of every beacon its firmware parsed."""
    got: dict[int, list[int]] = {i: [] for i in emu.nodes}
    for node_id, rt in emu.nodes.items():
        assert rt.node is not None
        original = rt.node.beacon_parsed

        def parsed(rf: bytes, node_id: int = node_id, original: Any = original) -> None:
            beacon = M.decode(rf)
            assert isinstance(beacon, M.SyncBeacon)
            got[node_id].append(beacon.beacon_seq)
            original(rf)

        rt.node.beacon_parsed = parsed  # type: ignore[method-assign]
    return got


def test_modem_status_coordinator_started_comes_first() -> None:
    out = _run(_emu(), [], 100_000)
    assert out[0][1] == X.ModemStatus(0x06)


def test_clean_link_every_0x10_gets_one_success_0x8b_and_the_node_gets_the_beacon() -> None:
    emu = _emu(**CLEAN)
    got = _record_beacons(emu)
    writes = _beacons_to_all(emu, 2_000_000, 3, 1_000_000)
    out = _run(emu, writes, 6_000_000)
    status = {f.frame_id: f for _, f in out if isinstance(f, X.TransmitStatus)}
    assert sorted(status) == [w.frame_id for _, w in writes]
    for _, w in writes:
        s = status[w.frame_id]
        assert (s.delivery_status, s.retries) == (X.DeliveryStatus.SUCCESS, 0)
        assert s.dest16 == emu.nodes[_sync(w.data).node_id].cfg.address16
    assert got == {i: [0, 1, 2] for i in emu.nodes}


def test_a_dead_link_gives_network_ack_failure_after_all_retries() -> None:
    emu = _emu(**CLEAN)
    dead = emu.nodes[2]
    dead.down_link.offline.append((0, 10**12))
    got = _record_beacons(emu)
    writes = _beacons_to_all(emu, 2_000_000, 2, 1_000_000)
    out = _run(emu, writes, 5_000_000)
    for _, f in out:
        if isinstance(f, X.TransmitStatus):
            node = next(w for _, w in writes if w.frame_id == f.frame_id)
            if node.dest64 == dead.cfg.address64:
                assert f.delivery_status == X.DeliveryStatus.NETWORK_ACK_FAILURE
                assert f.retries == dead.down_link.mac_retries
            else:
                assert f.delivery_status == X.DeliveryStatus.SUCCESS
    assert got[2] == []
    assert got[1] == [0, 1]


def test_on_a_lossy_link_status_matches_what_the_radio_did() -> None:
    emu = _emu(seed=11, **{**CLEAN, "loss": (0.6, 0.6), "ack_loss": 0.2})
    got = _record_beacons(emu)
    writes = _beacons_to_all(emu, 2_000_000, 25, 400_000)
    out = _run(emu, writes, 14_000_000)
    status = {f.frame_id: f for _, f in out if isinstance(f, X.TransmitStatus)}
    assert len(status) == len(writes)
    outcomes = {"ok": 0, "failed": 0, "duplicated": 0}
    for _, w in writes:
        m = _sync(w.data)
        s = status[w.frame_id]
        copies = got[m.node_id].count(m.beacon_seq)
        if s.delivery_status == X.DeliveryStatus.SUCCESS:
            assert copies >= 1  # an acknowledged 0x10 was delivered, twice if an ACK was lost
            outcomes["duplicated" if copies > 1 else "ok"] += 1
        else:
            assert s.delivery_status == X.DeliveryStatus.NETWORK_ACK_FAILURE
            assert s.retries == emu.nodes[m.node_id].down_link.mac_retries
            outcomes["failed"] += 1
    assert all(outcomes.values()), outcomes  # the seed exercises every case


def test_unknown_address_too_large_payload_broadcast_and_frame_id_zero() -> None:
    emu = _emu(**CLEAN)
    node = emu.nodes[1].cfg.address64
    writes: list[tuple[int, X.Frame]] = [
        (2_000_000, X.TransmitRequest(1, 0x0013A200DEADBEEF, 0xFFFE, 0, 0, b"\x02" * 24)),
        (2_100_000, X.TransmitRequest(2, node, 0xFFFE, 0, 0, bytes(85))),
        (2_200_000, X.TransmitRequest(3, X.BROADCAST64, 0xFFFE, 0, 0, _beacon(255, 9, 2_200_000))),
        (2_300_000, X.TransmitRequest(0, node, 0xFFFE, 0, 0, _beacon(1, 10, 2_300_000))),
    ]
    got = _record_beacons(emu)
    out = _run(emu, writes, 4_000_000)
    status = [(f.frame_id, f.delivery_status) for _, f in out if isinstance(f, X.TransmitStatus)]
    assert sorted(status) == [
        (1, X.DeliveryStatus.ADDRESS_NOT_FOUND),
        (2, X.DeliveryStatus.PAYLOAD_TOO_LARGE),
        (3, X.DeliveryStatus.SUCCESS),
    ]
    assert all(9 in seqs for seqs in got.values())  # the broadcast reached every node
    assert 10 in got[1]  # frame id 0: delivered, no status


def test_0x95_when_a_late_node_joins_and_nd_lists_only_joined_nodes() -> None:
    emu = _emu(late_joiners=1, late_join_s=5.0)
    late = max(emu.nodes.values(), key=lambda rt: rt.cfg.join_us)
    assert late.cfg.join_us > 5_000_000
    out = _run(
        emu,
        [(3_000_000, X.AtCommand(1, b"ND")), (late.cfg.join_us + 100_000, X.AtCommand(2, b"ND"))],
        late.cfg.join_us + 1_500_000,
    )
    joins = [(t, f.src64) for t, f in out if isinstance(f, X.NodeIdentification)]
    assert [a for _, a in joins].count(late.cfg.address64) == 1
    t_join = next(t for t, a in joins if a == late.cfg.address64)
    assert late.cfg.join_us <= t_join < late.cfg.join_us + 10_000

    def nd(fid: int) -> set[int]:
        return {
            int.from_bytes(f.data[2:10], "big")
            for _, f in out
            if isinstance(f, X.AtCommandResponse) and f.frame_id == fid
        }

    assert nd(1) == {rt.cfg.address64 for rt in emu.nodes.values()} - {late.cfg.address64}
    assert nd(2) == {rt.cfg.address64 for rt in emu.nodes.values()}


def test_ao1_gives_0x91_explicit_rx_with_the_same_rf_data_as_0x90() -> None:
    plain = [f for _, f in _run(_emu(ao=0), [], 4_000_000) if isinstance(f, X.ReceivePacket)]
    explicit = _run(_emu(ao=1), [], 4_000_000)
    rx91 = [f for _, f in explicit if isinstance(f, X.ExplicitRxIndicator)]
    assert not any(isinstance(f, X.ReceivePacket) for _, f in explicit)
    assert [(f.src64, f.data) for f in rx91] == [(f.src64, f.data) for f in plain]
    assert len(rx91) >= 4


def test_ap1_coordinator_speaks_unescaped_frames() -> None:
    out = _run(_emu(api_mode=1), [(0, X.AtCommand(1, b"AP"))], 3_000_000)
    assert X.AtCommandResponse(1, b"AP", 0, b"\x01") in [f for _, f in out]
    assert any(isinstance(f, X.ReceivePacket) for _, f in out)


def test_setting_ap_answers_in_the_old_mode_and_switches_after() -> None:
    emu = _emu(api_mode=2)
    emu.write(X.encode_frame(X.AtCommand(5, b"AP", b"\x01"), 2), 0)
    first = emu.advance(50_000)
    dec2 = X.FrameDecoder(2)
    assert X.AtCommandResponse(5, b"AP", 0) in list(dec2.feed(first))
    emu.write(X.encode_frame(X.AtCommand(6, b"AP"), 1), 60_000)
    later = list(X.FrameDecoder(1).feed(emu.advance(3_000_000)))
    assert X.AtCommandResponse(6, b"AP", 0, b"\x01") in later


def test_invalid_and_read_only_at_commands_get_error_statuses() -> None:
    out = _run(
        _emu(),
        [
            (0, X.AtCommand(1, b"ZZ")),
            (1000, X.AtCommand(2, b"SH", b"\x00\x00\x00\x01")),
            (2000, X.AtCommand(3, b"CH", b"\x05")),
        ],
        200_000,
    )
    got = {f.frame_id: f.status for _, f in out if isinstance(f, X.AtCommandResponse)}
    assert got == {
        1: X.AtStatus.INVALID_COMMAND,
        2: X.AtStatus.ERROR,
        3: X.AtStatus.INVALID_PARAMETER,
    }


def _explicit(fid: int, dest64: int, dest16: int, cluster: int, profile: int, data: bytes) -> bytes:
    """A 0x11 Explicit Addressing Command Frame, AP=2 framing, built byte by byte from Digi's
    layout (independently of protocol.xbee.ExplicitAddressingCommand, which the coordinator
    decodes it with)."""
    body = (
        bytes([0x11, fid])
        + dest64.to_bytes(8, "big")
        + dest16.to_bytes(2, "big")
        + bytes([0x00, 0x00])
        + cluster.to_bytes(2, "big")
        + profile.to_bytes(2, "big")
        + bytes([0x00, 0x00])
        + data
    )
    return b"\x7e" + X.escape(len(body).to_bytes(2, "big") + body + bytes([X.checksum(body)]))


@pytest.mark.parametrize("dest64", [0x0013A20040B0C0DE, 0x0000000000000000])
@pytest.mark.parametrize("dest16", [0x0000, 0xFFFE])
def test_zdo_node_descriptor_request_to_itself_describes_a_coordinator(
    dest64: int, dest16: int
) -> None:
    # Its own address or Digi's "the coordinator" (64-bit zero), with 16-bit 0 or 0xFFFE
    emu = _emu()
    emu.write(_explicit(9, dest64, dest16, 0x0002, 0x0000, b"\x09\x00\x00"), 0)
    out = list(X.FrameDecoder(2).feed(emu.advance(100_000)))
    assert X.TransmitStatus(9, 0x0000, 0, X.DeliveryStatus.SUCCESS, 0) in out
    (rsp,) = [f for f in out if isinstance(f, X.ExplicitRxIndicator)]
    assert (rsp.src64, rsp.cluster_id, rsp.profile_id) == (0x0013A20040B0C0DE, 0x8002, 0)
    assert rsp.data[:4] == b"\x09\x00\x00\x00"  # transaction 9, success, NWK address 0x0000
    assert rsp.data[4] & 0x07 == 0  # logical type: coordinator
    assert int.from_bytes(rsp.data[7:9], "little") == 0x101E  # Digi


def test_explicit_addressing_data_reaches_the_node_like_a_0x10() -> None:
    emu = _emu(**CLEAN)
    got = _record_beacons(emu)
    rt = emu.nodes[3]
    emu.advance(2_000_000)
    emu.write(_explicit(4, rt.cfg.address64, 0xFFFE, 0x0011, 0xC105, _beacon(3, 77, 2_000_000)))
    out = list(X.FrameDecoder(2).feed(emu.advance(2_500_000)))
    status = [f for f in out if isinstance(f, X.TransmitStatus)]
    assert [(s.frame_id, s.delivery_status) for s in status] == [(4, X.DeliveryStatus.SUCCESS)]
    assert got[3] == [77]


def _reports(out: list[tuple[int, X.Frame]]) -> list[tuple[int, int, M.Message]]:
    """(time, src64, message) of every 0x90 on the port."""
    return [(t, f.src64, M.decode(f.data)) for t, f in out if isinstance(f, X.ReceivePacket)]


def test_a_node_that_drops_out_goes_silent_is_left_out_of_nd_and_comes_back() -> None:
    emu = _emu(**{**CLEAN, "dropouts": 1, "dropout_s": (4.0, 8.0)})
    gone = next(rt for rt in emu.nodes.values() if rt.up_link.offline)
    out = _run(emu, [(6_000_000, X.AtCommand(1, b"ND"))], 12_000_000)
    times = [t for t, src, _ in _reports(out) if src == gone.cfg.address64]
    assert any(t < 4_000_000 for t in times) and any(t > 8_000_000 for t in times)
    assert not any(4_100_000 <= t < 8_000_000 for t in times)
    nd = {
        int.from_bytes(f.data[2:10], "big")
        for _, f in out
        if isinstance(f, X.AtCommandResponse) and f.frame_id == 1
    }
    assert nd == {rt.cfg.address64 for rt in emu.nodes.values()} - {gone.cfg.address64}


def test_route_repair_delays_reorder_a_nodes_reports_and_lost_acks_duplicate_them() -> None:
    emu = _emu(**{**CLEAN, "reorder_prob": 0.5, "reorder_ms": 1500.0, "ack_loss": 0.2})
    out = _run(emu, [], 40_000_000)
    by_node: dict[int, list[int]] = {}
    for _, _, m in _reports(out):
        if isinstance(m, M.DetectionReport):
            by_node.setdefault(m.node_id, []).append(m.seq)
    assert any(seqs != sorted(seqs) for seqs in by_node.values())  # reordered
    assert any(len(seqs) != len(set(seqs)) for seqs in by_node.values())  # duplicated
