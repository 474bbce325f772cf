"""Replay of a capture without tick records runs the live service's timer (gateway/io/replay.py)."""

from __future__ import annotations

from core.traffic import make_traffic

from gateway.core.events import GroupClosed
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.io.capture import CaptureRecord
from gateway.io.replay import LIVE_TICK_S, CaptureFeeder
from protocol.xbee import encode_frame


def _records(loss: float) -> list[CaptureRecord]:
    tr = make_traffic(duration_s=60.0, loss=loss, seed=3)
    out = []
    for t, direction, frame in tr.items:
        ns = round(t * 1e9)
        out.append(CaptureRecord(direction, ns, ns, encode_frame(frame, 2)))  # type: ignore[arg-type]
    return out


def _groups(records: list[CaptureRecord], recorded_ticks: bool) -> list[GroupClosed]:
    feeder = CaptureFeeder(
        Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False)), 2, recorded_ticks
    )
    return [e for e in feeder.replay(records) if isinstance(e, GroupClosed)]


def test_groups_close_on_the_live_timer_between_records() -> None:
    records = _records(loss=0.2)
    times_ms = {int(r.mono_ns / 1e6) for r in records}  # the clustering's watermark is in ms
    groups = _groups(records, recorded_ticks=False)
    closed_ms = [round(g.group.closed_at * 1000) for g in groups]
    between = [t for t in closed_ms if t not in times_ms]
    # Lost reports are given up on the schedule before the next record: when due (the timer
    # wakes at Pipeline.next_timer), else at a tick of the periodic timer.
    assert len(between) > len(groups) // 4
    tick_ms = round(LIVE_TICK_S * 1000)
    assert any(t % tick_ms != 0 for t in between)


def test_the_timer_changes_when_groups_close_not_what_they_hold() -> None:
    records = _records(loss=0.2)
    timed = _groups(records, recorded_ticks=False)
    # The old behaviour: a tick at each record only (as if recorded there), groups closing when
    # the next record comes.
    at_records = [x for r in records for x in (CaptureRecord("tick", r.mono_ns, r.mono_ns, b""), r)]
    late = _groups(at_records, recorded_ticks=True)

    def contents(gs: list[GroupClosed]) -> dict[tuple[int, int, int], object]:
        return {(g.group.index, g.group.signature, g.group.revision): g.group.views for g in gs}

    assert contents(timed) == contents(late)
    assert sum(g.group.closed_at for g in timed) < sum(g.group.closed_at for g in late)
