"""`wmsn-gateway calibrate wand CAPTURE --points POINTS.json [--intrinsics CAMERAS.json] --out
CAMERAS.json`: camera poses from a capture of the helmet walked through the room.

The capture goes through the gateway's own pipeline (decode, time sync, clustering: the
replay loop, CaptureFeeder) and the closed view groups of the wand's signature (the one with
the most groups unless --signature) become `gateway.calibration.wand` samples, each view's
pixel the centre of its largest block (edge-cut boxes re-centred as fusion does; boxes cut
on both axes left out). POINTS.json: `{"points": [{"name": ..., "position": [x, y, z]}]}`, the
helmet centres at the marks in the order they were visited (docs/cameras.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Literal

import numpy as np

from gateway.calibration.camera_files import CameraFileError, load_cameras, write_cameras
from gateway.calibration.cameras import CalibrationError, CameraCalibration
from gateway.calibration.wand import WandSample, calibrate_wand, cut_sphere_pixel
from gateway.commands import CommandError
from gateway.core.events import GroupClosed, ViewGroup
from gateway.core.fusion import DEFAULT_IMAGE_SIZE, EDGE_TOLERANCE_PX, block_pixel
from gateway.geometry.camera import CameraModel
from gateway.io.capture import CaptureError, read_capture
from protocol.messages import Block

PIXY_HFOV_DEG = 60.0


def register_wand(calib_sub: Any) -> None:
    p: argparse.ArgumentParser = calib_sub.add_parser(
        "wand",
        help="camera poses from a capture of the helmet walked through the room (wand)",
        description="Calibrate camera poses from a wand session capture and floor points.",
    )
    p.add_argument("capture", metavar="CAPTURE.wcap", type=Path, help="capture of the session")
    p.add_argument("--points", metavar="POINTS.json", type=Path, required=True)
    p.add_argument("--intrinsics", metavar="CAMERAS.json", type=Path, help="intrinsics to use")
    p.add_argument("--out", metavar="CAMERAS.json", type=Path, required=True)
    p.add_argument("--signature", type=int, help="the wand's signature (default: most seen)")
    p.add_argument("--free-focal", action="store_true", help="also estimate each focal length")
    p.add_argument("--free-k1", action="store_true", help="also estimate each k1")
    p.add_argument("--sync", choices=("coarse", "fine"), help="sync mode (default: capture's)")
    p.add_argument("--figure", metavar="ROOM.png", help="draw cameras, wand points and residuals")
    p.set_defaults(func=run)


def read_points(path: Path) -> np.ndarray:
    """POINTS.json -> (K, 3) metres; CommandError naming the field when malformed."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CommandError(f"cannot read {path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise CommandError(f"{path.name}: not valid JSON at line {exc.lineno}") from None
    pts = data.get("points") if isinstance(data, dict) else None
    if not isinstance(pts, list):
        raise CommandError(f"{path.name}: expected an object with a 'points' list")
    out = []
    for i, p in enumerate(pts):
        pos = p.get("position") if isinstance(p, dict) else None
        if (
            not isinstance(pos, list)
            or len(pos) != 3
            or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in pos
            )
        ):
            raise CommandError(f"{path.name}: points[{i}].position: expected [x, y, z] numbers")
        out.append([float(v) for v in pos])
    if len(out) < 3:
        raise CommandError(f"{path.name}: at least 3 points are needed, got {len(out)}")
    return np.array(out)


def wand_groups(capture_path: Path, sync: str | None) -> tuple[list[ViewGroup], str]:
    """The capture's closed view groups (last revision of each), through the pipeline."""
    from gateway.pipeline_config import replay_feeder

    try:
        capture = read_capture(capture_path)
    except (CaptureError, OSError) as exc:
        raise CommandError(f"cannot read {capture_path}: {exc}") from None
    meta_sync = sync or capture.meta.get("sync")
    mode: Literal["coarse", "fine"] = "coarse" if meta_sync == "coarse" else "fine"
    feeder = replay_feeder(capture, None, mode, None, None)
    final: dict[tuple[int, int], ViewGroup] = {}
    for ev in feeder.replay(capture.records):
        if isinstance(ev, GroupClosed):
            final[(ev.group.signature, ev.group.index)] = ev.group
    return sorted(final.values(), key=lambda g: g.t), mode


def samples_of(
    groups: list[ViewGroup], signature: int, cameras: dict[int, CameraModel]
) -> list[WandSample]:
    """One sample per group of `signature`: each view's pixel, moved from its own sampling
    instant to the group's instant along the line to the same node's adjacent key frame (the
    fusion's motion compensation, docs/cameras.md), fraction clipped to [-1, 1]."""
    pixel: dict[tuple[int, int], tuple[float, float, float]] = {}  # (node, index) -> u, v, t
    for g in groups:
        if g.signature != signature:
            continue
        for v in g.views:
            if v.blocks and v.node_id in cameras:
                cam = cameras[v.node_id]
                u, w, cut = block_pixel(v, cam.image_size, False)
                if cut == 1:
                    u, w = cut_sphere_pixel(cam, *_box_and_cut(v.blocks[0], cam.image_size))
                if cut < 2:
                    pixel[(v.node_id, g.index)] = (u, w, v.t_est)
    out = []
    for g in groups:
        if g.signature != signature:
            continue
        pix: dict[int, tuple[float, float]] = {}
        for v in g.views:
            here = pixel.get((v.node_id, g.index))
            if here is None:
                continue
            u, w, t = here
            side = g.index + (1 if g.t >= t else -1)
            nb = pixel.get((v.node_id, side)) or pixel.get((v.node_id, 2 * g.index - side))
            if nb is not None and nb[2] != t:
                f = max(-1.0, min(1.0, (g.t - t) / (nb[2] - t)))
                u, w = u + f * (nb[0] - u), w + f * (nb[1] - w)
            pix[v.node_id] = (u, w)
        if pix:
            out.append(WandSample(g.t, pix))
    return out


