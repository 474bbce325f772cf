"""`wmsn-gateway demo`: the whole gateway on an emulated room, with no hardware.

    wmsn-gateway demo [--scenario paper-room1] [--duration 30] [--seed 0] [--port 8080]

What it does, in the order a real installation would:
1. starts the emulator (`wmsn-gateway emulate`) as a separate process behind a real
   pseudo-terminal, exactly as a USB XBee coordinator would appear, and has it write the
   calibration-board observations of its cameras (OBS.json);
2. calibrates the cameras from those boards (`calibrate cameras`) into CAMERAS.json;
3. runs the live gateway service on the pty with those cameras: time sync, clustering,
   fusion, SQLite, REST, WebSocket and the dashboard;
4. prints progress every few seconds and, at the end, the 3D error of the poses against the
   emulator's ground truth.

Files go to --workdir (default: a new temporary folder, kept and named at the end).
The emulator process is gateway/emulator/process.py's, as for `run --serial emulator`.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

from gateway.commands import CommandError
from gateway.commands.common import add_gateway_options, serve, settings_from_args
from gateway.emulator.process import EmulatorProcess, EmulatorStartError
from gateway.emulator.truth import Truth, read_truth

PROGRESS_EVERY_S = 5.0


def register(sub: Any) -> None:
    from gateway.emulator.scenarios import SCENARIOS

    p: argparse.ArgumentParser = sub.add_parser(
        "demo",
        help="run the gateway on an emulated room and print poses",
        description="Start the emulator on a pseudo-terminal, calibrate its cameras from "
        "boards, run the gateway on it with the dashboard, and compare the poses with the "
        "emulator's ground truth.",
    )
    p.add_argument("--scenario", default="paper-room1", choices=sorted(SCENARIOS))
    p.add_argument("--seed", type=int, default=0, help="emulator seed (default 0)")
    p.add_argument(
        "--duration",
        type=float,
        default=30.0,
        help="seconds to run (default 30); 0 runs until Ctrl-C",
    )
    p.add_argument("--workdir", type=Path, help="folder for OBS/CAMERAS/truth/SQLite files")
    add_gateway_options(p)
    p.set_defaults(func=run)


def calibrate(obs: Path, out: Path) -> list[str]:
    """CAMERAS.json from the emulator's boards; returns one report line per camera."""
    from gateway.calibration.camera_files import read_observations, write_cameras
    from gateway.calibration.cameras import calibrate_cameras
    from gateway.commands.calibrate_cameras import report_line

    calibrations = calibrate_cameras(read_observations(obs), "refined")
    write_cameras(out, calibrations)
    return [report_line(calibrations[c]) for c in sorted(calibrations)]


def pose_errors_mm(poses: list[dict[str, Any]], truth: Truth, offset_s: float) -> list[float]:
    """3D error of each pose; gateway time + offset_s = emulator (simulated) time.

    The robot is numbered by its helmet's signature in the emulator, as in the gateway."""
    errors = []
    for p in poses:
        true = truth.robot_at(int(p["robot"]), float(p["t"]) + offset_s)
        if true is not None:
            errors.append(1000.0 * math.dist(p["position"], true))
    return errors


def _percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))]


