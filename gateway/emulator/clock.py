"""A node's clock: the ATmega328P's `millis()` driven by a ceramic resonator.

`local_us(t)` is the node's local time in microseconds at true time `t` (gateway microseconds):
the node booted at `boot_us`, so millis() starts there, and runs fast or slow by `rate_ppm`
(a ceramic resonator is off by tenths of a percent, i.e. thousands of ppm). `millis(t)` floors
it to integer milliseconds, as the firmware sees it. Jitter (the main loop's latency between an
event and the moment the firmware notices it) is drawn by `loop_delay_us`.

Warm-up drift (off unless `warm_ppm` is set): a ceramic resonator's frequency moves with its
temperature (Murata's CERALOCK catalogue: about 1e-5 per degree C, +/-0.2 % over -20..+80 C),
and a powered board warms by some degrees after switch-on. The rate then moves from
`rate_ppm` towards `rate_ppm + warm_ppm` exponentially with time constant `warm_tau_us`:
rate(d) = rate_ppm + warm_ppm (1 - exp(-d / tau)) at d microseconds after boot, so
local(d) = d (1 + rate) + warm (d - tau (1 - exp(-d / tau))) (ppm scaled by 1e-6), which is
strictly increasing; `true_us_at_local_ms` inverts it by Newton's method. With warm_ppm = 0
both are the linear formulas, to the bit.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass


@dataclass(slots=True)
class NodeClock:
    boot_us: int
    rate_ppm: float
    jitter_us: int
    warm_ppm: float = 0.0  # rate change once the board has warmed up (ppm)
    warm_tau_us: float = 600e6  # warm-up time constant

    def local_us(self, t_us: float) -> float:
        if self.warm_ppm == 0.0 or t_us <= self.boot_us:
            return (t_us - self.boot_us) * (1.0 + self.rate_ppm * 1e-6)
        d = t_us - self.boot_us
        tau = self.warm_tau_us
        return d * (1.0 + self.rate_ppm * 1e-6) + self.warm_ppm * 1e-6 * (
            d - tau * -math.expm1(-d / tau)
        )

    def millis(self, t_us: int) -> int:
        return max(0, int(self.local_us(t_us) // 1000)) & 0xFFFFFFFF

    def true_us_at_local_ms(self, local_ms: float) -> float:
        """The true time (us) at which the local clock reads `local_ms`."""
        linear = self.boot_us + local_ms * 1000.0 / (1.0 + self.rate_ppm * 1e-6)
        if self.warm_ppm == 0.0 or local_ms <= 0.0:
            return linear
        target = local_ms * 1000.0
        tau = self.warm_tau_us
        d = linear - self.boot_us
        for _ in range(8):
            e = math.exp(-d / tau)
            f = d * (1.0 + self.rate_ppm * 1e-6) + self.warm_ppm * 1e-6 * (d - tau * (1.0 - e))
            step = (f - target) / (1.0 + self.rate_ppm * 1e-6 + self.warm_ppm * 1e-6 * (1.0 - e))
            d -= step
            if abs(step) < 1e-6:
                break
        return self.boot_us + d

    def loop_delay_us(self, rng: random.Random) -> int:
        return rng.randint(0, self.jitter_us) if self.jitter_us > 0 else 0
