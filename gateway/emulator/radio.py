"""The radio between the nodes and the coordinator: loss, bursts, MAC retries, latency.

Each node has a `Link` to the coordinator (the mesh is folded into its parameters: hops add
latency). A unicast goes out as up to 1 + `mac_retries` attempts. An attempt is lost with the
link's current loss probability; links follow a Gilbert-Elliott model (a good state with loss
`loss` and a bad state, interference bursts, with loss `burst_loss`; the bad state lasts
`burst_mean_ms` on average and takes `burst_fraction` of the time), because independent
per-attempt loss is almost always hidden by the retries while real interference (the paper's
neighbouring Wi-Fi) loses whole packets. A link starts as a chain that has long been running
would: bad with probability `burst_fraction`, for an exponential residual time with that
state's mean (both states are memoryless); so a boot NodeStatus is no likelier to meet a burst
than any later packet. An attempt that arrives may have its acknowledgement lost (`ack_loss`):
the sender retries and the packet is delivered twice. Delivery latency is
`latency_ms` per hop plus an exponential jitter of mean `jitter_ms`, and with probability
`reorder_prob` a route-repair delay of up to `reorder_ms`, so packets from different nodes, or
successive packets of one node, can arrive out of order.

Outages (off unless `outage_fraction` > 0): a second, slow Gilbert-Elliott layer for
interference that lasts seconds rather than a packet's retries, such as a neighbouring
room's Wi-Fi carrying a bulk transfer on an overlapping channel (the paper's explanation of
its room-2 losses). While it is on, every attempt has the burst loss `burst_loss`; a retry
100 us later meets the same outage, so a beacon sent into one is lost whole, and an outage
longer than the beacon period loses several beacons in a row. Its state is drawn from the
link's own `outage_rng`, so switching it on shifts no other random stream.

Everything else is drawn from the `random.Random` given, so one seed gives one history.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

AIR_RATE_BPS = 250_000  # IEEE 802.15.4 at 2.4 GHz
MAC_OVERHEAD_BYTES = 31  # PHY + MAC + NWK + APS headers of a Zigbee data frame (approx.)
ACK_US = 352  # turnaround + ACK frame
BACKOFF_US = (320, 2240)  # CSMA-CA random backoff range for a retry


@dataclass(slots=True)
class Link:
    loss: float = 0.02
    burst_loss: float = 0.95
    burst_fraction: float = 0.0
    burst_mean_ms: float = 400.0
    ack_loss: float = 0.02
    mac_retries: int = 3
    hops: int = 1
    latency_ms: float = 2.0
    jitter_ms: float = 2.0
    reorder_prob: float = 0.0
    reorder_ms: float = 80.0
    _started: bool = False  # the burst state is drawn at the first attempt, from the link's rng
    _bad: bool = False
    _state_until_us: int = 0
    offline: list[tuple[int, int]] = field(default_factory=list)  # (from_us, to_us) drop-outs
    outage_fraction: float = 0.0  # share of time in a long interference outage
    outage_mean_ms: float = 10_000.0
    outage_rng: random.Random | None = None
    _outage_on: bool = False
    _outage_until_us: int = -1

    def is_offline(self, t_us: int) -> bool:
        return any(a <= t_us < b for a, b in self.offline)

    def in_outage(self, t_us: int) -> bool:
        """Whether the slow interference layer is on at `t_us` (False when it is off)."""
        if self.outage_fraction <= 0.0 or self.outage_rng is None:
            return False
        r = self.outage_rng
        if self._outage_until_us < 0:  # stationary start, like the burst layer
            self._outage_on = r.random() < self.outage_fraction
            self._outage_until_us = self._outage_sojourn_us()
        while t_us >= self._outage_until_us:
            self._outage_on = not self._outage_on
            self._outage_until_us += self._outage_sojourn_us()
        return self._outage_on

    def _outage_sojourn_us(self) -> int:
        assert self.outage_rng is not None
        mean_ms = self.outage_mean_ms
        if not self._outage_on:
            mean_ms *= (1.0 - self.outage_fraction) / self.outage_fraction
        return max(1, int(self.outage_rng.expovariate(1.0 / (mean_ms * 1000.0))))

    def _loss_at(self, t_us: int, rng: random.Random) -> float:
        if self.in_outage(t_us):
            return self.burst_loss
        if self.burst_fraction <= 0.0:
            return self.loss
        if self.burst_fraction >= 1.0:
            return self.burst_loss
        if not self._started:  # the state at time 0, drawn from the stationary distribution
            self._started = True
            self._bad = rng.random() < self.burst_fraction
            self._state_until_us = self._sojourn_us(rng)
        while t_us >= self._state_until_us:
            self._bad = not self._bad
            self._state_until_us += self._sojourn_us(rng)
        return self.burst_loss if self._bad else self.loss

    def _sojourn_us(self, rng: random.Random) -> int:
        """A time in the current state: bursts last `burst_mean_ms` on average, good spells so
        long that the bad state takes `burst_fraction` of the time."""
        mean_ms = self.burst_mean_ms
        if not self._bad:
            mean_ms *= (1.0 - self.burst_fraction) / self.burst_fraction
        return max(1, int(rng.expovariate(1.0 / (mean_ms * 1000.0))))


@dataclass(frozen=True, slots=True)
class Outcome:
    """What one unicast did: delivery times (0, 1 or 2 of them), retries used, and when done."""

    deliveries: tuple[int, ...]
    retries: int
    done_us: int
    success: bool


def airtime_us(payload_bytes: int) -> int:
    return (payload_bytes + MAC_OVERHEAD_BYTES) * 8 * 1_000_000 // AIR_RATE_BPS


def unicast(link: Link, start_us: int, payload_bytes: int, rng: random.Random) -> Outcome:
    """Simulate one acknowledged unicast starting at `start_us`."""
    t = start_us
    deliveries: list[int] = []
    air = airtime_us(payload_bytes) * link.hops
    for attempt in range(link.mac_retries + 1):
        if attempt:
            t += rng.randint(*BACKOFF_US)
        t += air
        if link.is_offline(t) or rng.random() < link._loss_at(t, rng):
            t += ACK_US
            continue
        delay = int(
            link.latency_ms * 1000 * link.hops + rng.expovariate(1.0) * link.jitter_ms * 1000
        )
        if link.reorder_prob > 0.0 and rng.random() < link.reorder_prob:
            delay += rng.randint(0, int(link.reorder_ms * 1000))
        deliveries.append(t + delay)
        t += ACK_US
        if attempt < link.mac_retries and rng.random() < link.ack_loss:
            continue  # the ACK was lost: the sender tries again and delivers a duplicate
        return Outcome(tuple(deliveries), attempt, t + delay, True)
    return Outcome(tuple(deliveries), link.mac_retries, t, False)  # no ACK ever came back