def _box_and_cut(
    block: Block, image_size: tuple[int, int] | None
) -> tuple[tuple[float, float, float, float], tuple[bool, bool, bool, bool]]:
    """A block's box (u_min, v_min, u_max, v_max) and which of its sides (left, top, right,
    bottom) touch the image border (within fusion's EDGE_TOLERANCE_PX, as block_pixel)."""
    W, H = image_size or DEFAULT_IMAGE_SIZE
    u0, u1 = block.x - block.width / 2, block.x + block.width / 2
    v0, v1 = block.y - block.height / 2, block.y + block.height / 2
    tol = EDGE_TOLERANCE_PX
    return (u0, v0, u1, v1), (u0 <= tol, v0 <= tol, u1 >= W - 1 - tol, v1 >= H - 1 - tol)


def nominal_pixy() -> CameraModel:
    w, h = DEFAULT_IMAGE_SIZE
    f = (w / 2) / math.tan(math.radians(PIXY_HFOV_DEG) / 2)
    return CameraModel((f, f), (w / 2, h / 2), 0.0, (0.0,) * 5, np.eye(3), np.zeros(3), (w, h))


def run(args: argparse.Namespace) -> int:
    marks = read_points(args.points)
    groups, mode = wand_groups(args.capture, args.sync)
    if not groups:
        raise CommandError(f"{args.capture}: no view groups in the capture")
    counts: dict[int, int] = {}
    for g in groups:
        counts[g.signature] = counts.get(g.signature, 0) + 1
    sig = args.signature if args.signature is not None else max(counts, key=lambda s: counts[s])
    if sig not in counts:
        raise CommandError(f"--signature {sig}: no groups of that signature in {args.capture}")
    nodes = sorted({v.node_id for g in groups for v in g.views})
    if args.intrinsics is not None:
        try:
            cams = load_cameras(args.intrinsics)
        except CameraFileError as exc:
            raise CommandError(str(exc)) from None
        except OSError as exc:
            raise CommandError(f"cannot read {args.intrinsics}: {exc.strerror}") from None
    else:
        cams = {n: nominal_pixy() for n in nodes}
    samples = samples_of(groups, sig, cams)
    try:
        result = calibrate_wand(
            samples, cams, marks, free_focal=args.free_focal, free_k1=args.free_k1
        )
    except CalibrationError as exc:
        raise CommandError(str(exc)) from None
    mark_rms = float(np.sqrt(np.mean(np.square(result.mark_residuals_mm))))
    cals = {
        cid: CameraCalibration(
            cid,
            cam,
            "wand",
            result.rms_px[cid],
            mark_rms,
            result.n_points[cid],
            (),
            float("nan"),
            tuple(w for w in result.warnings if w.startswith(f"camera {cid}:")),
        )
        for cid, cam in result.cameras.items()
    }
    try:
        write_cameras(args.out, cals)
    except OSError as exc:
        raise CommandError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    print(
        f"signature {sig}: {len(samples)} samples ({mode} sync), {len(result.points)} with 2+ views"
    )
    for cid, cam in sorted(result.cameras.items()):
        c = cam.center
        print(
            f"camera {cid}: rms {result.rms_px[cid]:.3f} px, {result.n_points[cid]} views, "
            f"centre ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) m"
        )
    for k, (r, (t0, t1)) in enumerate(
        zip(result.mark_residuals_mm, result.mark_times, strict=True)
    ):
        print(f"point {k + 1}: still {t0:.1f}-{t1:.1f} s, residual {r:.1f} mm")
    for (i, j), (lo, hi, n) in sorted(result.pair_coverage.items()):
        print(
            f"cameras {i}+{j}: {n} common views, x {lo[0]:.2f}..{hi[0]:.2f}, "
            f"y {lo[1]:.2f}..{hi[1]:.2f}, z {lo[2]:.2f}..{hi[2]:.2f} m"
        )
    for w in result.warnings:
        print(f"  warning: {w}", file=sys.stderr)
    print(f"wrote {len(cals)} cameras to {args.out}")
    if args.figure:
        from gateway.report.calibration import write_calibration_figure  # needs matplotlib

        obs = wand_observations(samples, cams, result.points, result.cameras)
        print(f"drew {write_calibration_figure(Path(args.figure), obs, cals)}")
    return 0


def wand_observations(
    samples: list[WandSample],
    intrinsics: dict[int, CameraModel],
    points: Any,
    cameras: dict[int, CameraModel],
) -> list[Any]:
    """Per calibrated camera, the wand points it saw (world, from the adjustment) and its
    pixels, as the calibration figure draws board points. `points` (N, 3) belongs, in order,
    to the samples with two or more views of cameras with intrinsics (as calibrate_wand
    takes them)."""
    from gateway.calibration.cameras import CameraObservations

    ids = {c for s in samples for c in s.pixels if c in intrinsics}
    multi = [s for s in samples if sum(c in ids for c in s.pixels) >= 2]
    if len(multi) != len(points):
        raise CommandError(f"wand figure: {len(points)} points for {len(multi)} samples")
    out = []
    for cid, cam in sorted(cameras.items()):
        rows = [(points[i], s.pixels[cid]) for i, s in enumerate(multi) if cid in s.pixels]
        if not rows:
            continue
        size = cam.image_size or DEFAULT_IMAGE_SIZE
        world = np.array([w for w, _ in rows], dtype=float)
        pixels = np.array([p for _, p in rows], dtype=float)
        out.append(CameraObservations(cid, size, world, pixels, ("wand",) * len(rows)))
    return out
