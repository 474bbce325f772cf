"""Node-map benchmark: the thesis scenario (chapter 4) for both methods, then scale.

Thesis scenario: 10 x 10 grid, unit spacing r, Gaussian placement error 5..30 % of r, radio
range 1.95 r, vision range 2.1 / 3.1 / 4.1 r, 2 % ranging error, --seeds seeds each. Prints,
per method and setting: share of nodes placed with the correct ID, share of maps fully correct,
share of good nodes, mean map MSE (r^2, after the best rigid alignment to truth) over seeds,
median heading error, mean run time; and the ratio of ours' run time to the thesis' (same
process, the thesis method is the baseline). Scale: 100 (10 x 10), 1,000 (40 x 25) and
10,000 (100 x 100) nodes at the same density, `ours` only (calibration time from parsed
measurements), and the ratio of the 10,000-node time to the 1,000-node time of the same run
(issue's must-hold: at most 11 x and at most 20 s, with every node correct).

    python bench/bench_nodemap.py --scale-only --scale 1000,10000 --cpu-time

    python bench/bench_nodemap.py --quick            # 3 seeds, 10 % and 25 %, vision 3.1
    python bench/bench_nodemap.py                    # full: 20 seeds, all errors and ranges
    python bench/bench_nodemap.py --scale-only

One core: BLAS threads are limited to one before numpy loads (the machine is shared, and a
multi-threaded BLAS on the small per-node matrices is several times slower under load).
Columns: correct = mean share of nodes within r/2 of truth after the best rigid alignment;
maps ok = seeds where every node is; good = mean share of good nodes; MSE med = median map
MSE over seeds; MSE ok = mean MSE over the maps ok; <=.002 / <=.005 = maps ok with MSE at most
that; head = median over seeds of the median heading error; time = mean seconds per run.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import TypedDict  # noqa: E402

import numpy as np  # noqa: E402

from gateway.calibration.nodemap import calibrate_nodes, parse_measurements  # noqa: E402
from gateway.calibration.nodemap.association import associate_thesis  # noqa: E402
from gateway.calibration.nodemap.idmap import RangeGraph  # noqa: E402
from gateway.calibration.nodemap.measurements import Measurements  # noqa: E402
from gateway.calibration.nodemap.metrics import score_local_map, score_map  # noqa: E402
from gateway.calibration.nodemap.nodemap import build_local_map, estimate_unit  # noqa: E402
from gateway.emulator.grid_world import generate_grid  # noqa: E402

# Thesis Table 7 (vision 3.1 r): global-map MSE and outcome per placement error.
THESIS_TABLE7 = {
    0.05: "0.03 correct",
    0.10: "0.031 correct",
    0.15: "0.033 correct",
    0.20: "0.046 correct",
    0.25: "2.38 incorrect",
}


def run_setting(
    method: str, err: float, vr: float, seeds: int, vision_error: tuple[float, float]
) -> dict[str, float]:
    rows = []
    for seed in range(seeds):
        w = generate_grid(seed, placement_error=err, vision_range=vr, **vision_noise(vision_error))
        meas = parse_measurements(w.measurements())
        t0 = time.perf_counter()
        nm = calibrate_nodes(meas, method=method)
        dt = time.perf_counter() - t0
        s = score_map(nm.positions, nm.headings, w.truth.positions, w.truth.headings, 1.0)
        rows.append(
            (s.share_correct, s.map_correct, nm.good.mean(), s.mse_r2, s.heading_median_deg, dt)
        )
    a = np.array(rows, dtype=np.float64)
    ok = a[:, 1] > 0
    return {
        "correct": float(a[:, 0].mean()),
        "maps_ok": int(ok.sum()),
        "good": float(a[:, 2].mean()),
        "mse_median": float(np.median(a[:, 3])),
        "mse_ok": float(a[ok, 3].mean()) if ok.any() else float("nan"),
        "ok_le_002": int((ok & (a[:, 3] <= 0.002)).sum()),
        "ok_le_005": int((ok & (a[:, 3] <= 0.005)).sum()),
        "ok_002_1deg": int((ok & (a[:, 3] <= 0.002) & (a[:, 4] <= 1.0)).sum()),
        "heading": float(np.nanmedian(a[:, 4])),
        "time": float(a[:, 5].mean()),
    }


# Thesis Tables 2 and 3: true MSE of base node 55's local map, 10 % placement error, radio 2 r.
THESIS_TABLE23 = {3.1: 0.0176, 4.1: 0.0293}


class VisionNoise(TypedDict):
    """The vision-error keyword arguments of generate_grid."""

    vision_range_error: float
    vision_bearing_error: float


def vision_noise(vision_error: tuple[float, float]) -> VisionNoise:
    return {
        "vision_range_error": vision_error[0],
        "vision_bearing_error": float(np.radians(vision_error[1])),
    }


def table2(seeds: int, vision_error: tuple[float, float]) -> None:
    """The thesis' Tables 2-3 on our grid: node 55's local map (the thesis' association on its
    vision map) against truth, 10 % error, radio 2 r. Scored by one rigid fit WITHOUT
    reflection (a mirrored map is a wrong map), with the share of IDs at the right place; the
    MSE of a fit that may mirror the map (what this measure used to be) is printed beside."""
    for vr, reported in THESIS_TABLE23.items():
        scores = []
        for seed in range(seeds):
            w = generate_grid(
                seed,
                placement_error=0.10,
                radio_range=2.0,
                vision_range=vr,
                **vision_noise(vision_error),
            )
            meas = parse_measurements(w.measurements())
            graph = RangeGraph.from_measurements(meas)
            k = int(np.flatnonzero(meas.ids == 55)[0])
            lm = build_local_map(
                meas, graph, k, associate_thesis, estimate_unit(meas, graph), refine=True
            )
            assert lm is not None
            scores.append(score_local_map(lm.xy, w.truth.positions[lm.ids], 1.0))
        mse = np.array([s.mse_r2 for s in scores])
        share = np.array([s.share_correct for s in scores])
        print(
            f"table 2/3: vision {vr} r, vision error {vision_error[0]:.0%} / {vision_error[1]:g} deg, "
            f"{seeds} seeds: node 55 local map true MSE (no reflection) mean {mse.mean():.4f} "
            f"median {np.median(mse):.4f} r^2, IDs correct mean {share.mean():.1%}, "
            f"seeds with >= 90 % IDs correct {(share >= 0.9).sum()}/{seeds}, "
            f"mirrored {sum(s.mirrored for s in scores)}/{seeds}; "
            f"MSE allowing reflection {np.mean([s.mse_reflect_r2 for s in scores]):.4f} r^2 "
            f"(thesis {reported})",
            flush=True,
        )
        print(
            "  per seed (IDs correct / MSE r^2): "
            + ", ".join(f"{s.share_correct:.0%}/{s.mse_r2:.3f}" for s in scores),
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--errors", default="0.05,0.10,0.15,0.20,0.25,0.30")
    ap.add_argument("--vision", default="2.1,3.1,4.1")
    ap.add_argument("--methods", default="thesis,ours")
    ap.add_argument("--quick", action="store_true", help="3 seeds, errors 0.10,0.25, vision 3.1")
    ap.add_argument("--scale-only", action="store_true")
    ap.add_argument("--no-scale", action="store_true")
    ap.add_argument(
        "--scale",
        type=lambda v: [int(x) for x in v.split(",")],
        default=[100, 1000, 10000],
        help="node counts of the scale runs, each one of " + ", ".join(map(str, SCALE_GRIDS)),
    )
    ap.add_argument(
        "--vision-error",
        type=lambda v: tuple(float(x) for x in v.split(",")),
        default=(0.02, 1.0),
        help="vision range error (relative) and bearing error (degrees), default 0.02,1; "
        "0.04,3 reproduces the thesis' Table 2",
    )
    ap.add_argument(
        "--table2", action="store_true", help="only the thesis' Tables 2-3 local-map MSE"
    )
    ap.add_argument(
        "--cpu-time", action="store_true", help="scale runs timed in CPU seconds (loaded machine)"
    )
    args = ap.parse_args()
    if args.table2:
        table2(args.seeds, args.vision_error)
        return
    if args.quick:
        args.seeds, args.errors, args.vision = 3, "0.10,0.25", "3.1"
    errors = [float(e) for e in args.errors.split(",")]
    visions = [float(v) for v in args.vision.split(",")]
    methods = args.methods.split(",")
    if not args.scale_only:
        print(
            f"{'method':7} {'err':>4} {'Rv':>4} {'correct':>8} {'maps ok':>8} {'good':>5} "
            f"{'MSE med':>8} {'MSE ok':>8} {'<=.002':>6} {'<=.005':>6} {'+1deg':>5} {'head deg':>8} "
            f"{'time s':>7}  thesis Table 7",
            flush=True,
        )
        for vr in visions:
            for err in errors:
                res = {}
                for method in methods:
                    r = run_setting(method, err, vr, args.seeds, args.vision_error)
                    res[method] = r
                    print(
                        f"{method:7} {err:4.2f} {vr:4.1f} {r['correct']:8.3f} "
                        f"{r['maps_ok']:>4}/{args.seeds:<3} {r['good']:5.2f} {r['mse_median']:8.4f} "
                        f"{r['mse_ok']:8.4f} {r['ok_le_002']:>6} {r['ok_le_005']:>6} "
                        f"{r['ok_002_1deg']:>5} {r['heading']:8.3f} {r['time']:7.2f}  "
                        f"{THESIS_TABLE7.get(err, '-') if vr == 3.1 else '-'}",
                        flush=True,
                    )
                if "thesis" in res and "ours" in res:
                    print(
                        f"        time ratio ours/thesis: {res['ours']['time'] / res['thesis']['time']:.2f}"
                    )
    if not args.no_scale:
        scale(args.scale, time.process_time if args.cpu_time else time.perf_counter)


# Node counts of the scale runs and their grids (columns, rows): one density (unit spacing).
SCALE_GRIDS = {100: (10, 10), 1000: (40, 25), 1024: (32, 32), 4900: (70, 70), 10000: (100, 100)}


def measurement_count(meas: Measurements) -> tuple[int, int]:
    """(ranges, vision rows) of one world's measurements."""
    return len(meas.edges), sum(v.shape[0] for v in meas.vision)


