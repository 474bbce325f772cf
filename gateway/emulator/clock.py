"""A node's clock: the ATmega328P's `millis()` driven by a ceramic resonator.

`local_us(t)` is the node's local time in microseconds at true time `t` (gateway microseconds):
the node booted at `boot_us`, so millis() starts there, and runs fast or slow by `rate_ppm`
(a ceramic resonator is off by tenths of a percent, i.e. thousands of ppm). `millis(t)` floors
it to integer milliseconds, as the firmware sees it. Jitter (the main loop's latency between an
event and the moment the firmware notices it) is drawn by `loop_delay_us`.
"""

from __future__ import annotations

import random
from dataclasses import dataclass


@dataclass(slots=True)
class NodeClock:
    boot_us: int
    rate_ppm: float
    jitter_us: int

    def local_us(self, t_us: int) -> float:
        return (t_us - self.boot_us) * (1.0 + self.rate_ppm * 1e-6)

    def millis(self, t_us: int) -> int:
        return max(0, int(self.local_us(t_us) // 1000)) & 0xFFFFFFFF

    def true_us_at_local_ms(self, local_ms: float) -> float:
        """The true time (us) at which the local clock reads `local_ms`."""
        return self.boot_us + local_ms * 1000.0 / (1.0 + self.rate_ppm * 1e-6)

    def loop_delay_us(self, rng: random.Random) -> int:
        return rng.randint(0, self.jitter_us) if self.jitter_us > 0 else 0
