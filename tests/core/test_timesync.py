"""Clock models, beacon schedule and claimed-timestamp inversion (SPEC.md section 5)."""

from __future__ import annotations

import math
import random
import statistics

import pytest

from gateway.core.events import GroupClosed
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.core.timesync import ClockFit, ClockModel, TimeSync, TimesyncConfig, unwrap_u32
from protocol import layout as L
from protocol.messages import DetectionReport, KeyFrame, SyncBeacon, decode
from protocol.xbee import TransmitStatus

from .traffic import feed, make_traffic, steps


def test_unwrap_u32_picks_the_value_nearest_the_reference() -> None:
    assert unwrap_u32(5, (1 << 32) - 10) == (1 << 32) + 5
    assert unwrap_u32((1 << 32) - 3, 4) == -3
    assert unwrap_u32(1234, 1000) == 1234


def test_clock_model_recovers_offset_and_rate_exactly_on_a_line() -> None:
    m = ClockModel(TimesyncConfig())
    for i in range(6):
        local = 10_000 + 5000 * i
        m.add_pair(local, 2_000_000.0 + local * 1.003, i, 0.0)
    fit = m.fit()
    assert fit is not None and fit.n == 6 and fit.outliers == 0
    assert fit.slope == pytest.approx(1.003, abs=1e-12)
    assert fit.at(40_000) == pytest.approx(2_000_000.0 + 40_000 * 1.003, abs=1e-6)


def test_clock_model_drops_an_outlier_pair() -> None:
    m = ClockModel(TimesyncConfig())
    for i in range(6):
        local = 5000 * i
        late = 20.0 if i == 3 else 0.0  # one beacon delayed by MAC retries
        m.add_pair(local, 1000.0 + local * 0.998 + late, i, 0.0)
    fit = m.fit()
    assert fit is not None and fit.outliers == 1 and fit.n == 5
    assert fit.slope == pytest.approx(0.998, abs=1e-12)


def test_clock_model_restarts_when_a_pair_is_far_off_the_line() -> None:
    m = ClockModel(TimesyncConfig())
    for i in range(4):
        m.add_pair(5000 * i, 5000.0 * i, i, 0.0)
    m.add_pair(20_000, 20_000.0 + 500.0, 9, 0.0)  # gateway restarted its epoch
    assert m.resets == 1 and len(m.pairs) == 1


def test_scheduler_sends_spaced_unicast_rounds_with_fine_flags_and_slots() -> None:
    ts = TimeSync(TimesyncConfig(mode="fine"))
    nodes = [(3, 0x0013A20000000003, 0x1003), (1, 0x0013A20000000001, 0x1001)]
    first = ts.due_beacons(100.0, nodes)
    assert [decode(f.data).node_id for f in first] == [1]  # type: ignore[union-attr]
    second = ts.due_beacons(100.02, nodes)
    assert len(second) == 1 and second[0].dest64 == 0x0013A20000000003
    b1, b3 = (decode(f.data) for f in (*first, *second))
    assert isinstance(b1, SyncBeacon) and isinstance(b3, SyncBeacon)
    assert b1.beacon_seq == b3.beacon_seq == 1
    assert b1.flags == b3.flags == L.SB_FLAG_FINE | L.SB_FLAG_LATENCY
    assert (b1.slot_offset_ms, b3.slot_offset_ms) == (0, 100)
    assert b1.gateway_time_ms == 100_000 and b3.gateway_time_ms == 100_020
    assert ts.due_beacons(104.99, nodes) == []
    third = ts.due_beacons(105.0, nodes)
    assert decode(third[0].data).beacon_seq == 2  # type: ignore[union-attr]
    assert [f.frame_id for f in (*first, *second, *third)] == [1, 2, 3]


def test_coarse_broadcast_beacon_has_no_flags_and_derived_slot() -> None:
    ts = TimeSync(TimesyncConfig(mode="coarse", broadcast=True))
    (frame,) = ts.due_beacons(7.0, [])
    b = decode(frame.data)
    assert frame.dest64 == 0xFFFF and isinstance(b, SyncBeacon)
    assert (b.node_id, b.flags, b.slot_offset_ms, b.latency_us) == (255, 0, 0xFFFF, 0)


