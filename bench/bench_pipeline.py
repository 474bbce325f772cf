"""Whole replay pipeline throughput: reports per second with and without fusion, per stage.

For two emulated captures (`emulate --fast`, fine sync, cameras from `calibrate cameras`):

- paper-room1 (4 nodes, 1 robot), `--minutes` long (default 60);
- 32 nodes and 8 robots: no preset has that many, so paper-room1 with
  `--set rooms=room1,room2,room1,room2,room1,room2,room1,room2 --set robots=8` (eight rooms side
  by side, four corner cameras and one robot each), `--n32-minutes` long (default 10);

this replays the capture the way the service handles the port: records in file order through
the capture feeder (frame decoding, time sync, clustering, fusion with `robust`), each closed
group and pose turned into its record, added to a real SQLite store (flushed every 0.5 s of
wall time, as the service's timer does: a service working through reports this fast commits
twice a second, not twice per second of capture) and written as a JSON line to a file. Each run is a
fresh process (CPU time from `time.process_time`, peak RSS from getrusage); every capture is
replayed with fusion and without cameras (no fusion), `--repeat` times each (the median rate is
printed: these machines are shared and one process's rate moves by 10-40 %), and the ratios are
printed:

- reports/s over CPU seconds, and that as a multiple of the coordinator link's 127.5
  DetectionReport frames per second (115200 baud, 90.3 bytes a frame on the wire);
- fused / unfused speed (1.0 = fusion is free);
- CPU shares of the stages (exclusive: a stage called inside another counts for itself;
  main-thread CPU): decode (API frame decoder and message decoding), timesync (estimates,
  reports' pairs, beacons), clustering, association (`BlockSelector.split`), fusion (the
  rest of `Fusion.on_group_poses` and `observe`: triangulation and tracking), store (SQLite
  adds and flushes on the main thread), store writer (the store's writer thread: process
  CPU less the main thread's), output (records and JSON lines), and pipeline (the rest:
  payload routing, registry, the report path, timers, the capture feeder). The stage clocks
  cost about 3 us a wrapped call, so the shares come from one more run of their own and the
  rates from runs without them.

`--rss-minutes M` also emulates a paper-room1 capture of M minutes (e.g. 240) and prints the
peak RSS of its robust replay after 10 min, 1 h and the whole capture (capture time).

`--baseline-tree DIR` runs the same measurement a second time with DIR (a checkout of an
earlier commit, e.g. `git worktree add /tmp/base main`) first on PYTHONPATH, in the same
command, and prints new / baseline speed-ups.

    python bench/bench_pipeline.py [--minutes 60] [--n32-minutes 10] [--seed 1] [--repeat 3]
                                   [--rss-minutes 240] [--baseline-tree DIR] [--keep DIR]
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

LINK_FRAMES_PER_S = 127.5
N32_SETS = ["rooms=room1,room2,room1,room2,room1,room2,room1,room2", "robots=8"]


def _cli(*args: str, env: dict[str, str] | None = None) -> None:
    subprocess.run(
        [sys.executable, "-m", "gateway", *args], check=True, env=env, stdout=subprocess.DEVNULL
    )


def make_capture(d: Path, name: str, minutes: float, seed: int, sets: list[str]) -> dict[str, Any]:
    cap, obs, cams = d / f"{name}.wcap", d / f"{name}-obs.json", d / f"{name}-cameras.json"
    if not cap.exists():
        args = ["emulate", "--scenario", "paper-room1", "--fast", "--sync", "fine"]
        args += ["--duration", str(minutes * 60), "--seed", str(seed)]
        args += ["--capture", str(cap), "--calibration-obs", str(obs)]
        for s in sets:
            args += ["--set", s]
        t0 = time.perf_counter()
        _cli(*args)
        print(f"{name}: emulated {minutes:g} min in {time.perf_counter() - t0:.0f} s", flush=True)
        _cli("calibrate", "cameras", str(obs), "--out", str(cams))
    return {"name": name, "capture": cap, "cameras": cams, "minutes": minutes}


# -- the measured run (child process) ----------------------------------------------------------


class _Clock:
    """CPU seconds per stage, by wrapping the stage's functions.

    Exclusive: a stage's function called inside another stage's (association inside fusion,
    say) counts for its own stage and not for the outer one. Main-thread CPU time
    (`time.thread_time`), so the store's writer thread, which runs beside the pipeline, is
    not charged to whatever stage happens to be running; it is its own share
    ("store writer": process CPU less the main thread's)."""

    def __init__(self) -> None:
        self.spent: dict[str, float] = {}
        # (stage, [start, CPU of the inner stages]) of the stages running, innermost last
        self.stack: list[tuple[str, list[float]]] = []

    def wrap(self, owner: Any, name: str, stage: str) -> None:
        fn = getattr(owner, name, None)
        if fn is None:  # a function an older tree (a --baseline-tree) does not have
            return
        self.spent.setdefault(stage, 0.0)
        clock, stack = time.thread_time, self.stack

        def timed(*args: Any, **kwargs: Any) -> Any:
            if stack and stack[-1][0] == stage:  # recursion within one stage
                return fn(*args, **kwargs)
            frame = [clock(), 0.0]
            stack.append((stage, frame))
            try:
                return fn(*args, **kwargs)
            finally:
                stack.pop()
                took = clock() - frame[0]
                self.spent[stage] += took - frame[1]
                if stack:
                    stack[-1][1][1] += took

        setattr(owner, name, timed)


# (module, class or None, function, stage): the stages whose CPU shares are printed; the
# rest of the main thread's CPU is "pipeline" (payload routing, registry, the pipeline's
# report path and timers, the capture feeder).
STAGES = [
    ("protocol.xbee", "FrameDecoder", "feed", "decode"),
    ("gateway.core.pipeline", None, "decode", "decode"),
    ("gateway.core.timesync", "TimeSync", "estimate", "timesync"),
    ("gateway.core.timesync", "TimeSync", "observe_report", "timesync"),
    ("gateway.core.timesync", "TimeSync", "on_beacon_sent", "timesync"),
    ("gateway.core.timesync", "TimeSync", "on_transmit_status", "timesync"),
    ("gateway.core.clustering", "Clusterer", "add", "clustering"),
    ("gateway.core.clustering", "Clusterer", "advance", "clustering"),
    ("gateway.core.clustering", "Clusterer", "is_duplicate", "clustering"),
    ("gateway.core.fusion", "Fusion", "on_group_poses", "fusion"),
    ("gateway.core.fusion", "Fusion", "observe", "fusion"),
    ("gateway.core.association", "BlockSelector", "split", "association"),
    ("gateway.io.store", "Store", "add_pose", "store"),
    ("gateway.io.store", "Store", "add_group", "store"),
    ("gateway.io.store", "Store", "flush", "store"),
]


def measure(
    capture: Path, cameras: Path | None, out_dir: Path, stages: bool = True
) -> dict[str, Any]:
    from gateway.calibration.camera_files import load_cameras
    from gateway.core.events import GroupClosed
    from gateway.core.pipeline import Pipeline, PipelineConfig, group_record
    from gateway.io.capture import read_capture
    from gateway.io.json_records import encode_event
    from gateway.io.store import Store

    try:
        from gateway.io.capture import CaptureFeeder  # type: ignore[attr-defined]
    except ImportError:
        from gateway.io.replay import CaptureFeeder

    records = read_capture(capture).records
    cams = load_cameras(cameras) if cameras is not None else None
    clock = _Clock()
    if stages:
        for module, cls, name, stage in STAGES:
            owner = importlib.import_module(module)
            clock.wrap(getattr(owner, cls) if cls else owner, name, stage)
    clock.spent["output"] = 0.0
    # peak RSS (MB) when the replay passes these capture times (s from the first record)
    rss_marks = [600.0, 3600.0]
    rss_at: dict[str, float] = {}
    t_first = records[0].mono_ns / 1e9 if records else 0.0
    store = Store(out_dir / "bench.sqlite")
    out = (out_dir / "out.jsonl").open("wb")
    pipeline = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False, cameras=cams))
    feeder = CaptureFeeder(pipeline, 2)
    groups = poses = 0
    next_flush = None
    t_start, t_main = time.process_time(), time.thread_time()
    # The output stage's own clock only in the run with the stage clocks: a thread CPU clock
    # read is a system call (about 1.4 us here), four a record, about 2 % of a replay.
    thread_time = time.thread_time if stages else float
    for rec in records:
        events = feeder.feed(rec)
        t0 = thread_time()
        rows = []
        for ev in events:
            if isinstance(ev, GroupClosed):
                rows.append(("g", group_record(ev.group)))
            pose_record = getattr(ev, "pose_record", None)
            if callable(pose_record):
                rows.append(("p", pose_record()))
        clock.spent["output"] += thread_time() - t0
        for kind, row in rows:
            if kind == "g":
                data = store.add_group(row)
                groups += 1
            else:
                data = store.add_pose(row)
                poses += 1
            # The JSON line is the record as the service publishes it (WebSocket, MQTT):
            # the store's bytes, encoded once (a tree whose store returns none encodes again).
            t0 = thread_time()
            out.write((data if isinstance(data, bytes) else encode_event(row)) + b"\n")
            clock.spent["output"] += thread_time() - t0
        now = rec.mono_ns / 1e9
        wall = time.monotonic()
        if next_flush is None or wall >= next_flush:
            store.flush()
            next_flush = wall + 0.5
        if rss_marks and now - t_first >= rss_marks[0]:
            rss_at[f"{rss_marks.pop(0) / 60:g} min"] = _maxrss_mb()
    for ev in pipeline.finish():
        pose_record = getattr(ev, "pose_record", None)
        if callable(pose_record):
            store.add_pose(pose_record())
            poses += 1
    store.flush()
    cpu, cpu_main = time.process_time() - t_start, time.thread_time() - t_main
    store.close()
    out.close()
    rss_at[f"{(records[-1].mono_ns / 1e9 - t_first) / 60:.0f} min (all)"] = _maxrss_mb()
    spent = clock.spent
    spent["pipeline"] = cpu_main - sum(spent.values())
    spent["store writer"] = cpu - cpu_main
    return {
        "records": len(records),
        "reports": pipeline.stats.reports,
        "groups": groups,
        "poses": poses,
        "cpu_s": cpu,
        "shares": {k: v / cpu for k, v in spent.items()} if stages else {},
        "maxrss_mb": _maxrss_mb(),
        "rss_at": rss_at,
    }


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_child(
    case: dict[str, Any], fusion: bool, tree: Path | None, stages: bool = False
) -> dict[str, Any]:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = f"{tree}{os.pathsep}{env.get('PYTHONPATH', '')}"
    args = [sys.executable, __file__, "--measure", str(case["capture"])]
    if fusion:
        args += ["--cameras", str(case["cameras"])]
    if stages:
        args.append("--stages")
    done = subprocess.run(args, check=True, env=env, capture_output=True, text=True)
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def run_median(
    case: dict[str, Any], fusion: bool, tree: Path | None, repeat: int
) -> dict[str, Any]:
    """The run of median CPU time among `repeat` fresh processes (no stage clocks), with the
    CPU shares of one more run that has them."""
    runs = sorted((run_child(case, fusion, tree) for _ in range(repeat)), key=lambda r: r["cpu_s"])
    result = dict(runs[len(runs) // 2])
    result["cpu_all"] = [r["cpu_s"] for r in runs]
    if fusion:
        result["shares"] = run_child(case, fusion, tree, stages=True)["shares"]
    return result


def report(case: dict[str, Any], label: str, fused: dict[str, Any], plain: dict[str, Any]) -> float:
    rate: float = fused["reports"] / fused["cpu_s"]
    rate0: float = plain["reports"] / plain["cpu_s"]
    shares = " ".join(f"{k} {100 * v:.0f}%" for k, v in sorted(fused["shares"].items()))
    rates = "/".join(f"{fused['reports'] / c:.0f}" for c in fused.get("cpu_all", []))
    print(
        f"{case['name']:>12} {label:8} {fused['reports']:7d} reports {fused['poses']:6d} poses: "
        f"robust {rate:7.0f} reports/s = {rate / LINK_FRAMES_PER_S:5.1f}x link (runs {rates}), "
        f"no fusion {rate0:7.0f}/s = {rate0 / LINK_FRAMES_PER_S:5.1f}x link, "
        f"fused/unfused {rate / rate0:4.2f}; peak RSS {fused['maxrss_mb']:.0f} MB; CPU: {shares}",
        flush=True,
    )
    return rate


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--minutes", type=float, default=60.0, help="paper-room1 capture length")
    ap.add_argument("--n32-minutes", type=float, default=10.0, help="32-node capture length")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--baseline-tree", type=Path, help="a checkout to compare with")
    ap.add_argument("--keep", type=Path, help="keep (and reuse) the captures in this folder")
    ap.add_argument("--repeat", type=int, default=3, help="fresh processes per measurement")
    ap.add_argument("--rss-minutes", type=float, help="also: peak RSS over a capture this long")
    ap.add_argument("--measure", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--cameras", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--stages", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure is not None:
        with tempfile.TemporaryDirectory() as tmp:
            print(json.dumps(measure(args.measure, args.cameras, Path(tmp), args.stages)))
        return
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    with tempfile.TemporaryDirectory() as tmp:
        d = args.keep or Path(tmp)
        d.mkdir(parents=True, exist_ok=True)
        cases = [
            make_capture(d, "paper-room1", args.minutes, args.seed, []),
            make_capture(d, "32-nodes", args.n32_minutes, args.seed, N32_SETS),
        ]
        n = args.repeat
        for case in cases:
            rate = report(
                case, "new", run_median(case, True, None, n), run_median(case, False, None, n)
            )
            if args.baseline_tree is not None:
                base = run_median(case, True, args.baseline_tree, n)
                base0 = run_median(case, False, args.baseline_tree, n)
                rate_b = report(case, "baseline", base, base0)
                print(
                    f"{case['name']:>12} new / baseline (robust): {rate / rate_b:.1f}x", flush=True
                )
        if args.rss_minutes:
            long = make_capture(
                d, f"paper-room1-{args.rss_minutes:g}min", args.rss_minutes, args.seed, []
            )
            run = run_child(long, True, None)
            marks = ", ".join(f"{k} {v:.0f} MB" for k, v in run["rss_at"].items())
            print(f"{long['name']:>12} peak RSS of the robust replay after {marks}", flush=True)


if __name__ == "__main__":
    main()
