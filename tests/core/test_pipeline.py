"""The pipeline on real frame bytes, and `wmsn-gateway replay` on real capture files."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import pytest

from gateway.cli import main
from gateway.core.events import NodeJoined, PayloadRejected, SendFrame, StatusReceived
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.core.registry import Registry
from gateway.io.capture import CaptureWriter
from protocol.messages import NodeStatus, SyncBeacon, decode, encode
from protocol.xbee import FrameDecoder, ReceivePacket, TransmitRequest, encode_frame

from .traffic import feed, make_traffic, steps

ADDR = 0x0013A20040000001


def test_bad_payload_is_counted_and_never_raises() -> None:
    p = Pipeline()
    frames = FrameDecoder(2).feed(encode_frame(ReceivePacket(ADDR, 0x1001, 1, b"\x01\x01\x05")))
    (ev,) = p.feed_received(1.0, frames[0])
    assert isinstance(ev, PayloadRejected) and "72 bytes" in ev.error
    assert p.stats.payload_errors == 1


def test_new_node_gets_an_immediate_unicast_beacon_live_but_not_in_replay() -> None:
    status = NodeStatus(1, 0, 0, 1, 0, 900, 700, 1, 1)
    frame = ReceivePacket(ADDR, 0x1001, 1, encode(status))
    live = Pipeline(PipelineConfig.for_mode("fine"))
    joined, beacon, got = live.feed_received(2.0, frame)
    assert isinstance(joined, NodeJoined) and isinstance(got, StatusReceived)
    assert isinstance(beacon, SendFrame) and isinstance(beacon.frame, TransmitRequest)
    assert beacon.frame.dest64 == ADDR
    b = decode(beacon.frame.data)
    assert isinstance(b, SyncBeacon) and b.node_id == 1 and b.gateway_time_ms == 2000
    replay = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False))
    assert [type(e) for e in replay.feed_received(2.0, frame)] == [NodeJoined, StatusReceived]
    assert replay.registry.nodes[1].status == status


def _write_capture(path: Path) -> None:
    tr = make_traffic(duration_s=30.0, loss=0.05, dup=0.02, seed=5)
    with CaptureWriter(path, {"api_mode": 2}) as w:
        for t, direction, frame in tr.items:
            ns = round(t * 1e9)
            w.write(direction, encode_frame(frame, 2), ns, ns)  # type: ignore[arg-type]


def test_replay_writes_identical_group_lines_across_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cap = tmp_path / "run.wcap"
    _write_capture(cap)
    outs = []
    for k in range(2):
        out = tmp_path / f"groups{k}.jsonl"
        assert (
            main(["replay", str(cap), "--groups", str(out), "--out", str(tmp_path / "p.jsonl")])
            == 0
        )
        outs.append(out.read_bytes())
    assert outs[0] == outs[1] and outs[0]
    first = json.loads(outs[0].splitlines()[0])
    assert list(first)[:6] == ["type", "robot", "index", "t", "t_u_ms", "late"]
    assert first["type"] == "group" and {"node", "t_claimed", "t_est"} <= set(first["views"][0])
    assert "replayed" in capsys.readouterr().out


def test_replay_reports_damage_and_replays_the_intact_records(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cap = tmp_path / "run.wcap"
    _write_capture(cap)
    blob = bytearray(cap.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    cap.write_bytes(bytes(blob))
    out = tmp_path / "g.jsonl"
    assert main(["replay", str(cap), "--groups", str(out), "--sync", "coarse"]) == 0
    err = capsys.readouterr().err
    assert "damaged at byte" in err and "replaying the intact records" in err
    assert len(out.read_bytes().splitlines()) > 40


def test_replay_of_a_missing_file_is_a_user_error(tmp_path: Path) -> None:
    assert main(["replay", str(tmp_path / "nope.wcap")]) == 2


def test_kept_active_node_set_is_what_the_registry_says(monkeypatch: pytest.MonkeyPatch) -> None:
    # The nodes a group waits for are kept between timer ticks (Pipeline._active); on lossy
    # traffic, where nodes fall out of the window and come back, every call must give what
    # the registry gives for that instant.
    original = Pipeline._expected
    calls = hits = 0
    dropped = False
    last: frozenset[int] = frozenset()

    def checked(self: Pipeline, now: float) -> frozenset[int]:
        nonlocal calls, hits, dropped, last
        before = self._active
        got = original(self, now)
        window = self.config.active_within_s
        settled = self._first_report is not None and now - self._first_report >= window
        assert got == (self.registry.active(now, window) if settled else frozenset())
        hits += before is not None and self._active is before
        dropped |= bool(last - got)
        last = got
        calls += 1
        return got

    monkeypatch.setattr(Pipeline, "_expected", checked)
    tr = make_traffic(n_nodes=4, duration_s=60.0, loss=0.4, seed=3)
    p = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False))
    feed(p, tr)
    assert calls > 100 and 0 < hits < calls and dropped


def test_registry_active_equals_its_definition_on_a_random_history() -> None:
    # Registry.active reads a per-node number kept by note_report (not the records); after
    # every step of a seeded history of messages, reports (SYNCED or not), and forgotten
    # nodes, it must name exactly the nodes whose last report was SYNCED and recent.
    rng = random.Random(5100)
    reg = Registry()
    t = 0.0
    seen = set()
    for _ in range(4000):
        t += rng.uniform(0.0, 0.4)
        node = rng.randrange(1, 12)
        step = rng.random()
        if step < 0.05:
            reg.forget(node)
        else:
            reg.note(node, ADDR + node, 0x1000 + node, t)
            if step < 0.9:
                reg.note_report(node, t, rng.random() < 0.8)
        now = t + rng.choice([0.0, 1.0, 3.0])
        within = rng.choice([0.5, 3.0, math.inf])
        want = {
            r.node_id
            for r in reg.nodes.values()
            if r.last_report_synced
            and r.last_report_time is not None
            and now - r.last_report_time <= within
        }
        got = reg.active(now, within)
        assert got == want
        seen.add(len(got))
    assert len(seen) > 5  # small and large active sets were both checked


@pytest.mark.parametrize("seed", [3, 8])
def test_the_kept_active_set_is_the_registrys_at_every_moment(seed: int) -> None:
    # The pipeline keeps the set of nodes a group waits for from one report to the next
    # (a report adds or removes only its own node); at every moment of lossy, reordered
    # traffic it must be what the registry says from scratch.
    tr = make_traffic(n_nodes=5, duration_s=90.0, loss=0.3, reorder_ms=40.0, seed=seed)
    p = Pipeline(PipelineConfig.for_mode("fine"))
    window = p.config.active_within_s
    sizes = set()
    for t in steps(p, tr):
        got = p._expected(t)  # (a later moment would be kept and drop the set at t's report)
        if p._first_report is not None and t - p._first_report >= window:
            assert got == p.registry.active(t, window), t
            sizes.add(len(got))
    assert len(sizes) >= 2  # sets of several sizes were compared