def test_transmit_status_times_the_beacon_round_trip() -> None:
    ts = TimeSync(TimesyncConfig())
    (frame,) = ts.due_beacons(10.0, [(2, 0x0013A20000000002, 0x1002)])
    beacon = decode(frame.data)
    assert isinstance(beacon, SyncBeacon)
    rec = ts.on_beacon_sent(10.0, frame, beacon)
    assert ts.on_transmit_status(10.0125, TransmitStatus(frame.frame_id, 0x1002, 0, 0, 0))
    assert ts.on_transmit_status(10.02, TransmitStatus(frame.frame_id, 0x1002, 0, 0, 0)) is None
    assert ts.stats.statuses_matched == 1 and ts.stats.statuses_unmatched == 1
    got = ts._beacons[(2, beacon.beacon_seq)]
    assert got.rtt_ms == pytest.approx(12.5)
    # the latency is write -> node's stamp: both UART transfers, the forward radio hop and
    # the node's mean receive latency
    radio = 12.5 - rec.uart_tx_ms - 11 * 10_000 / 115200 - 0.35
    assert ts.latency_estimate_ms(got) == pytest.approx(
        rec.uart_tx_ms + radio + rec.uart_node_ms + ts.config.node_rx_ms
    )


def test_a_broadcast_status_times_the_next_broadcast_latency() -> None:
    ts = TimeSync(TimesyncConfig(mode="fine", broadcast=True))
    (frame,) = ts.due_beacons(10.0, [])
    first = decode(frame.data)
    assert isinstance(first, SyncBeacon) and first.node_id == L.SB_NODE_BROADCAST
    rec = ts.on_beacon_sent(10.0, frame, first)
    # the broadcast's 0x8B: 7.5 ms after the write, no retries
    assert ts.on_transmit_status(10.0075, TransmitStatus(frame.frame_id, 0xFFFD, 0, 0, 0))
    radio = 7.5 - rec.uart_tx_ms - 11 * 10_000 / 115200 - ts.config.ack_return_ms
    (frame2,) = ts.due_beacons(15.0, [])
    second = decode(frame2.data)
    assert isinstance(second, SyncBeacon) and second.beacon_seq == 2
    # both beacons' latency is UART + radio + node UART + node receive latency; only the
    # radio hop changed: from the prior to the broadcast's measured one
    change_us = second.latency_us - first.latency_us
    assert change_us == pytest.approx(1000 * (radio - ts.config.radio_one_way_ms), abs=1)
    assert ts.latency_estimate_ms(ts._beacons[(255, 1)]) == pytest.approx(
        rec.uart_tx_ms + radio + rec.uart_node_ms + ts.config.node_rx_ms
    )
    assert ts.sizes()["nodes"] == 0  # a broadcast is nobody's node


def _errors(fine_nodes: bool, gateway: str, warmup_s: float) -> list[float]:
    tr = make_traffic(fine=fine_nodes, duration_s=60.0, n_nodes=4)
    p = Pipeline(PipelineConfig.for_mode(gateway, generate_beacons=False))  # type: ignore[arg-type]
    views = {
        (v.node_id, v.index): v
        for e in feed(p, tr)
        if isinstance(e, GroupClosed)
        for v in e.group.views
    }
    t0 = min(v.t_claimed for v in views.values())
    return sorted(
        abs(v.t_est - tr.truth[k]) * 1000.0
        for k, v in views.items()
        if v.t_claimed - t0 >= warmup_s
    )


def test_fine_mode_estimates_true_instants_within_a_millisecond_after_warmup() -> None:
    errs = _errors(True, "fine", warmup_s=10.0)
    assert statistics.mean(errs) <= 1.0
    assert errs[int(0.99 * len(errs))] <= 5.0


def test_fine_gateway_corrects_coarse_nodes_that_coarse_gateway_leaves_off() -> None:
    coarse = _errors(False, "coarse", warmup_s=10.0)
    fine = _errors(False, "fine", warmup_s=10.0)
    assert statistics.mean(coarse) > 5.0  # latency and drift left in the claims
    assert statistics.mean(fine) <= 1.0


