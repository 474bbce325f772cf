"""How long `wmsn-gateway report` takes on a 120 s paper-room1 capture, against a baseline.

Makes the capture, truth and cameras with the real commands (`emulate --fast`, `calibrate
cameras`), then in this one process times: the baseline, one replay of the capture through
the pipeline (`gateway.report.analysis.replay_run`, what `replay --cameras` does), and the
whole `report` command (its replays, every figure, report.html, summary.json) for the default
method and for all five methods in both sync modes. Prints wall and CPU seconds and the ratio
of each report to the baseline replay.

    python bench/bench_report.py [--duration 120] [--seed 0]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from gateway.calibration.camera_files import load_cameras
from gateway.cli import main
from gateway.io.capture import read_capture
from gateway.report.analysis import replay_run


def timed(fn: Callable[[], object]) -> tuple[float, float]:
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def main_bench() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        cap, truth, obs, cams = d / "cap.wcap", d / "truth.jsonl", d / "obs.json", d / "cams.json"
        emu = ["emulate", "--scenario", "paper-room1", "--fast", "--duration", str(args.duration)]
        emu += ["--seed", str(args.seed), "--capture", str(cap), "--truth", str(truth)]
        assert main([*emu, "--calibration-obs", str(obs)]) == 0
        assert main(["calibrate", "cameras", str(obs), "--out", str(cams)]) == 0
        capture, cameras = read_capture(cap), load_cameras(cams)
        base = timed(lambda: replay_run(capture, cameras, "robust", "fine"))
        common = [str(cap), "--cameras", str(cams), "--truth", str(truth)]
        one = timed(lambda: main(["report", *common, "--out", str(d / "r1")]))
        every = ["--method", "ls", "rls", "ta", "taa", "robust", "--sync", "coarse", "fine"]
        ten = timed(lambda: main(["report", *common, *every, "--out", str(d / "r10")]))
    print(f"\n{args.duration:.0f} s paper-room1 capture, seed {args.seed}")
    print("| run | wall (s) | CPU (s) | wall / baseline |")
    print("|---|---|---|---|")
    for name, (w, c) in (
        ("baseline: one replay (robust, fine)", base),
        ("report, default (robust, fine)", one),
        ("report, 5 methods x 2 sync modes", ten),
    ):
        print(f"| {name} | {w:.2f} | {c:.2f} | {w / base[0]:.1f} |")


if __name__ == "__main__":
    main_bench()
