"""The one replay loop: capture records into a pipeline, in file order, with recorded times.

`CaptureFeeder` is what `wmsn-gateway replay`, bench/ and the tests use to run a capture
(gateway.io.capture) through `gateway.core.pipeline.Pipeline`: rx records through one
FrameDecoder into `feed_received`, tx records through another into `feed_sent` (that is how
the pipeline learns each beacon's send time), times from `mono_ns`. The pipeline's timer
ticks where the live service ticked when the capture recorded it (`recorded_ticks`: its tick
records); a capture without them (the emulator's, a raw dump) gets the live service's timer
instead: a tick every LIVE_TICK_S of record time, one when the pipeline's next group is due
(`Pipeline.next_timer`, as the live timer also wakes then), and one before each record, so
groups close at the instants a live gateway would close them, not only when the next record
arrives. Most of those ticks would change nothing but the clustering watermark (no group due,
nothing changed, no node near expiry: `Pipeline.idle_until`); the feeder moves the watermark
for them (`Pipeline.pass_time`) instead of running them, with the same events and the same
state after every record (tests/io/test_replay_idle_ticks.py compares it with running every
tick). It reads no clock and no file: the same records give the same events, byte for byte.

`timing_problem(capture, counters)` says, after a replay, when the capture's times cannot be
the ones the live gateway saw: most key frames claimed instants beyond the clustering window
ahead of their receive times. A raw dump (`cat /dev/ttyUSB0 > dump.bin`) has no times at all
and gets them from its byte count at the nominal baud, so an hour of traffic "arrives" in a
few seconds and its groups are not the live run's (OUT_OF_WINDOW_SHARE says how many is
most). It does not correct the times: nothing in such a file says what they were.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from gateway.core.events import Event
from gateway.core.pipeline import Pipeline
from gateway.io.capture import Capture, CaptureRecord
from protocol.xbee import FrameDecoder

__all__ = ["LIVE_TICK_S", "OUT_OF_WINDOW_SHARE", "CaptureFeeder", "timing_problem"]

LIVE_TICK_S = 0.1  # the live service's timer period (gateway/service.py)
_TICK_NS = round(LIVE_TICK_S * 1e9)
OUT_OF_WINDOW_SHARE = 0.1  # of the key frames: more were dropped as out of window, say why


class CaptureFeeder:
    """Feeds capture records into `pipeline`; see the module docstring."""

    def __init__(self, pipeline: Pipeline, api_mode: int, recorded_ticks: bool = False) -> None:
        self.pipeline = pipeline
        self.rx, self.tx = FrameDecoder(api_mode), FrameDecoder(api_mode)
        self.recorded_ticks = recorded_ticks
        self._next_tick_ns: int | None = None  # the next synthetic tick (no recorded ticks)
        self._last_tick_ns = -1  # the last synthetic tick
        self._fed_ns = -1  # the latest record time fed so far

    def _synthetic_ticks(self, until_ns: int) -> list[Event]:
        """The live timer's ticks strictly before `until_ns` since the last record, then the
        tick at `until_ns` itself. A tick before `Pipeline.idle_until` (and not before the
        latest record) would only move the clustering watermark, so it does just that
        (`Pipeline.pass_time`, which also keeps the schedule of the looks for silent nodes):
        most of the timer's ticks close nothing and change nothing else."""
        events: list[Event] = []
        nxt = self._next_tick_ns
        if nxt is None:
            nxt = (until_ns // _TICK_NS + 1) * _TICK_NS
        last = self._last_tick_ns
        pipeline = self.pipeline
        next_timer, tick = pipeline.next_timer, pipeline.tick
        idle, fed, expiry = pipeline.idle_until(), self._fed_ns, pipeline.expiry_due
        passed = None  # the latest tick skipped since the last one run (its time, s)
        due = next_timer()  # the live timer also wakes when a group is due
        due_ns = round(due * 1e9) if due is not None else None
        while True:
            if due_ns is not None and last < due_ns < min(nxt, until_ns):
                t_ns = due_ns
            elif nxt < until_ns:
                t_ns = nxt
                nxt += _TICK_NS
            else:
                break
            t = t_ns / 1e9
            if t < idle and t_ns >= fed:
                if t >= expiry:  # its look for silent nodes finds none, the next one is later
                    pipeline.pass_time(t)
                    expiry, passed = pipeline.expiry_due, None
                else:
                    passed = t  # next_timer stays as it was
            else:
                if passed is not None:
                    pipeline.pass_time(passed)
                    passed = None
                ticked = tick(t)
                if ticked:
                    events += ticked
                idle, expiry = pipeline.idle_until(), pipeline.expiry_due
                due = next_timer()
                due_ns = round(due * 1e9) if due is not None else None
            last = t_ns
        self._next_tick_ns, self._last_tick_ns = nxt, last
        t = until_ns / 1e9
        if t < idle and until_ns >= fed:
            pipeline.pass_time(t)  # the latest of the skipped ticks
        else:
            if passed is not None:
                pipeline.pass_time(passed)
            ticked = tick(t)
            if ticked:
                events += ticked
        return events

    def feed(self, rec: CaptureRecord) -> list[Event]:
        t = rec.mono_ns / 1e9
        if self.recorded_ticks:
            events = self.pipeline.tick(t) if rec.direction == "tick" else []
        else:
            events = self._synthetic_ticks(rec.mono_ns)
            self._fed_ns = max(self._fed_ns, rec.mono_ns)
        if rec.direction == "rx":
            for frame in self.rx.feed(rec.data):
                events += self.pipeline.feed_received(t, frame)
        elif rec.direction == "tx":
            for frame in self.tx.feed(rec.data):
                events += self.pipeline.feed_sent(t, frame)
        return events

    def replay(self, records: Iterable[CaptureRecord]) -> list[Event]:
        """Every event of the records and of the end of input (`finish`)."""
        events: list[Event] = []
        for rec in records:
            events += self.feed(rec)
        return events + self.pipeline.finish()


def timing_problem(capture: Capture, counters: Mapping[str, Mapping[str, int]]) -> str | None:
    """One sentence when more than OUT_OF_WINDOW_SHARE of the key frames of a replayed
    capture fell outside the clustering window (`counters`: `Pipeline.counters()`), saying
    why for a raw dump; None otherwise."""
    clustering = counters.get("clustering", {})
    dropped, seen = clustering.get("out_of_window", 0), clustering.get("key_frames", 0)
    if seen == 0 or dropped <= OUT_OF_WINDOW_SHARE * seen:
        return None
    span = capture.records[-1].mono_ns / 1e9 if capture.records else 0.0
    what = f"{dropped} of {seen} key frames claimed instants too far ahead of their receive times"
    if capture.format == "raw":
        baud = capture.meta.get("baud")
        return (
            f"{what} and were dropped: a raw dump has no receive times (they are made up from "
            f"its byte count at {baud} baud, {span:.2f} s for the whole file), so its groups "
            "are not the live gateway's; record a capture with times (`wmsn-gateway record` "
            "or `run --capture-dir`)"
        )
    return (
        f"{what} and were dropped: the capture's times ({span:.2f} s in all) do not follow "
        "the nodes' clocks, so its groups are not the ones a live gateway would form"
    )
