"""The Gilbert-Elliott links start where a long-running chain would be, not in a burst."""

from __future__ import annotations

import math
import random
import statistics

import pytest

from gateway.emulator import radio
from gateway.emulator.fast import run_fast
from gateway.emulator.scenarios import build, scenario
from protocol import messages as M
from protocol import xbee as X

LINKS = 4000


def _bursty_link() -> radio.Link:
    return radio.Link(loss=0.0, burst_loss=1.0, burst_fraction=0.3, burst_mean_ms=600.0)


def _bad_at(link: radio.Link, t_us: int, rng: random.Random) -> bool:
    return link._loss_at(t_us, rng) == link.burst_loss


def test_the_share_of_links_starting_in_a_burst_is_the_burst_fraction() -> None:
    bad = sum(_bad_at(_bursty_link(), 0, random.Random(f"link:{i}")) for i in range(LINKS))
    sd = math.sqrt(0.3 * 0.7 / LINKS)  # 0.0072
    assert bad / LINKS == pytest.approx(0.3, abs=3 * sd)


@pytest.mark.parametrize("t_ms", [300, 1000, 5000])
def test_the_share_in_a_burst_stays_the_burst_fraction_at_any_first_attempt(t_ms: int) -> None:
    # A node's first packet (its boot NodeStatus) goes out 0.3-1.6 s after the link exists;
    # a chain that started in a burst would put far more than 30 % of them in one.
    t_us = t_ms * 1000
    bad = sum(_bad_at(_bursty_link(), t_us, random.Random(f"t:{i}")) for i in range(LINKS))
    assert bad / LINKS == pytest.approx(0.3, abs=3 * math.sqrt(0.3 * 0.7 / LINKS))


def test_a_first_burst_lasts_the_bursts_mean_and_a_first_good_spell_the_good_mean() -> None:
    left: dict[bool, list[float]] = {True: [], False: []}
    for i in range(LINKS):
        link = _bursty_link()
        bad = _bad_at(link, 0, random.Random(f"left:{i}"))
        left[bad].append(link._state_until_us / 1000.0)
    # memoryless states: the residual time is exponential with the state's own mean
    good_mean = 600.0 * 0.7 / 0.3
    for state, mean in ((True, 600.0), (False, good_mean)):
        times = left[state]
        assert statistics.fmean(times) == pytest.approx(mean, rel=3 / math.sqrt(len(times)))


def test_the_first_state_is_drawn_from_the_links_own_rng() -> None:
    firsts = [_bad_at(_bursty_link(), 0, random.Random(f"seed:{i}")) for i in range(64)]
    again = [_bad_at(_bursty_link(), 0, random.Random(f"seed:{i}")) for i in range(64)]
    assert firsts == again and any(firsts) and not all(firsts)


def test_no_bursts_and_only_bursts_are_plain_loss() -> None:
    rng = random.Random(0)
    assert radio.Link(loss=0.1, burst_fraction=0.0)._loss_at(0, rng) == 0.1
    always = radio.Link(loss=0.1, burst_loss=0.9, burst_fraction=1.0)
    assert [always._loss_at(t, rng) for t in (0, 10**6, 10**9)] == [0.9, 0.9, 0.9]


class _Rx:
    def __init__(self) -> None:
        self.chunks: list[bytes] = []

    def write(
        self, direction: str, data: bytes, mono_ns: int | None = None, wall_ns: int | None = None
    ) -> None:
        if direction == "rx":
            self.chunks.append(data)


def test_boot_node_status_arrives_as_often_as_the_links_stationary_loss_allows() -> None:
    # 100 seeds x 4 nodes of paper-room1: a boot NodeStatus (seq 0) is lost when its 1 +
    # mac_retries attempts all fail; expected from each link's own burst_fraction and losses.
    p = scenario("paper-room1")
    arrived = 0
    expected = variance = 0.0
    nodes = 0
    for seed in range(100):
        rx = _Rx()
        run_fast(p, seed, 2.5, capture=rx)
        boot: set[int] = set()
        dec = X.FrameDecoder(2)
        for chunk in rx.chunks:
            for f in dec.feed(chunk):
                if isinstance(f, X.ReceivePacket):
                    m = M.decode(f.data)
                    if isinstance(m, M.NodeStatus) and m.seq == 0:
                        boot.add(m.node_id)
        arrived += len(boot)
        for link in build(p, seed).up_links.values():
            k = link.mac_retries + 1
            f_bad = link.burst_fraction
            q = 1.0 - (f_bad * link.burst_loss**k + (1.0 - f_bad) * link.loss**k)
            expected += q
            variance += q * (1.0 - q)
            nodes += 1
    assert nodes == 400
    # 0.752 against 0.760 expected (sd 0.021); links that all started in a burst gave 0.695
    assert arrived / nodes > 0.5
    assert arrived / nodes == pytest.approx(expected / nodes, abs=2.5 * math.sqrt(variance) / nodes)