@pytest.mark.parametrize("loss", [0.0, 0.3])
def test_kept_estimators_give_what_a_fresh_computation_gives(loss: float) -> None:
    # What an estimate works from (the fit, the mappings by local time) is kept per node
    # until its inputs change (_NodeSync.estimator). A minute of traffic (losses, duplicates,
    # reordering) goes in frame by frame; after each frame, estimates for random nodes and
    # claimed times (seeded) made with what is kept must equal ones made from scratch, so
    # kept estimators are asked at every kind of moment, not only where reports ask.
    rng = random.Random(1214)
    tr = make_traffic(fine=True, duration_s=60.0, n_nodes=4, loss=loss, dup=loss, reorder_ms=50)
    p = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False))
    ts = p.timesync
    hits = compared = 0
    for t in steps(p, tr):
        now_ms = int(t * 1000.0)
        for _ in range(3):
            node = rng.randrange(1, 5)
            claimed = (now_ms - rng.randrange(0, 3000)) % (1 << 32)
            interp = rng.random() < 0.5
            ns = ts._nodes.get(node)
            hit = ns is not None and ns.estimator is not None
            got = ts.estimate(node, claimed, now_ms, interpolated=interp)
            if ns is None or ns.estimator is None:
                continue
            kept, ns.estimator = ns.estimator, None
            assert got == ts.estimate(node, claimed, now_ms, interpolated=interp)
            ns.estimator = kept
            hits += hit
            compared += 1
    assert compared > 500 and 0 < hits < compared  # kept and freshly made ones were compared


def _reference_fit(pairs: list[tuple[int, float, int]], cfg: TimesyncConfig) -> ClockFit:
    """ClockModel.fit as first written: every leave-one-out line fitted, no shortcut."""

    def line(pts: list[tuple[int, float, int]]) -> ClockFit:
        n = len(pts)
        lm = sum([p[0] for p in pts]) / n
        gm = sum([p[1] for p in pts]) / n
        dl = [p[0] - lm for p in pts]
        sxx = sum([d**2 for d in dl])
        if n < 2 or sxx <= 0:
            return ClockFit(lm, gm, 1.0, n, 0.5, 0.0, 0)
        gs = [p[1] for p in pts]
        slope = sum([d * (g - gm) for d, g in zip(dl, gs, strict=True)]) / sxx
        ss = sum([(g - gm - slope * d) ** 2 for d, g in zip(dl, gs, strict=True)])
        jitter = math.sqrt(ss / (n - 2)) if n > 2 else 0.5
        return ClockFit(lm, gm, slope, n, max(jitter, 0.3), sxx, 0)

    pts = list(pairs)
    fit, outliers = line(pts), 0
    while len(pts) >= 4:
        worst, worst_res, worst_fit = -1, 0.0, fit
        for i in range(len(pts)):
            f = line(pts[:i] + pts[i + 1 :])
            res = abs(pts[i][1] - f.at(pts[i][0]))
            if res > max(cfg.outlier_ms, 5.0 * f.jitter_ms) and res > worst_res:
                worst, worst_res, worst_fit = i, res, f
        if worst < 0:
            break
        del pts[worst]
        outliers += 1
        fit = worst_fit
    return ClockFit(fit.l0, fit.g0, fit.slope, fit.n, fit.jitter_ms, fit.sxx, outliers)


def test_clock_fit_equals_the_plain_leave_one_out_on_random_pairs() -> None:
    # The fit tries the line through the others only for pairs that may be outliers
    # (_maybe_far); on random windows (jitter, late beacons near and far above the 2 ms
    # limit, repeated and clustered local times, large time bases) it must equal, float
    # for float, the fit that tries every pair.
    rng = random.Random(14)
    cfg = TimesyncConfig()
    outliers = 0
    for _ in range(1500):
        base_l = rng.choice([0, 10_000, 2**31, 4_000_000_000])
        base_g = rng.choice([0.0, 3.6e6, 1.7e12])
        rate = 1.0 + rng.uniform(-100e-6, 100e-6)
        m = ClockModel(cfg)
        for k in range(rng.randrange(1, 13)):
            local = base_l + rng.choice([5000 * k, 5000 * k + rng.randrange(3), 0])
            late = rng.choice([0.0, 0.0, 0.0, rng.uniform(0.0, 4.0), rng.uniform(1.8, 2.2)])
            m.add_pair(local % (1 << 32), base_g + local * rate + rng.gauss(0, 0.3) + late, k, 0.0)
        fit = m.fit()
        assert fit == _reference_fit(list(m.pairs), cfg)
        outliers += fit is not None and fit.outliers > 0
    assert outliers > 50  # windows with outliers were among them