def scale(counts: list[int], clock: Callable[[], float]) -> None:
    """`ours` at each node count, seed 0, 10 % placement error; the time of each run as a
    ratio to the first, and 10,000 against 1,000 nodes when both ran."""
    times: dict[int, float] = {}
    work: dict[int, tuple[int, int]] = {}
    # An untimed 100-node run first: calibrate_nodes imports its method's module (and scipy's
    # spatial and sparse solvers) on its first call, a one-time 0.1-0.3 s that would otherwise
    # fall on the first timed run.
    cols, rows = SCALE_GRIDS[100]
    calibrate_nodes(parse_measurements(generate_grid(0, n=cols, rows=rows).measurements()), "ours")
    for count in counts:
        if count not in SCALE_GRIDS:
            raise SystemExit(
                f"--scale: {count} nodes is none of {', '.join(map(str, SCALE_GRIDS))}"
            )
        cols, rows = SCALE_GRIDS[count]
        w = generate_grid(0, n=cols, rows=rows, placement_error=0.10)
        meas = parse_measurements(w.measurements())
        t0 = clock()
        nm = calibrate_nodes(meas, method="ours")
        dt = clock() - t0
        times[count] = dt
        work[count] = measurement_count(meas)
        s = score_map(nm.positions, nm.headings, w.truth.positions, w.truth.headings, 1.0)
        first = times[counts[0]]
        print(
            f"scale ours {count:6d} nodes ({cols} x {rows}): {dt:7.2f} s "
            f"({dt / first:6.1f} x the {counts[0]}-node run), correct {s.share_correct:.4f}, "
            f"MSE {s.mse_r2:.5f} r^2, heading {s.heading_median_deg:.3f} deg; "
            f"per node {work[count][0] / count:.2f} ranges, {work[count][1] / count:.2f} "
            "vision rows",
            flush=True,
        )
    if 1000 in times and 10000 in times:
        # The machine is shared: its load drifts over a minute-long run. The 1,000-node run is
        # repeated after the 10,000-node one and the two are averaged, so a drift hits both.
        cols, rows = SCALE_GRIDS[1000]
        meas = parse_measurements(generate_grid(0, n=cols, rows=rows).measurements())
        t0 = clock()
        calibrate_nodes(meas, method="ours")
        again = clock() - t0
        small = (times[1000] + again) / 2
        ratio = times[10000] / small
        print(
            f"scale ours 10,000 / 1,000 nodes: {ratio:.2f} x ({times[10000]:.2f} s against "
            f"{small:.2f} s, the mean of {times[1000]:.2f} s before and {again:.2f} s after; "
            "must hold: at most 11 x and at most 20 s)",
            flush=True,
        )
        # What the ratio is measured against: a smaller grid has a larger share of nodes near
        # its edge, which see fewer neighbours, so 10 x the nodes is more than 10 x the
        # measurements (the 40 x 25 grid against the 100 x 100 one).
        (r1, v1), (r10, v10) = work[1000], work[10000]
        print(
            f"scale ours 10,000 / 1,000 nodes, measurements: {r10 / r1:.2f} x the ranges, "
            f"{v10 / v1:.2f} x the vision rows, {(r10 + v10) / (r1 + v1):.2f} x both; "
            f"time ratio / measurement ratio {ratio * (r1 + v1) / (r10 + v10):.3f} "
            "(1 = time linear in the measurements)",
            flush=True,
        )


if __name__ == "__main__":
    main()
