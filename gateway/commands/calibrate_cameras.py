"""`wmsn-gateway calibrate cameras OBS.json --out CAMERAS.json`.

Reads board observations (docs/cameras.md), calibrates every camera, writes CAMERAS.json and
prints one report line per camera (RMS reprojection error, world error, centre, viewing
direction, points) followed by its warnings.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from gateway.calibration.camera_files import CameraFileError, read_observations, write_cameras
from gateway.calibration.cameras import CalibrationError, CameraCalibration, calibrate_cameras
from gateway.commands import CommandError


def register_cameras(calib_sub: Any) -> None:
    p: argparse.ArgumentParser = calib_sub.add_parser(
        "cameras",
        help="projection matrices from calibration-board observations (OBS.json)",
        description="Calibrate cameras from boards with known world coordinates.",
    )
    p.add_argument("obs", metavar="OBS.json", help="board observations")
    p.add_argument("--out", metavar="CAMERAS.json", required=True, help="where to write cameras")
    p.add_argument(
        "--method",
        choices=("refined", "paper"),
        default="refined",
        help="refined: DLT + nonlinear refinement (default); paper: eq. 5-11 least squares",
    )
    p.add_argument(
        "--refine-intrinsics",
        action="store_true",
        help="also refine intrinsics and distortion of cameras whose intrinsics are given",
    )
    p.add_argument("--estimate-k3", action="store_true", help="also estimate k3")
    p.add_argument("--estimate-skew", action="store_true", help="also estimate alpha_c")
    p.add_argument("--figure", metavar="ROOM.png", help="draw cameras, boards and residuals")
    p.set_defaults(func=run)


def report_line(cal: CameraCalibration) -> str:
    c = cal.center
    d = cal.viewing_direction
    return (
        f"camera {cal.camera_id}: rms {cal.rms_px:.3f} px, world error {cal.world_error_mm:.1f} mm, "
        f"centre ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) m, "
        f"looking ({d[0]:.3f}, {d[1]:.3f}, {d[2]:.3f}), {cal.n_points} points, "
        f"boards {','.join(cal.boards)}"
    )


def run(args: argparse.Namespace) -> int:
    try:
        observations = read_observations(args.obs)
    except CameraFileError as exc:
        raise CommandError(str(exc)) from exc
    if not observations:
        raise CommandError(f"{args.obs}: no cameras to calibrate")
    options = {"estimate_k3": args.estimate_k3, "estimate_skew": args.estimate_skew}
    if args.refine_intrinsics:
        options["refine_intrinsics"] = True
    try:
        calibrations = calibrate_cameras(observations, args.method, **options)
    except CalibrationError as exc:
        raise CommandError(str(exc)) from exc
    try:
        write_cameras(args.out, calibrations)
    except OSError as exc:
        raise CommandError(f"cannot write {args.out}: {exc.strerror or exc}") from exc
    for cid in sorted(calibrations):
        cal = calibrations[cid]
        print(report_line(cal))
        for w in cal.warnings:
            print(f"  warning: camera {cid}: {w}", file=sys.stderr)
    print(f"wrote {len(calibrations)} cameras to {args.out}")
    if args.figure:
        from gateway.report.calibration import write_calibration_figure  # needs matplotlib

        print(f"drew {write_calibration_figure(Path(args.figure), observations, calibrations)}")
    return 0
