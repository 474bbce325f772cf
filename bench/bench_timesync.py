"""Time sync and clustering against the emulator's truth (docs/timesync.md).

Runs `wmsn-gateway emulate --scenario paper-room1 --fast` for coarse and fine nodes, replays
each capture in-process through the Pipeline in the matching gateway mode, matches every view
to the truth file's key frames (node, index) and prints, per mode:

  - t^u (spread of claimed timestamps within a group), mean and p99
  - |t_est - t_true|, mean and p99, over all views and after the first two sync periods
  - the true spread within groups (max - min t_true), mean and p99, and its mean after the
    first 20 s (two sync periods: before the second beacon a node has no rate)
  - clustering throughput in key frames per second, and its ratio to the decode-only baseline
    (the same capture through FrameDecoder + protocol.messages.decode, in the same process)

With `--seeds N` it runs seeds 1..N (each a different room history: clock rates, boot times,
link qualities) and adds the mean over the seeds; one seed's figures move by a few tenths
of a millisecond with the radio's bursts.

    python bench/bench_timesync.py [--duration 120] [--seed 1 | --seeds N]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gateway.core.events import GroupClosed
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.io.capture import read_capture
from protocol.messages import decode
from protocol.xbee import FrameDecoder, ReceivePacket


def emulate(workdir: Path, sync: str, duration: float, seed: int) -> tuple[Path, Path]:
    cap, truth = workdir / f"{sync}.wcap", workdir / f"{sync}.truth.jsonl"
    cmd = [sys.executable, "-m", "gateway", "emulate", "--scenario", "paper-room1", "--fast"]
    cmd += ["--duration", str(duration), "--sync", sync, "--seed", str(seed)]
    cmd += ["--capture", str(cap), "--truth", str(truth)]
    subprocess.run(cmd, check=True, capture_output=True)
    return cap, truth


def replay(cap: Path, sync: str) -> tuple[list[GroupClosed], float, int, Pipeline]:
    capture = read_capture(cap)
    p = Pipeline(PipelineConfig.for_mode(sync, generate_beacons=False))  # type: ignore[arg-type]
    rx, tx = FrameDecoder(2), FrameDecoder(2)
    out: list[GroupClosed] = []
    t0 = time.perf_counter()
    for rec in capture.records:
        t = rec.mono_ns / 1e9
        evs = p.tick(t)
        if rec.direction == "rx":
            for f in rx.feed(rec.data):
                evs += p.feed_received(t, f)
        else:
            for f in tx.feed(rec.data):
                evs += p.feed_sent(t, f)
        out += [e for e in evs if isinstance(e, GroupClosed)]
    out += [e for e in p.finish() if isinstance(e, GroupClosed)]
    return out, time.perf_counter() - t0, p.clusterer.stats.key_frames, p


def decode_only(cap: Path) -> float:
    capture = read_capture(cap)
    rx = FrameDecoder(2)
    t0 = time.perf_counter()
    for rec in capture.records:
        if rec.direction == "rx":
            for f in rx.feed(rec.data):
                if isinstance(f, ReceivePacket):
                    with contextlib.suppress(ValueError):
                        decode(f.data)
    return time.perf_counter() - t0


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


def evaluate(groups: list[GroupClosed], truth_path: Path, warmup_s: float) -> dict[str, float]:
    truth: dict[tuple[int, int], float] = {}
    for line in truth_path.read_text().splitlines():
        r = json.loads(line)
        if r.get("type") == "keyframe":
            truth[(r["node"], r["index"])] = r["t_true"]
    final: dict[tuple[int, int], object] = {}
    for e in groups:  # the last revision of each group counts
        final[(e.group.index, e.group.signature)] = e.group
    tu, spread, spread_w, err, err_w = [], [], [], [], []
    t_first = min((g.instant for g in final.values()), default=0.0)  # type: ignore[attr-defined]
    for g in final.values():
        views = [v for v in g.views if (v.node_id, v.index) in truth]  # type: ignore[attr-defined]
        if len(g.views) >= 2:  # type: ignore[attr-defined]
            tu.append(g.t_u_ms)  # type: ignore[attr-defined]
        if len(views) >= 2:
            tt = [truth[(v.node_id, v.index)] for v in views]
            spread.append((max(tt) - min(tt)) * 1000.0)
            if g.instant - t_first >= 2 * warmup_s:  # type: ignore[attr-defined]
                spread_w.append(spread[-1])
        for v in views:
            e = abs(v.t_est - truth[(v.node_id, v.index)]) * 1000.0
            err.append(e)
            if g.instant - t_first >= warmup_s:  # type: ignore[attr-defined]
                err_w.append(e)
    return {
        "groups": len(final),
        "tu_mean": statistics.fmean(tu),
        "tu_p99": pct(tu, 0.99),
        "err_mean": statistics.fmean(err),
        "err_p99": pct(err, 0.99),
        "errw_mean": statistics.fmean(err_w),
        "errw_p99": pct(err_w, 0.99),
        "spread_mean": statistics.fmean(spread),
        "spread_p99": pct(spread, 0.99),
        "spreadw_mean": statistics.fmean(spread_w),
    }


def run_seed(workdir: Path, duration: float, seed: int) -> dict[str, dict[str, float]]:
    results = {}
    for sync in ("coarse", "fine"):
        cap, truth = emulate(workdir, sync, duration, seed)
        groups, dt, kfs, _ = replay(cap, sync)
        base = decode_only(cap)
        r = evaluate(groups, truth, warmup_s=10.0)
        r["kf_per_s"] = kfs / dt
        r["vs_decode"] = dt / base
        results[sync] = r
    return results


def print_row(label: str, r: dict[str, float]) -> None:
    print(
        f"{label:12s} {r['groups']:6.0f}  {r['tu_mean']:6.2f} / {r['tu_p99']:6.2f}   "
        f"{r['err_mean']:6.3f} / {r['err_p99']:6.3f} ({r['errw_mean']:.3f} / {r['errw_p99']:.3f})"
        f"   {r['spread_mean']:6.2f} / {r['spread_p99']:6.2f} ({r['spreadw_mean']:5.2f})"
        f"   {r['kf_per_s']:9.0f}    x{r['vs_decode']:.1f}"
    )


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=0, help="run seeds 1..N and average")
    args = ap.parse_args()
    seeds = list(range(1, args.seeds + 1)) if args.seeds > 0 else [args.seed]
    runs = []
    with tempfile.TemporaryDirectory() as d:
        for seed in seeds:
            runs.append(run_seed(Path(d), args.duration, seed))
    print(f"paper-room1, {args.duration:.0f} s emulated, seed(s) {', '.join(map(str, seeds))}")
    print(
        "mode/seed    groups  t^u mean/p99 ms   |t_est-t_true| mean/p99 ms (after 10 s)"
        "   true spread mean/p99 ms (after 20 s)   key frames/s  time vs decode-only"
    )
    for sync in ("coarse", "fine"):
        for seed, res in zip(seeds, runs, strict=True):
            print_row(f"{sync} {seed}", res[sync])
        if len(seeds) > 1:
            keys = runs[0][sync].keys()
            mean = {k: statistics.fmean(res[sync][k] for res in runs) for k in keys}
            print_row(f"{sync} mean", mean)
    for seed, res in zip(seeds, runs, strict=True):
        ratio = res["fine"]["spread_mean"] / res["coarse"]["spread_mean"]
        print(f"seed {seed}: fine / coarse mean true spread {ratio:.3f}")
    if len(seeds) > 1:
        fine = statistics.fmean(res["fine"]["spread_mean"] for res in runs)
        coarse = statistics.fmean(res["coarse"]["spread_mean"] for res in runs)
        print(
            f"mean over seeds: fine / coarse mean true spread {fine / coarse:.3f} (must be <= 0.2)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
