"""Pose latency live and in replay, beside the protocol's floor (docs/timesync.md, "Latency").

Live: the emulator (`wmsn-gateway emulate`, real time) on a pty, its cameras calibrated from
its boards, and the real GatewayService on it in this process (HTTP on a free 127.0.0.1
port, SQLite and a capture in a temporary folder), with a WebSocket client in a thread that
stamps every pose with the gateway time it arrived (the same monotonic clock: gateway time
is `time.monotonic_ns() - service.t0_ns`). Replay: an `emulate --fast` capture of the same
scenario and length, through the pipeline with the live service's 100 ms timer.

For each run it prints, over the groups whose instant is after the warm-up (`--warmup`):

- `latency_s` (the pose's `closed_at - t`) of the closed group's pose (the first revision
  without provisional poses, the final one with them), and of the first pose of each
  (robot, index) with provisional poses (the pose an index first reaches a consumer with);
  live also the age at the WebSocket client (arrival - t) of both;
- the protocol floor of each group from the slot table of that run (SPEC.md 5.3, the slots
  from the capture's beacons): the report of period j, holding key frames 2j and 2j + 1, is
  sent at 1000 (j + 1) + slot, so the group of index i cannot be known complete before the
  end of its period plus the largest slot of the run's nodes, minus t ("floor"); with the
  largest slot of the nodes in the group instead ("floor, its views"); and the first moment
  two views can be in ("floor, 2nd view": the second smallest slot among its views);
- the excess (latency - floor) per group, median and p99;
- how groups closed (complete, schedule, watermark, flush), the share of late revisions (late
  key frames reopening a closed group) among groups, and the share of first poses that went
  out older than a pose of the same robot already out (out of time order), and the same
  among the closed groups' poses alone (what a consumer without provisional poses sees).

Live poses are those of the replay of the live capture (recorded ticks): the same groups and
poses the live service made (tests/commands/test_demo.py checks that), with their close
reasons, which the store does not keep.

    python bench/bench_latency.py [--quick] [--duration 600] [--replay-duration 600] [--seed 1]
    python bench/bench_latency.py --capture F.wcap --cameras C.json [--synthetic-ticks]
                                  [--margin-ms 50] [--outliers 1]

The second form summarises one capture (e.g. a live one kept with --workdir DIR: DIR/captures)
with other clustering settings; --synthetic-ticks replays it with the live timer (periodic
and due ticks) instead of its recorded ticks, which were those of the settings it ran with.

`--quick`: 90 s live and 120 s replay. Real time: the live run takes its whole duration.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import websockets.exceptions
import websockets.sync.client

from gateway.calibration.camera_files import load_cameras
from gateway.commands.common import serve
from gateway.commands.demo import calibrate
from gateway.config import load_settings
from gateway.core.association import SLOT_SHIFT
from gateway.core.clustering import ClusterConfig
from gateway.core.events import Event, GroupClosed, PoseEstimated, ViewGroup
from gateway.core.pipeline import Pipeline
from gateway.emulator.process import EmulatorProcess
from gateway.io.capture import Capture, read_capture
from gateway.io.replay import CaptureFeeder
from gateway.pipeline_config import for_capture
from gateway.service import GatewayService
from protocol import layout as L
from protocol.messages import DecodeError, SyncBeacon, decode
from protocol.xbee import FrameDecoder, TransmitRequest


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def slot_table(capture: Capture, api_mode: int, nodes: list[int]) -> dict[int, int]:
    """Each node's slot offset (ms) under the last beacon it was sent (its own or a broadcast)."""
    last: dict[int, tuple[int, SyncBeacon]] = {}  # addressee -> (order, the beacon)
    dec = FrameDecoder(api_mode)
    for rec in capture.records:
        if rec.direction != "tx":
            continue
        for f in dec.feed(rec.data):
            if not isinstance(f, TransmitRequest):
                continue
            with contextlib.suppress(DecodeError):
                msg = decode(f.data)
                if isinstance(msg, SyncBeacon):
                    last[msg.node_id] = (len(last) and max(o for o, _ in last.values()) + 1, msg)
    out = {}
    for n in nodes:
        mine = [x for x in (last.get(n), last.get(L.SB_NODE_BROADCAST)) if x is not None]
        if mine:
            b = max(mine, key=lambda x: x[0])[1]
            out[n] = L.slot_for(n, b.slot_offset_ms, b.slot_length_ms, b.report_period_ms)
    return out


