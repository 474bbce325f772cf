"""The one replay loop: capture records into a pipeline, in file order, with recorded times.

`CaptureFeeder` is what `wmsn-gateway replay`, bench/ and the tests use to run a capture
(gateway.io.capture) through `gateway.core.pipeline.Pipeline`: rx records through one
FrameDecoder into `feed_received`, tx records through another into `feed_sent` (that is how
the pipeline learns each beacon's send time), times from `mono_ns`. The pipeline's timer
ticks where the live service ticked when the capture recorded it (`recorded_ticks`: its tick
records); a capture without them (the emulator's, a raw dump) gets the live service's timer
instead: a tick every LIVE_TICK_S of record time, and one before each record, so groups close
at the instants a live gateway would close them, not only when the next record arrives. It
reads no clock and no file: the same records give the same events, byte for byte.
"""

from __future__ import annotations

from collections.abc import Iterable

from gateway.core.events import Event
from gateway.core.pipeline import Pipeline
from gateway.io.capture import CaptureRecord
from protocol.xbee import FrameDecoder

__all__ = ["LIVE_TICK_S", "CaptureFeeder"]

LIVE_TICK_S = 0.1  # the live service's timer period (gateway/service.py)
_TICK_NS = round(LIVE_TICK_S * 1e9)


class CaptureFeeder:
    """Feeds capture records into `pipeline`; see the module docstring."""

    def __init__(self, pipeline: Pipeline, api_mode: int, recorded_ticks: bool = False) -> None:
        self.pipeline = pipeline
        self.rx, self.tx = FrameDecoder(api_mode), FrameDecoder(api_mode)
        self.recorded_ticks = recorded_ticks
        self._next_tick_ns: int | None = None  # the next synthetic tick (no recorded ticks)

    def _synthetic_ticks(self, until_ns: int) -> list[Event]:
        """The live timer's ticks strictly before `until_ns` since the last record."""
        events: list[Event] = []
        nxt = self._next_tick_ns
        if nxt is None:
            nxt = (until_ns // _TICK_NS + 1) * _TICK_NS
        while nxt < until_ns:
            events += self.pipeline.tick(nxt / 1e9)
            nxt += _TICK_NS
        self._next_tick_ns = nxt
        return events

    def feed(self, rec: CaptureRecord) -> list[Event]:
        t = rec.mono_ns / 1e9
        if self.recorded_ticks:
            events = self.pipeline.tick(t) if rec.direction == "tick" else []
        else:
            events = self._synthetic_ticks(rec.mono_ns) + self.pipeline.tick(t)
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
