"""Camera calibration four ways against the emulator's truth: boards, images, wand, solvePnP.

For each room (paper-room1, paper-room2) and seed (1-5), with the same emulated cameras:

- boards: `calibrate cameras` on the emulator's OBS.json (board corners with 0.3 px noise and
  the true intrinsics, as before images existed);
- images: `emulate --calibration-images` renders the PIXY frames of the boards (placed, and
  20 hand-held views per camera), `calibrate images` -> OBS.json, `calibrate cameras`;
- wand: `emulate --session wand` (60 s walk, 4 floor points held 5 s each), `calibrate wand
  --intrinsics` with the boards' CAMERAS.json (its intrinsics are the true ones) and, as
  "wand/img", with the images' CAMERAS.json (intrinsics estimated from the frames);
- solvePnP: cv2.solvePnP (iterative) on the OBS.json board corners with the true intrinsics,
  the anchor.

Figures: camera centre error (mm) and orientation error (degrees) against the true cameras,
the RMS over a room's cameras, and the worst single camera's centre error; and the mean pose error (mm) of a 40 s replay (one robot on a
circle, robust fusion) with each set of cameras, against the truth (bench_fusion's Truth).

    python bench/bench_calibration.py [--seeds 1-5] [--rooms paper-room1,paper-room2] [--no-images]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_fusion import Truth, evaluate, replay, true_cameras

from gateway.calibration.camera_files import load_cameras
from gateway.cli import main as cli
from gateway.geometry.camera import CameraModel


def run(argv: list[str]) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        rc = cli(argv)
    if rc != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {rc}")
    return out.getvalue()


def solvepnp_cameras(obs: Path, truth_cams: list[CameraModel]) -> dict[int, CameraModel]:
    import cv2

    doc = json.loads(obs.read_text())
    pts = {b["name"]: np.array(b["points"]) for b in doc["boards"]}
    out = {}
    for c in doc["cameras"]:
        tc = truth_cams[c["id"] - 1]
        X, x = [], []
        for o in c["observations"]:
            for p, q in zip(pts[o["board"]], o["pixels"], strict=True):
                if q is not None:
                    X.append(p)
                    x.append(q)
        ok, rvec, tvec = cv2.solvePnP(np.array(X), np.array(x), tc.K, tc.dist_coeffs)
        assert ok
        R, _ = cv2.Rodrigues(rvec)
        out[c["id"]] = tc.with_extrinsics(R, tvec.reshape(3))
    return out


def errors(
    cams: dict[int, CameraModel], truth_cams: list[CameraModel]
) -> tuple[float, float, float]:
    """RMS centre error (mm), RMS orientation error (degrees) over the cameras, and the
    largest single camera's centre error (mm)."""
    dc, da = [], []
    for cid, cam in cams.items():
        tc = truth_cams[cid - 1]
        dc.append(1000 * float(np.linalg.norm(cam.center - tc.center)))
        Rd = cam.R @ tc.R.T
        da.append(float(np.degrees(np.arccos(np.clip((np.trace(Rd) - 1) / 2, -1, 1)))))
    return (
        float(np.sqrt(np.mean(np.square(dc)))),
        float(np.sqrt(np.mean(np.square(da)))),
        max(dc),
    )


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", default="1-5")
    ap.add_argument("--rooms", default="paper-room1,paper-room2")
    ap.add_argument("--no-images", action="store_true")
    args = ap.parse_args()
    a, _, b = args.seeds.partition("-")
    seeds = list(range(int(a), int(b or a) + 1))
    ways = ["solvePnP", "boards", "wand"] + ([] if args.no_images else ["images", "wand/img"])
    rows: dict[tuple[str, str], list[tuple[float, float, float, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for room in args.rooms.split(","):
            for seed in seeds:
                s = d / f"{room}-{seed}"
                s.mkdir()
                base = ["emulate", "--scenario", room, "--seed", str(seed), "--fast"]
                run(
                    [
                        *base,
                        "--duration",
                        "40",
                        "--capture",
                        str(s / "r.wcap"),
                        "--truth",
                        str(s / "r.truth"),
                        "--calibration-obs",
                        str(s / "obs.json"),
                    ]
                    + ([] if args.no_images else ["--calibration-images", str(s / "img")])
                )
                run(
                    [
                        *base,
                        "--session",
                        "wand",
                        "--capture",
                        str(s / "w.wcap"),
                        "--truth",
                        str(s / "w.truth"),
                        "--points",
                        str(s / "points.json"),
                    ]
                )
                truth_cams, _ = true_cameras(room, seed)
                run(["calibrate", "cameras", str(s / "obs.json"), "--out", str(s / "boards.json")])
                sets = {
                    "solvePnP": solvepnp_cameras(s / "obs.json", truth_cams),
                    "boards": load_cameras(s / "boards.json"),
                }
                run(
                    [
                        "calibrate",
                        "wand",
                        str(s / "w.wcap"),
                        "--points",
                        str(s / "points.json"),
                        "--intrinsics",
                        str(s / "boards.json"),
                        "--out",
                        str(s / "wand.json"),
                    ]
                )
                sets["wand"] = load_cameras(s / "wand.json")
                if not args.no_images:
                    run(["calibrate", "images", str(s / "img"), "--out", str(s / "img.obs")])
                    run(
                        [
                            "calibrate",
                            "cameras",
                            str(s / "img.obs"),
                            "--out",
                            str(s / "images.json"),
                        ]
                    )
                    sets["images"] = load_cameras(s / "images.json")
                    run(
                        [
                            "calibrate",
                            "wand",
                            str(s / "w.wcap"),
                            "--points",
                            str(s / "points.json"),
                            "--intrinsics",
                            str(s / "images.json"),
                            "--out",
                            str(s / "wandimg.json"),
                        ]
                    )
                    sets["wand/img"] = load_cameras(s / "wandimg.json")
                truth = Truth(s / "r.truth")
                for way in ways:
                    ce, oe, worst = errors(sets[way], truth_cams)
                    poses, _ = replay(s / "r.wcap", "coarse", sets[way], "robust")
                    pe = evaluate(poses, truth)["mean"]
                    rows.setdefault((room, way), []).append((ce, oe, pe, worst))
                    print(
                        f"{room} seed {seed} {way:9s} centre {ce:6.1f} mm (worst camera "
                        f"{worst:5.1f})  orientation {oe:.3f} deg  replay pose {pe:6.1f} mm",
                        flush=True,
                    )
    print()
    print(
        "| room | calibration | centre error mm (mean, max over seeds) | worst camera mm "
        "(max over seeds) | orientation deg | replay pose error mm | vs boards |"
    )
    print("|---|---|---|---|---|---|---|")
    for room in args.rooms.split(","):
        ref = statistics.fmean(r[2] for r in rows[(room, "boards")])
        for way in ways:
            r = rows[(room, way)]
            centre_errs = [x[0] for x in r]
            pe = statistics.fmean(x[2] for x in r)
            print(
                f"| {room} | {way} | {statistics.fmean(centre_errs):.1f}, {max(centre_errs):.1f} | "
                f"{max(x[3] for x in r):.1f} | {statistics.fmean(x[1] for x in r):.3f} | "
                f"{pe:.1f} | {pe / ref:.2f} x |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