@dataclasses.dataclass
class Run:
    events: list[Event]
    slots: dict[int, int]
    pipeline: Pipeline


def replay(cap: Path, cams: Path, cluster: ClusterConfig, recorded_ticks: bool = True) -> Run:
    """The capture through the pipeline with `cluster`; its tick records when it has them and
    `recorded_ticks`, else the live timer's (gateway/io/replay.py)."""
    capture = read_capture(cap)
    setup = for_capture(capture.meta, cameras=load_cameras(cams))
    pipeline = Pipeline(dataclasses.replace(setup.config, cluster=cluster))
    ticks = recorded_ticks and any(r.direction == "tick" for r in capture.records)
    events = CaptureFeeder(pipeline, setup.api_mode, recorded_ticks=ticks).replay(capture.records)
    slots = slot_table(capture, setup.api_mode, sorted(pipeline.registry.nodes))
    return Run(events, slots, pipeline)


def floors(g: ViewGroup, slots: dict[int, int]) -> tuple[float, float, float]:
    """(floor over the run's nodes, over the group's views, at its 2nd view), in s after g.t."""
    end_ms = (g.index * 500 // 1000) * 1000 + 1000
    run_max = max(slots.values())
    mine = sorted(slots.get(n, run_max) for n in g.nodes)
    second = mine[1] if len(mine) > 1 else mine[0]
    run_floor, views_floor, second_floor = (
        (end_ms + s) / 1000.0 - g.t for s in (run_max, mine[-1], second)
    )
    return run_floor, views_floor, second_floor


def summarise(
    name: str, run: Run, warmup_s: float, ws: list[tuple[float, dict[str, Any]]]
) -> dict[str, Any]:
    t0 = min(e.group.t for e in run.events if isinstance(e, GroupClosed))
    start = t0 + warmup_s
    groups = [e.group for e in run.events if isinstance(e, GroupClosed) and e.group.t >= start]
    first_groups = {(g.signature, g.index): g for g in groups if not g.late}
    late = [g for g in groups if g.late]
    reasons: dict[str, int] = {}
    for g in first_groups.values():
        reasons[g.reason] = reasons.get(g.reason, 0) + 1
    poses = [e for e in run.events if isinstance(e, PoseEstimated) and e.t >= start]
    closed = [p for p in poses if not p.provisional and p.revision == 0]
    first: dict[tuple[int, int], PoseEstimated] = {}
    newest: dict[int, float] = {}
    out_of_order = 0
    for p in poses:
        key = (p.robot, p.index)
        if key in first:
            continue
        first[key] = p
        if p.t < newest.get(p.robot, -1.0):
            out_of_order += 1
        newest[p.robot] = max(newest.get(p.robot, -1.0), p.t)
    newest_closed: dict[int, float] = {}
    closed_out_of_order = 0  # what a consumer of closed groups' poses alone sees
    for p in closed:
        if p.t < newest_closed.get(p.robot, -1.0):
            closed_out_of_order += 1
        newest_closed[p.robot] = max(newest_closed.get(p.robot, -1.0), p.t)
    by_key = {(g.signature, g.index): g for g in first_groups.values()}
    lat_closed = [p.closed_at - p.t for p in closed]
    lat_first = [p.closed_at - p.t for p in first.values()]
    fl_run: list[float] = []
    fl_views: list[float] = []
    fl_second: list[float] = []
    excess: list[float] = []
    excess_first: list[float] = []
    by_reason: dict[str, list[float]] = {}
    for p in closed:
        cg = by_key.get((p.robot % (1 << SLOT_SHIFT), p.index))  # robot id: signature + slot
        if cg is None:
            continue
        a, b, _ = floors(cg, run.slots)
        fl_run.append(a)
        fl_views.append(b)
        excess.append(p.closed_at - p.t - a)
        by_reason.setdefault(cg.reason, []).append(p.closed_at - p.t - a)
    # The first pose's floor is bimodal (SPEC.md 5.3: a K0 instant's report leaves at least
    # 1 s after it, a K1 instant's 0.5 s), so the median of all first poses is whichever
    # half has more indices: each half, and its count, separately.
    halves: dict[int, tuple[list[float], list[float]]] = {0: ([], []), 1: ([], [])}
    for p in first.values():
        fg = by_key.get((p.robot % (1 << SLOT_SHIFT), p.index))
        if fg is not None:
            second = floors(fg, run.slots)[2]
            fl_second.append(second)
            excess_first.append(p.closed_at - p.t - second)
            lat, floor = halves[p.index % 2]
            lat.append(p.closed_at - p.t)
            floor.append(second)
    res: dict[str, Any] = {
        "run": name,
        "groups": len(first_groups),
        "poses": len(closed),
        "close reasons": {
            k: round(v / max(1, len(first_groups)), 4) for k, v in sorted(reasons.items())
        },
        "late revisions / groups": round(len(late) / max(1, len(first_groups)), 4),
        "first poses out of time order": round(out_of_order / max(1, len(first)), 4),
        "closed groups' poses out of time order": round(
            closed_out_of_order / max(1, len(closed)), 4
        ),
        "slots ms": run.slots,
    }

    def dist(values: list[float]) -> str:
        return f"median {pct(values, 50):.3f} p90 {pct(values, 90):.3f} p99 {pct(values, 99):.3f} (n {len(values)})"

    res["closed pose latency_s"] = dist(lat_closed)
    res["floor (run's slots)"] = dist(fl_run)
    res["floor (its views)"] = dist(fl_views)
    res["excess over floor"] = dist(excess)
    for reason, values in sorted(by_reason.items()):
        res[f"  excess, closed {reason}"] = dist(values)
    res["first pose latency_s (provisional)"] = dist(lat_first)
    res["floor (2nd view)"] = dist(fl_second)
    res["first excess over 2nd-view floor"] = dist(excess_first)
    k0 = [x for p, x in zip(closed, lat_closed, strict=True) if p.index % 2 == 0]
    k1 = [x for p, x in zip(closed, lat_closed, strict=True) if p.index % 2 == 1]
    res["closed latency K0 / K1 median"] = f"{pct(k0, 50):.3f} / {pct(k1, 50):.3f}"
    for k, (lat, floor) in halves.items():
        res[f"first pose latency_s, K{k} indices"] = dist(lat)
        res[f"floor (2nd view), K{k} indices"] = (
            f"min {min(floor, default=float('nan')):.3f} " + dist(floor)
        )
    if ws:
        ws_first: dict[tuple[int, int], float] = {}
        ws_final: list[float] = []
        for arrived, rec in ws:
            if rec["t"] < start:
                continue
            key = (rec["robot"], rec["index"])
            ws_first.setdefault(key, arrived - rec["t"])
            if not rec.get("provisional") and rec.get("revision") == 0:
                ws_final.append(arrived - rec["t"])
        res["WebSocket age, first pose of an index"] = dist(list(ws_first.values()))
        for k in (0, 1):
            res[f"WebSocket age, first pose, K{k} indices"] = dist(
                [a for (_, index), a in ws_first.items() if index % 2 == k]
            )
        res["WebSocket age, closed group's pose"] = dist(ws_final)
    res["fusion"] = {
        k: v
        for k, v in dataclasses.asdict(run.pipeline.fusion.stats).items()  # type: ignore[union-attr]
        if k in ("groups", "poses", "provisional_poses")
    }
    cs = run.pipeline.clusterer.stats
    res["clustering"] = {"provisional": cs.provisional, "provisional_held": cs.provisional_held}
    return res


class WsClient(threading.Thread):
    """Every record of the service's WebSocket, stamped with its arrival in gateway time."""

    def __init__(self, service: GatewayService) -> None:
        super().__init__(daemon=True)
        self.service = service
        self.poses: list[tuple[float, dict[str, Any]]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        s = self.service.settings.http
        url = f"ws://{s.host}:{s.port}/api/v1/ws"
        while True:  # the HTTP server comes up a moment after the service starts
            try:
                ws = websockets.sync.client.connect(url)
                break
            except OSError:
                time.sleep(0.05)
        with ws, contextlib.suppress(websockets.exceptions.ConnectionClosed):
            while not self.stop.is_set():
                with contextlib.suppress(TimeoutError):
                    raw = ws.recv(timeout=0.5)
                    arrived = (time.monotonic_ns() - self.service.t0_ns) / 1e9
                    rec = json.loads(raw)
                    if rec.get("type") == "pose":
                        self.poses.append((arrived, rec))


def live(
    workdir: Path, duration: float, seed: int, scenario: str
) -> tuple[Path, Path, list[tuple[float, dict[str, Any]]]]:
    obs, cams = workdir / "live-obs.json", workdir / "live-cameras.json"
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = int(sock.getsockname()[1])
    emu = EmulatorProcess(scenario, seed, 2, 115200, "fine", calibration_obs=obs)
    clients: list[WsClient] = []
    earlier = set((workdir / "captures").glob("*.wcap"))  # a kept workdir's former runs
    try:
        calibrate(obs, cams)  # the emulator writes OBS.json before it prints its pty
        settings = load_settings(
            None,
            **{
                "serial.port": emu.path,
                "http.port": port,
                "database": workdir / "live.sqlite3",
                "cameras": cams,
                "capture_dir": workdir / "captures",
                "log_level": "WARNING",
            },
        )

        def started(service: GatewayService) -> None:
            client = WsClient(service)
            clients.append(client)
            asyncio.get_running_loop().run_in_executor(None, client.start)

        serve(settings, emu.path, on_started=started, duration=duration)
    finally:
        for c in clients:
            c.stop.set()
        emu.close()
    (cap,) = set((workdir / "captures").glob("*.wcap")) - earlier
    return cap, cams, clients[0].poses if clients else []


def emulate_fast(workdir: Path, duration: float, seed: int, scenario: str) -> tuple[Path, Path]:
    cap, obs, cams = workdir / "fast.wcap", workdir / "fast-obs.json", workdir / "fast-cameras.json"
    cmd = [sys.executable, "-m", "gateway", "emulate", "--scenario", scenario, "--fast"]
    cmd += ["--duration", str(duration), "--seed", str(seed), "--sync", "fine"]
    cmd += ["--capture", str(cap), "--calibration-obs", str(obs)]
    subprocess.run(cmd, check=True, capture_output=True)
    calibrate(obs, cams)
    return cap, cams


def report(results: list[dict[str, Any]]) -> None:
    for r in results:
        print(f"== {r.pop('run')}")
        for k, v in r.items():
            print(f"  {k}: {v}")
    sys.stdout.flush()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="90 s live, 120 s replay")
    ap.add_argument("--duration", type=float, default=600.0, help="live run, seconds")
    ap.add_argument("--replay-duration", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenario", default="paper-room1")
    ap.add_argument("--warmup", type=float, default=10.0, help="groups before this are left out")
    ap.add_argument("--skip-live", action="store_true", help="the replay run only")
    ap.add_argument("--workdir", type=Path, help="keep the captures here (default: temporary)")
    ap.add_argument("--capture", type=Path, help="only summarise this capture (with --cameras)")
    ap.add_argument("--cameras", type=Path, help="CAMERAS.json of --capture")
    ap.add_argument("--margin-ms", type=int, help="ClusterConfig.arrival_margin_ms")
    ap.add_argument("--outliers", type=int, help="ClusterConfig.arrival_outliers")
    ap.add_argument(
        "--synthetic-ticks", action="store_true", help="--capture: the live timer, not its ticks"
    )
    args = ap.parse_args()
    if args.quick:
        args.duration, args.replay_duration = 90.0, 120.0
    tuned = {
        k: v
        for k, v in (("arrival_margin_ms", args.margin_ms), ("arrival_outliers", args.outliers))
        if v is not None
    }
    cluster = ClusterConfig(provisional=True, **tuned)
    if args.capture is not None:
        if args.cameras is None:
            ap.error("--capture needs --cameras")
        run = replay(args.capture, args.cameras, cluster, not args.synthetic_ticks)
        report([summarise(f"{args.capture.name} {tuned}", run, args.warmup, [])])
        return 0
    with tempfile.TemporaryDirectory(prefix="wmsn-bench-latency-") as tmp:
        wd = args.workdir or Path(tmp)
        wd.mkdir(parents=True, exist_ok=True)
        cap, cams = emulate_fast(wd, args.replay_duration, args.seed, args.scenario)
        run = replay(cap, cams, cluster)
        results = [summarise("replay (emulate --fast, live timer)", run, args.warmup, [])]
        if not args.skip_live:
            lcap, lcams, ws = live(wd, args.duration, args.seed, args.scenario)
            run = replay(lcap, lcams, cluster)
            results.append(summarise("live (service on the emulator pty)", run, args.warmup, ws))
        report(results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
