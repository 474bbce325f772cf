"""`wmsn-gateway report CAPTURE --cameras CAMERAS.json [--truth T] [--method M ...] --out DIR`.

Replays the capture once per method and gateway sync mode, through `replay`'s pipeline, and
writes DIR/report.html (self-contained), each figure as DIR/<name>.png and DIR/summary.json
with the summary table's numbers (docs/report.md lists the figures). With --measurements
MEAS.json the node map is calibrated and drawn against the truth file's nodes.

Needs matplotlib (the `report` extra: pip install 'wmsn-gateway[report]').
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from gateway.commands import CommandError
from gateway.geometry.triangulation import METHODS


def register(sub: Any) -> None:
    p: argparse.ArgumentParser = sub.add_parser(
        "report",
        help="replay a capture and write an HTML report with the paper's figures",
        description="Replay a capture with each fusion method and write report.html, the "
        "figures as PNG and summary.json.",
    )
    p.add_argument("capture", type=Path, help="capture (.wcap), raw dump or XCTU log")
    p.add_argument("--cameras", type=Path, required=True, help="CAMERAS.json")
    p.add_argument("--truth", type=Path, help="the emulator's truth file (emulate --truth)")
    p.add_argument(
        "--method",
        nargs="+",
        action="extend",
        choices=METHODS,
        help="fusion methods (default robust; repeat or list several)",
    )
    p.add_argument(
        "--sync",
        nargs="+",
        action="extend",
        choices=("coarse", "fine"),
        help="gateway time-sync modes to replay in (default fine, as replay)",
    )
    p.add_argument("--measurements", type=Path, help="MEAS.json: draw the node map")
    p.add_argument(
        "--nodemap-method", choices=("ours", "thesis"), default="ours", help="node map method"
    )
    p.add_argument("--out", type=Path, required=True, help="folder for report.html and figures")
    p.set_defaults(func=run)


def _json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CommandError(f"cannot read {what} {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise CommandError(f"{what} {path} is not JSON: {exc}") from None


def run(args: argparse.Namespace) -> int:
    from gateway.report import analysis

    try:
        from gateway.report import figures, html
    except ImportError as exc:
        raise CommandError(
            f"report needs matplotlib ({exc}); install it with pip install 'wmsn-gateway[report]'"
        ) from None
    from gateway.calibration.camera_files import CameraFileError, parse_cameras
    from gateway.emulator.truth import read_truth
    from gateway.io.capture import CaptureError, read_capture

    wall0 = time.monotonic()
    methods: list[str] = list(dict.fromkeys(args.method or ["robust"]))
    syncs: list[str] = list(dict.fromkeys(args.sync or ["fine"]))
    try:
        capture = read_capture(args.capture)
    except (CaptureError, OSError) as exc:
        raise CommandError(f"cannot read {args.capture}: {exc}") from None
    for d in capture.damages or ([capture.damage] if capture.damage else []):
        print(
            f"wmsn-gateway report: {args.capture}: {d}; replaying the intact records",
            file=sys.stderr,
        )
    cameras_doc = _json(args.cameras, "cameras file")
    try:
        cameras = parse_cameras(cameras_doc, str(args.cameras))
    except CameraFileError as exc:
        raise CommandError(str(exc)) from None
    truth = None
    if args.truth is not None:
        if not args.truth.is_file():
            raise CommandError(f"no such truth file: {args.truth}")
        try:
            truth = read_truth(args.truth)
        except (ValueError, KeyError, TypeError) as exc:
            msg = f"truth file {args.truth} is not an emulator truth file: {exc}"
            raise CommandError(msg) from None
    nodemap = None
    if args.measurements is not None:
        from gateway.calibration.nodemap import MeasurementsError, calibrate_nodes

        meas = _json(args.measurements, "measurements file")
        try:
            node_map = calibrate_nodes(meas, method=args.nodemap_method).to_json()
        except MeasurementsError as exc:
            raise CommandError(f"{args.measurements}: {exc}") from None
        node_truth = analysis.node_truth(args.truth) if args.truth is not None else {}
        nodemap = analysis.nodemap_against_truth(node_map, node_truth)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(f"cannot create {args.out}: {exc.strerror}") from None

    runs = [analysis.replay_run(capture, cameras, m, s) for s in syncs for m in methods]
    summary = analysis.summarize(runs, truth, cameras_doc, args.capture, nodemap)
    out = args.out
    node_sync = capture.meta.get("sync")
    sections: list[tuple[str, list[tuple[Path, str]]]] = []
    if truth is not None:
        sections.append(
            (
                "3D error",
                [
                    (figures.error_cdf(runs, truth, out / "error_cdf.png"), "3D error CDF"),
                    (figures.error_vs_time(runs, truth, out / "error_time.png"), "against time"),
                    (
                        figures.error_vs_views(runs, truth, out / "error_views.png"),
                        "against the number of views",
                    ),
                ],
            )
        )
    sections.append(
        (
            "Trajectory",
            [
                (
                    figures.trajectory_top(runs, truth, cameras, out / "trajectory_top.png"),
                    "top view",
                ),
                (figures.trajectory_xyz(runs, truth, out / "trajectory_xyz.png"), "x, y, z"),
            ],
        )
    )
    sections.append(
        (
            "Groups and time sync",
            [
                (figures.views_per_group(runs, out / "views_per_group.png"), "views per group"),
                (figures.t_u_cdf(runs, node_sync, out / "t_u_cdf.png"), "t^u per node"),
                (figures.latency(runs, out / "latency.png"), "latency key frame to pose"),
            ],
        )
    )
    sections.append(("Links", [(figures.links(runs[0], out / "links.png"), "per node")]))
    if nodemap is not None:
        sections.append(("Node map", [(figures.nodemap(nodemap, out / "nodemap.png"), "")]))
    notes = []
    if node_sync:
        notes.append(
            f"The capture's nodes ran {node_sync} sync: t^u of claimed timestamps is theirs "
            "whatever the gateway's mode; compare coarse and fine with one capture of each."
        )
    summary["figures"] = [p.name for _, figs in sections for p, _ in figs]
    html.write_report(
        out / "report.html", f"wmsn-gateway report: {args.capture.name}", summary,
        runs[0].nodes, sections, notes,
    )  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    print(
        f"wrote {out / 'report.html'}, {len(summary['figures'])} figures and summary.json "
        f"({len(runs)} replays) in {time.monotonic() - wall0:.1f} s"
    )
    for row in summary["runs"]:
        e = row.get("error_mm")
        err = (
            ""
            if not e or e["n"] == 0
            else f", error mean {e['mean']:.1f} mm, p90 {e['p90']:.1f} mm"
        )
        print(f"  {row['method']} ({row['sync']}): {row['poses']} poses{err}")
    return 0
