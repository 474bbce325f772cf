"""`wmsn-gateway replay FILE`: feed a capture through the pipeline with its recorded times.

The capture's rx records go through one FrameDecoder into `Pipeline.feed_received`, its tx
records through another into `Pipeline.feed_sent` (that is how the gateway learns each
beacon's send time), in file order, with `tick` before each record so watermarks move as
they did live. Gateway time is the capture's time base (`mono_ns`). No beacons are
generated. Output JSON lines are byte-identical across runs of the same capture.

With `--cameras CAMERAS.json` each closed group is fused into a pose (`--method`, robust by
default; camera ids are node ids) and `--out` gets one `{"type":"pose",...}` line per pose.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import IO, Any

from gateway.calibration.camera_files import CameraFileError, load_cameras
from gateway.commands import CommandError
from gateway.core.events import Event, GroupClosed, PoseEstimated
from gateway.core.pipeline import group_record
from gateway.geometry.triangulation import METHODS
from gateway.io.capture import CaptureError, read_capture
from gateway.io.replay import timing_problem
from gateway.pipeline_config import SYNC_MODES, replay_feeder
from gateway.report.analysis import check_truth_file, truth_summary
from gateway.report.exports import record_writer


def register(sub: Any) -> None:
    p: argparse.ArgumentParser = sub.add_parser(
        "replay", help="replay a capture through the pipeline and write groups and poses"
    )
    p.add_argument("file", type=Path, help="capture (.wcap), raw dump or XCTU log")
    p.add_argument(
        "--speed",
        type=float,
        default=0.0,
        help="0: as fast as possible (default); 1: real time; N: N times real time",
    )
    p.add_argument("--out", type=Path, help="write poses as JSON lines (needs --cameras)")
    p.add_argument(
        "--cameras", type=Path, help="CAMERAS.json from `calibrate cameras`: fuse groups into poses"
    )
    p.add_argument("--method", choices=METHODS, help="fusion method (default robust)")
    p.add_argument("--groups", type=Path, help="write closed view groups as JSON lines here")
    p.add_argument(
        "--sync",
        choices=SYNC_MODES,
        help="time-sync scheme of the gateway (default: the capture's, else fine)",
    )
    p.add_argument(
        "--api-mode", type=int, choices=(1, 2), default=None, help="XBee AP mode (capture's or 2)"
    )
    p.add_argument("--truth", type=Path, help="emulator truth file: print the 3D error summary")
    p.add_argument("--format", choices=("jsonl", "csv"), default="jsonl", help="--out/--groups")
    p.set_defaults(func=run)


class _Progress:
    """A one-line progress bar on a terminal; silent when stderr is not a terminal."""

    def __init__(self, total: int, stream: IO[str]) -> None:
        self.total = max(total, 1)
        self.stream = stream
        self.on = stream.isatty()
        self._last = -1

    def update(self, done: int, groups: int) -> None:
        if not self.on:
            return
        pct = done * 100 // self.total
        if pct == self._last:
            return
        self._last = pct
        bar = "#" * (pct // 4)
        self.stream.write(
            f"\rreplay [{bar:<25}] {pct:3d}% {done}/{self.total} records, {groups} groups"
        )
        self.stream.flush()

    def close(self) -> None:
        if self.on:
            self.stream.write("\n")
            self.stream.flush()


def run(args: argparse.Namespace) -> int:
    try:
        capture = read_capture(args.file)
    except (CaptureError, OSError) as exc:
        raise CommandError(f"cannot read {args.file}: {exc}") from None
    damages = capture.damages or ([capture.damage] if capture.damage else [])
    for d in damages:
        print(
            f"wmsn-gateway replay: {args.file}: {d}; replaying the intact records", file=sys.stderr
        )
    check_truth_file(args.truth)
    if args.speed < 0:
        raise CommandError(f"--speed must be 0 or positive, got {args.speed}")
    if args.out is not None and args.cameras is None:
        print(
            f"wmsn-gateway replay: --out {args.out}: no --cameras CAMERAS.json given, so no "
            "group can be fused and the file stays empty",
            file=sys.stderr,
        )
    cameras = None
    if args.cameras is not None:
        try:
            cameras = load_cameras(args.cameras)
        except CameraFileError as exc:
            raise CommandError(str(exc)) from None
        except OSError as exc:
            raise CommandError(f"cannot read cameras file {args.cameras}: {exc.strerror}") from None
    feeder = replay_feeder(capture, args.api_mode, args.sync, cameras, args.method)
    pipeline = feeder.pipeline
    sync = pipeline.config.timesync.mode
    recorded = capture.meta.get("sync")
    if recorded in SYNC_MODES and recorded != sync:
        print(
            f"wmsn-gateway replay: note: the capture's nodes ran {recorded} sync and the "
            f"gateway replays in {sync} mode (--sync {recorded} to match them)",
            file=sys.stderr,
        )
    rx, tx = feeder.rx, feeder.tx
    groups_out = open(args.groups, "w", encoding="utf-8") if args.groups else None  # noqa: SIM115
    poses_out = open(args.out, "w", encoding="utf-8") if args.out else None  # noqa: SIM115
    write_group = record_writer(groups_out, "group", args.format) if groups_out else None
    write_pose = record_writer(poses_out, "pose", args.format) if poses_out else None
    truth_poses: list[dict[str, Any]] = []
    progress = _Progress(len(capture.records), sys.stderr)
    n_groups = 0
    n_poses = 0
    t_u: list[float] = []

    def emit(events: list[Event]) -> None:
        nonlocal n_groups, n_poses
        for ev in events:
            if isinstance(ev, PoseEstimated):
                n_poses += 1
                if write_pose is not None:
                    write_pose(ev.pose_record())
                if args.truth is not None:
                    truth_poses.append(ev.pose_record())
            elif isinstance(ev, GroupClosed):
                n_groups += 1
                if not ev.group.late and len(ev.group.views) >= 2:  # t^u needs two views
                    t_u.append(ev.group.t_u_ms)
                if write_group is not None:
                    write_group(group_record(ev.group))

    wall0 = time.monotonic()
    t0: float | None = None
    try:
        for i, rec in enumerate(capture.records):
            t = rec.mono_ns / 1e9
            if args.speed > 0:
                if t0 is None:
                    t0 = t
                delay = (t - t0) / args.speed - (time.monotonic() - wall0)
                if delay > 0:
                    time.sleep(delay)
            emit(feeder.feed(rec))
            progress.update(i + 1, n_groups)
        emit(pipeline.finish())
        timing = timing_problem(capture, pipeline.counters())
    finally:
        progress.close()
        for f in (groups_out, poses_out):
            if f is not None:
                f.close()
    st = pipeline.stats
    cs = pipeline.clusterer.stats
    mean_tu = sum(t_u) / len(t_u) if t_u else 0.0
    print(
        f"replayed {len(capture.records)} records ({capture.format}, {sync} sync): "
        f"{st.frames_received} frames in, {st.frames_sent} out, {st.reports} reports, "
        f"{n_groups} groups (mean t_u {mean_tu:.3f} ms over {len(t_u)} with 2+ views), {cs.duplicates} duplicates, "
        f"{cs.late} late, {st.payload_errors} bad payloads, "
        f"{rx.stats.checksum_errors + tx.stats.checksum_errors} frame checksum errors"
    )
    if timing is not None:
        print(f"wmsn-gateway replay: {args.file}: {timing}", file=sys.stderr)
    fu = pipeline.fusion
    if fu is not None:
        fs = fu.stats
        print(
            f"fusion ({fu.method}): {n_poses} poses from {fs.groups} groups; "
            f"{fs.too_few_views} with fewer than 2 calibrated views, {fs.degenerate} degenerate, "
            f"{fs.errors} failed, {fs.unknown_camera_views} views of uncalibrated nodes, "
            f"{fs.tracker_rejected} gated out by the tracker"
        )
        if args.truth is not None:
            print(truth_summary(truth_poses, args.truth))
    return 0