def test_a_restarted_node_drops_its_cached_mappings() -> None:
    # A first report (FIRST, seq 0) clears the node's mappings; one that names no beacon yet
    # adds none back, so the next estimate has no mapping to use, whatever was cached.
    tr = make_traffic(fine=True, duration_s=20.0, n_nodes=2)
    p = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False))
    feed(p, tr)
    ts, node = p.timesync, 1
    now_ms = int(max(t for t, _, _ in tr.items) * 1000.0)
    assert ts.estimate(node, now_ms - 700, now_ms).known_beacon  # cached from here on
    first = DetectionReport(
        node_id=node,
        seq=0,
        beacon_seq=0,
        beacon_local_ms=0,
        flags=L.DR_FLAG_FIRST,
        key_frames=(KeyFrame(now_ms - 700), KeyFrame(now_ms - 200)),
    )
    ts.observe_report(first, now_ms / 1000.0)
    assert not ts.estimate(node, now_ms - 700, now_ms).known_beacon


def test_estimate_reads_the_fit_as_clock_fit_does() -> None:
    """`estimate` keeps the numbers it reads of a fit of two pairs or more with its estimator;
    the instant and sigma must be ClockFit.at and ClockFit.sigma_ms (quantisation floor) of
    the node's local reading, bit for bit, on random claimed times (fixed seed)."""
    p = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False))
    for _ in steps(p, make_traffic(duration_s=40.0, loss=0.1, seed=9)):
        pass
    ts = p.timesync
    rng = random.Random(9)
    checked = 0
    for node_id, ns in ts._nodes.items():
        est = ts._estimator(ns, node_id)
        fit = est.fit
        assert fit is not None and fit.n >= 2 and est.terms is not None
        now_ms = int(ts._nodes[node_id].last_beacon_sent_ms or 0) + 2000
        for _ in range(50):
            claimed = now_ms - rng.randrange(0, 8000)
            interp = rng.random() < 0.5
            got = ts.estimate(node_id, claimed % (1 << 32), now_ms, interpolated=interp)
            i = len(est.maps) - 1
            while i > 0 and not est.clocks[i - 1] < claimed:
                i -= 1
            local, g, rate, _, _ = est.maps[i]
            l_node = local + (claimed - g) / rate - (0.5 if interp else 0.0)
            floor = ts.config.quantisation_ms / math.sqrt(12.0)
            assert got.t_est_ms == fit.at(l_node)
            assert got.sigma_ms == fit.sigma_ms(l_node, floor)
            assert type(got).__name__ == "Estimate" and got.known_beacon
            checked += 1
    assert checked >= 200


class _UplinkAfresh(TimeSync):
    """TimeSync that works out every uplink point from scratch (no kept basis)."""

    def _uplink_point(self, ns, r, rec, rx_ms):  # type: ignore[no-untyped-def]
        ns.uplink_basis = None
        super()._uplink_point(ns, r, rec, rx_ms)


@pytest.mark.parametrize("seed", range(4))
def test_kept_uplink_basis_gives_the_points_worked_out_afresh(seed: int) -> None:
    """`_uplink_point` keeps what it works from under one beacon (record, mapping, the clock
    model's unwrap reference); on random traffic (lost, duplicated, reordered reports, new
    beacons and pairs, fixed seeds) every node's uplink points must be the ones worked out
    from scratch each time."""
    tr = make_traffic(duration_s=40.0, loss=0.15, dup=0.05, reorder_ms=300.0, seed=seed)
    kept = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False))
    afresh = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False))
    afresh.timesync = _UplinkAfresh(afresh.config.timesync)
    points = 0
    for _ in zip(steps(kept, tr), steps(afresh, tr), strict=True):
        for node_id, ns in kept.timesync._nodes.items():
            assert list(ns.uplink) == list(afresh.timesync._nodes[node_id].uplink)
            points += len(ns.uplink)
    assert points > 1000
