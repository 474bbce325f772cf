"""The streaming XBee API frame decoder: any chunking of a byte stream in, typed frames out.

Streaming decoder: operations, guarantees, plan
-----------------------------------------------
``FrameDecoder.feed(chunk)`` takes any chunking of the byte stream (one byte at a time up to
whole files; escapes may be split across chunks) and returns the frames completed by it.
It never raises. A bad candidate (checksum error, impossible length 0 or > max_frame_length,
frame cut short by a new delimiter) is dropped and counted, and decoding resumes so the next
good frame is not lost. Every byte fed is accounted for exactly once::

    stats.bytes == stats.frame_bytes + stats.discarded_bytes + decoder.buffered

where ``frame_bytes`` are the wire bytes (escapes included) of frames returned.

Goal: fast on the good path, O(n) in the worst case, with n the number of bytes fed and a
constant that depends neither on the input nor on ``max_frame_length``.

AP=2 plan. An unescaped 0x7E only ever starts a frame, so each chunk is cut into segments at
0x7E with one ``bytes.split``. The good path takes a segment that holds exactly one whole,
canonically escaped frame: four ``bytes.replace`` unescape it, a length comparison proves the
escapes were canonical, ``zlib.adler32`` sums it, a generated parser per type unpacks it with
one ``struct.Struct``. Any other segment goes to the careful path, which unescapes it
incrementally (``find`` of 0x7D, slices, one step per escape, never per byte) into an
accumulator of at most LEN + 3 bytes, across chunks if need be; it ends when LEN + 3 bytes
are in (a frame: check and emit) or at the next 0x7E (truncated: drop); bytes after a
complete frame up to the next 0x7E are discarded. Each byte fed is touched by a constant
number of C-level operations (at most twice: good path tried, then careful path), so the
total is O(n), whatever the input.

AP=1 plan. 0x7E may appear inside a frame, so any 0x7E is a candidate start, and after a bad
candidate at offset s decoding resumes at s + 1 (a 0x7E inside the bad region may start a
good frame). The scan position only moves forward, so ``find`` passes each byte once. The
danger is the checksum: many 0x7E bytes with plausible lengths (``7E 00 7E 00 ...``) would
make every candidate sum up to max_frame_length bytes again, O(n * max_frame_length). So:
the first candidate after a good frame (the good path) sums its window with ``sum()``; once
a candidate has failed, prefix sums (``itertools.accumulate``) are extended over the
buffered bytes not yet covered and every further candidate is checked in O(1). A byte enters
at most one ``sum()`` window (a failing window is then covered by the prefix sums, a
succeeding one is consumed) and is accumulated at most once, so AP=1 is O(n) too. Waiting
for the rest of a frame costs O(1) per feed; the buffer never holds more than
max_frame_length + 3 bytes plus the last chunk.

Not measured: the worst case of AP=1 with prefix sums over very large chunks (memory is
one Python int per buffered byte while resynchronising). Benchmarks: bench/bench_xbee.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import accumulate
from zlib import adler32

from protocol.xbee.codec import (
    _ADLER_MAX,
    _ESCAPE_XOR,
    _FRAMED_PARSERS,
    _PARSERS,
    ESCAPE,
    START_DELIMITER,
)
from protocol.xbee.frames import Frame, FrameError, UnknownFrame

__all__ = ["DecoderStats", "FrameDecoder"]


@dataclass(slots=True)
class DecoderStats:
    """Counters of a FrameDecoder; ``bytes == frame_bytes + discarded_bytes + buffered``."""

    frames: int = 0  # frames returned (parse errors included, as UnknownFrame)
    bytes: int = 0  # bytes fed
    frame_bytes: int = 0  # wire bytes (delimiter, length, escapes, checksum) of frames returned
    checksum_errors: int = 0
    discarded_bytes: int = 0  # garbage and the bytes of every dropped candidate
    oversize_frames: int = 0  # declared length > max_frame_length
    empty_frames: int = 0  # declared length 0
    truncated_frames: int = 0  # AP=2: cut short by the next 0x7E
    parse_errors: int = 0  # checksum fine, data did not fit the type; returned as UnknownFrame


class FrameDecoder:
    """Streaming decoder: ``feed(chunk) -> list[Frame]``; see the module docstring.

    ``max_frame_length`` bounds the declared length (frame-data bytes); longer declarations are
    treated as corruption. 256 covers every Zigbee frame with the 84-byte maximum RF payload.
    """

    __slots__ = (
        "_acc",
        "_buf",
        "_dirty",
        "_esc",
        "_in_frame",
        "_max",
        "_need",
        "_ps",
        "_ps_start",
        "_wire",
        "api_mode",
        "stats",
    )

    def __init__(self, api_mode: int = 2, max_frame_length: int = 256) -> None:
        if api_mode not in (1, 2):
            raise ValueError(f"api_mode must be 1 or 2, got {api_mode!r}")
        if not 1 <= max_frame_length <= 0xFFFF:
            raise ValueError(f"max_frame_length must be in 1..65535, got {max_frame_length!r}")
        self.api_mode = api_mode
        self._max = max_frame_length
        self.stats = DecoderStats()
        # AP=2: the segment after a 0x7E, unescaped so far (length, frame data, checksum).
        self._in_frame = False
        self._acc = bytearray()
        self._esc = False  # the segment's last wire byte so far was an escape 0x7D
        self._need = -1  # LEN + 3 once the length is known
        self._wire = 0  # wire bytes of the segment so far, delimiter included
        # AP=1: unconsumed bytes, starting at the next candidate 0x7E (or empty).
        self._buf = bytearray()
        # AP=1 prefix sums after a failed candidate: _ps[i] = sum(_buf[_ps_start:_ps_start+i]).
        self._ps: list[int] = []
        self._ps_start = 0
        self._dirty = False  # a candidate failed its checksum: check with prefix sums

    @property
    def buffered(self) -> int:
        """Wire bytes held for a frame not complete yet."""
        if self.api_mode == 2:
            return self._wire if self._in_frame else 0
        return len(self._buf)

    def feed(self, data: bytes) -> list[Frame]:
        """Frames completed by ``data`` (any chunk of the stream). Never raises."""
        if not data:
            return []
        self.stats.bytes += len(data)
        if self.api_mode == 2:
            return self._feed_escaped(bytes(data))
        return self._feed_plain(data)

    def _emit(self, out: list[Frame], body: bytes | bytearray, wire: int) -> None:
        """Parse checked frame data; a known type that does not fit becomes an UnknownFrame."""
        stats = self.stats
        stats.frames += 1
        stats.frame_bytes += wire
        data = bytes(body)
        parse = _PARSERS.get(data[0])
        if parse is None:
            out.append(UnknownFrame(data[0], data[1:]))
            return
        try:
            out.append(parse(data))
        except FrameError:  # wrong size for the type; field ranges cannot fail after unpack
            stats.parse_errors += 1
            out.append(UnknownFrame(data[0], data[1:]))

    # AP=2 ---------------------------------------------------------------------------------

    def _take(self, data: bytes, pos: int, end: int, want: int) -> int:
        """Unescape up to ``want`` bytes of data[pos:end] (no 0x7E in it) into the segment.

        Returns the new position; one step per escape sequence, slices in between.
        """
        acc = self._acc
        if self._esc and pos < end and want > 0:
            acc.append(data[pos] ^ _ESCAPE_XOR)
            self._esc = False
            pos += 1
            want -= 1
        while want > 0 and pos < end:
            stop = pos + want
            if stop > end:
                stop = end
            k = data.find(ESCAPE, pos, stop)
            if k < 0:
                acc += data[pos:stop]
                want -= stop - pos
                pos = stop
                break
            acc += data[pos:k]
            want -= k - pos
            if k + 1 >= end:  # the escaped byte is in the next chunk
                self._esc = True
                pos = end
                break
            acc.append(data[k + 1] ^ _ESCAPE_XOR)
            want -= 1
            pos = k + 2
        return pos

    def _feed_escaped(self, data: bytes) -> list[Frame]:
        out: list[Frame] = []
        stats = self.stats
        n = len(data)
        pos = self._segment(data, 0, out) if self._in_frame else 0
        start = data.find(START_DELIMITER, pos)
        if start < 0:
            stats.discarded_bytes += n - pos
        else:
            stats.discarded_bytes += start - pos
            self._segments(data, start, out)
        return out

    def _segments(self, data: bytes, start: int, out: list[Frame]) -> None:
        """Every segment from the 0x7E at ``data[start]`` to the end of the chunk.

        One ``split`` cuts the chunk into segments. The good path: a segment that holds
        exactly one whole frame, canonically escaped, is checked and parsed right here. Any
        other (incomplete at the end of the chunk, a non-canonical escape, a bad or impossible
        length, bytes after the checksum) goes to the careful path, ``_segment``.
        """
        limit = self._max
        parsers = _FRAMED_PARSERS
        stats = self.stats
        frames = frame_bytes = checksum_errors = discarded = parse_errors = 0
        at = start  # offset of the current segment's 0x7E
        for seg in data[start + 1 :].split(b"\x7e"):
            end = at + 1 + len(seg)  # the next 0x7E, or n
            if 0x7D in seg:
                # Unescape with four C-level replaces. Each removes one byte per escape it
                # undoes and none creates a 0x7D (``7D 5D`` goes last), so every 0x7D started
                # a canonical escape exactly when the length fell by the number of 0x7D (and
                # surely when no 0x7D is left).
                plain = (
                    seg.replace(b"\x7d\x33", b"\x13")
                    .replace(b"\x7d\x31", b"\x11")
                    .replace(b"\x7d\x5e", b"\x7e")
                    .replace(b"\x7d\x5d", b"\x7d")
                )
                canonical = 0x7D not in plain or len(plain) == len(seg) - seg.count(0x7D)
            else:
                plain = seg
                canonical = True
            length = len(plain) - 3
            if canonical and 0 < length <= limit and ((plain[0] << 8) | plain[1]) == length:
                total = adler32(plain) - 1 if length < _ADLER_MAX else sum(plain)
                if (total - (length >> 8) - (length & 0xFF)) & 0xFF == 0xFF:
                    frames += 1
                    frame_bytes += end - at
                    parse = parsers.get(plain[2])
                    if parse is None:
                        out.append(UnknownFrame(plain[2], plain[3:-1]))
                    else:
                        try:
                            out.append(parse(plain))
                        except FrameError:
                            parse_errors += 1
                            out.append(UnknownFrame(plain[2], plain[3:-1]))
                else:
                    checksum_errors += 1
                    discarded += end - at
            else:
                # Careful path; what it leaves of the segment (after a frame, or after a
                # dropped length) is garbage up to the next 0x7E. At the end of the chunk it
                # may keep the segment pending instead (then pos == n).
                pos = self._segment(data, at, out)
                discarded += end - pos
            at = end
        stats.frames += frames
        stats.frame_bytes += frame_bytes
        stats.checksum_errors += checksum_errors
        stats.discarded_bytes += discarded
        stats.parse_errors += parse_errors

    def _segment(self, data: bytes, pos: int, out: list[Frame]) -> int:
        """The careful path: one segment, incrementally, across chunks if need be.

        Starts a segment when ``data[pos]`` is a 0x7E (else continues the pending one). Returns
        where the segment (or this chunk) ended; a completed frame ends the segment and the
        bytes after it, up to the next 0x7E, are left to the caller to discard.
        """
        stats = self.stats
        n = len(data)
        if not self._in_frame:
            self._in_frame = True
            self._acc.clear()
            self._esc = False
            self._need = -1
            self._wire = 1
            pos += 1
        end = data.find(START_DELIMITER, pos)
        if end < 0:
            end = n
        if self._need < 0:
            new = self._take(data, pos, end, 2 - len(self._acc))
            self._wire += new - pos
            pos = new
            if len(self._acc) < 2:
                if end < n:  # a new delimiter before the length was complete
                    stats.truncated_frames += 1
                    self._drop_segment()
                return pos
            length = (self._acc[0] << 8) | self._acc[1]
            if length == 0 or length > self._max:
                if length == 0:
                    stats.empty_frames += 1
                else:
                    stats.oversize_frames += 1
                self._drop_segment()
                return pos
            self._need = length + 3
        new = self._take(data, pos, end, self._need - len(self._acc))
        self._wire += new - pos
        pos = new
        acc = self._acc
        if len(acc) == self._need:
            self._in_frame = False
            body = acc[2:-1]
            if (sum(body) + acc[-1]) & 0xFF == 0xFF:
                self._emit(out, body, self._wire)
            else:
                stats.checksum_errors += 1
                stats.discarded_bytes += self._wire
        elif end < n:
            stats.truncated_frames += 1
            self._drop_segment()
        return pos

    def _drop_segment(self) -> None:
        self.stats.discarded_bytes += self._wire
        self._in_frame = False

    # AP=1 ---------------------------------------------------------------------------------

    def _feed_plain(self, data: bytes) -> list[Frame]:
        out: list[Frame] = []
        stats = self.stats
        buf = self._buf
        if buf:
            buf += data
            view: bytes | bytearray = buf
        else:
            view = data  # nothing pending: scan the chunk itself, copy only a leftover tail
        n = len(view)
        pos = 0
        limit = self._max
        while True:
            start = view.find(START_DELIMITER, pos)
            if start < 0:
                stats.discarded_bytes += n - pos
                pos = n
                break
            stats.discarded_bytes += start - pos
            pos = start
            if n - start < 3:
                break
            length = (view[start + 1] << 8) | view[start + 2]
            if length == 0 or length > limit:
                if length == 0:
                    stats.empty_frames += 1
                else:
                    stats.oversize_frames += 1
                stats.discarded_bytes += 1  # rescan from the byte after the bad 0x7E
                pos = start + 1
                continue
            end = start + length + 4
            if end > n:
                break
            if self._dirty:
                ok = self._window_sum(view, start + 3, end) == 0xFF
            elif length < _ADLER_MAX:
                ok = (adler32(view[start + 3 : end]) - 1) & 0xFF == 0xFF
            else:
                ok = (sum(view[start + 3 : end]) & 0xFF) == 0xFF
            if ok:
                self._emit(out, view[start + 3 : end - 1], length + 4)
                pos = end
                if self._dirty and self._ps_start + len(self._ps) - 1 <= end:
                    # Past every byte the prefix sums cover: back to the good path.
                    self._dirty = False
                    self._ps = []
            else:
                stats.checksum_errors += 1
                stats.discarded_bytes += 1
                pos = start + 1
                self._dirty = True
        # Keep the unconsumed tail; move the prefix sums' origin with it.
        if view is buf:
            del buf[:pos]  # CPython deletes from the front of a bytearray in O(1)
        else:
            buf[:] = view[pos:]
        if self._ps:
            self._ps_start -= pos
            self._trim_prefix(0)
        return out

    def _window_sum(self, view: bytes | bytearray, lo: int, hi: int) -> int:
        """sum(view[lo:hi]) & 0xFF from prefix sums, extending them over new bytes first.

        Candidates only move forward, so ``lo`` never goes below the prefix sums' origin and
        each byte is accumulated once.
        """
        ps = self._ps
        if not ps or self._ps_start + len(ps) - 1 < lo:
            ps.clear()
            ps.append(0)
            self._ps_start = lo
        covered = self._ps_start + len(ps) - 1
        if covered < hi:
            it = accumulate(view[covered:hi], initial=ps[-1])
            next(it)
            ps.extend(it)
        base = self._ps_start
        total = (ps[hi - base] - ps[lo - base]) & 0xFF
        self._trim_prefix(lo)
        return total

    def _trim_prefix(self, lo: int) -> None:
        """Forget prefix sums before ``lo`` once they are most of the list: amortised O(1)."""
        ps = self._ps
        dead = lo - self._ps_start
        if dead >= len(ps):
            self._ps = []
        elif dead > 64 and dead > len(ps) // 2:
            del ps[:dead]
            self._ps_start = lo