def run(args: argparse.Namespace) -> int:
    if args.duration < 0:
        raise CommandError(f"--duration must be 0 (until Ctrl-C) or positive, got {args.duration}")
    if args.serial_port not in (None, "emulator"):
        raise CommandError(
            f"demo always runs on the emulator; for {args.serial_port} use "
            f"`wmsn-gateway run --serial {args.serial_port}`"
        )
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="wmsn-demo-"))
    workdir.mkdir(parents=True, exist_ok=True)
    obs, cameras, truth_path = (
        workdir / "OBS.json",
        workdir / "CAMERAS.json",
        workdir / "truth.jsonl",
    )
    if args.db is None:
        args.db = workdir / "demo.sqlite"
    args.serial_port = "emulator"
    settings = settings_from_args(args)
    print(
        f"wmsn-gateway demo: scenario {args.scenario}, seed {args.seed}, "
        f"sync {settings.sync.mode}, method {settings.method}; files in {workdir}"
    )
    try:
        emu = EmulatorProcess(
            args.scenario,
            args.seed,
            settings.serial.api_mode,
            settings.serial.baud,
            settings.sync.mode,
            truth=truth_path,
            calibration_obs=obs,
        )
    except EmulatorStartError as exc:
        raise CommandError(str(exc)) from None
    try:
        print(f"  emulated XBee coordinator on {emu.path} (emulator pid {emu.proc.pid})")
        if args.cameras is None:
            from gateway.calibration.camera_files import CameraFileError
            from gateway.calibration.cameras import CalibrationError

            try:
                lines = calibrate(obs, cameras)
            except (CalibrationError, CameraFileError) as exc:
                raise CommandError(f"camera calibration from {obs} failed: {exc}") from None
            for line in lines:
                print(f"  calibrated {line}")
            settings = settings.model_copy(update={"cameras": cameras})
        settings = settings.model_copy(
            update={"serial": settings.serial.model_copy(update={"port": emu.path})}
        )
        url = f"http://{settings.http.host}:{settings.http.port}/"
        print(f"  dashboard {url}  (REST {url}api/v1/robots, {url}api/v1/nodes)")
        print("  Ctrl-C stops" if args.duration == 0 else f"  running for {args.duration:g} s")
        sys.stdout.flush()
        service = serve(
            settings,
            emu.path,
            on_started=_progress,
            duration=args.duration or None,
            port_check=emu.problem,
        )
    finally:
        emu.close()
    offset = service.t0 - emu.started_monotonic
    poses = [
        p for r in service.store.robots() for p in service.store.poses(r, limit=10**9, order="asc")
    ]
    _summary(service, poses, read_truth(truth_path), truth_path, offset)
    return 0


def _progress(service: Any) -> None:
    import asyncio

    loop = asyncio.get_running_loop()

    def tick() -> None:
        c = service.counters
        reg = service.pipeline.registry
        last = ""
        for robot in service.store.robots():
            pose = service.store.latest_pose(robot)
            if pose is not None:
                x, y, z = pose["position"]
                last += f", robot {robot} at ({x:.2f}, {y:.2f}, {z:.2f}) m"
        print(
            f"  t={service.now():5.1f} s: {len(reg.nodes)} nodes, "
            f"{service.pipeline.stats.reports} reports, {c['groups']} groups, "
            f"{c['poses']} poses{last}",
            flush=True,
        )
        loop.call_later(PROGRESS_EVERY_S, tick)

    loop.call_later(PROGRESS_EVERY_S, tick)


def _summary(
    service: Any, poses: list[dict[str, Any]], truth: Truth, truth_path: Path, offset: float
) -> None:
    c = service.counters
    st = service.pipeline.stats
    print(
        f"summary: {len(service.pipeline.registry.nodes)} nodes, {st.reports} reports, "
        f"{c['groups']} groups, {c['poses']} poses, {st.payload_errors} bad payloads, "
        f"{service.decoder.stats.checksum_errors} checksum errors"
    )
    errors = pose_errors_mm(poses, truth, offset)
    if errors:
        print(
            f"  3D error against the emulator's truth over {len(errors)} poses: mean "
            f"{sum(errors) / len(errors):.1f} mm, median {_percentile(errors, 0.5):.1f} mm, "
            f"p90 {_percentile(errors, 0.9):.1f} mm"
        )
    elif c["poses"] == 0:
        print("  no poses: no group had two calibrated views (see the log above)")
    store = service.store
    print(
        f"  results kept in {service.settings.database} ({store.count('poses')} poses, "
        f"{store.count('groups')} groups); truth in {truth_path}"
    )
