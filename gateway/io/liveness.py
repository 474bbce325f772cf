"""Whether the live gateway's data path makes progress: what health's "degraded" and the
systemd watchdog read.

The service tells a `Liveness` three things: a chunk was handed over by the serial reader
thread (`handed`, any thread), a chunk was processed on the loop with how many frames it held
(`processed`), and the loop's timer ticked (`ticked`). From them:

- `progressing()`, asked on the loop each time the service would send WATCHDOG=1: True when
  the loop ticked since the previous answer and, if chunks were handed since then, at least
  one more was processed. A loop that still runs its timer but no longer gets chunks through
  the pipeline (a callback that fails every time, a backlog that only grows) stops feeding
  the watchdog, and systemd restarts the service after WatchdogSec; a stalled loop never
  asks. A silent port is not a stall: with nothing handed, ticking is progress.
- `silence(now, port_open)`: the reason health says "degraded", or None. The port closed, or
  open with no frame decoded for more than `silence_s`. The service sets `silence_s` to
  SILENCE_PERIODS sync periods: the coordinator answers every beacon with a Transmit Status
  frame (and broadcast beacons go out each period whether or not a node is known), so a
  working coordinator is never silent that long. In unicast mode with no node known nothing
  is sent, and such a quiet network reads "degraded" too, with the same reason.

It reads no clock: times are the service's gateway time (seconds), passed in.
"""

from __future__ import annotations

__all__ = ["SILENCE_PERIODS", "Liveness"]

SILENCE_PERIODS = 3.0  # sync periods without a frame before health says "degraded"


class Liveness:
    """Progress counters of the data path; see the module docstring."""

    def __init__(self, silence_s: float) -> None:
        self.silence_s = silence_s
        self._handed = 0  # chunks the reader thread gave the loop (only it writes this)
        self._processed = 0
        self._ticks = 0
        self._last_frame: float | None = None
        self._since_start: float | None = None  # first tick: silence counts from here
        self._seen = (0, 0, 0)  # (handed, processed, ticks) at the previous progressing()

    def handed(self) -> None:
        self._handed += 1

    def processed(self, now: float, frames: int) -> None:
        self._processed += 1
        if frames:
            self._last_frame = now

    def ticked(self, now: float) -> None:
        self._ticks += 1
        if self._since_start is None:
            self._since_start = now

    def progressing(self) -> bool:
        handed, processed, ticks = self._handed, self._processed, self._ticks
        seen_handed, seen_processed, seen_ticks = self._seen
        self._seen = (handed, processed, ticks)
        waiting = handed > processed and handed > seen_handed
        return ticks > seen_ticks and (not waiting or processed > seen_processed)

    def silence(self, now: float, port_open: bool) -> str | None:
        if not port_open:
            return "the serial port is closed"
        since = self._last_frame if self._last_frame is not None else self._since_start
        if since is None or now - since <= self.silence_s:
            return None
        what = "no frame" if self._last_frame is None else "no frame since the last one"
        return (
            f"{what} from the coordinator for {now - since:.1f} s while the port is open "
            f"(more than {self.silence_s:g} s)"
        )
