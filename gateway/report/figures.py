"""The report's figures as PNG files, drawn with matplotlib (the optional `report` extra).

Each function takes the runs (gateway.report.analysis.Run) and what else it draws, writes one
PNG and returns its path. Figures are drawn with matplotlib's object API (`Figure`, the Agg
canvas), not pyplot: no global state, no display needed. Colours: one per run, in the order
given; one per node in the per-node figures.

The paper's figures they correspond to: error CDF (Figs. 5 and 8), trajectory against truth
(Figs. 6 and 9), views per group (Figs. 7 and 10), t^u per node (Figs. 11-13). What they do
not do: decide what is good or bad; they draw the numbers of `analysis`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gateway.emulator.truth import Truth
from gateway.report.analysis import Run, node_t_u_ms, pose_errors_mm, t_u_ms

DPI = 100


def _new(width: float = 7.0, height: float = 4.2, rows: int = 1, cols: int = 1) -> Any:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    return path


def _legend(ax: Any, **kw: Any) -> None:
    """A legend, or "no data" on an axes nothing was drawn on."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)
    else:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)


def _cdf(ax: Any, values: np.ndarray, label: str, **kw: Any) -> None:
    x = np.sort(values)
    y = np.arange(1, x.size + 1) / x.size
    ax.step(x, y, where="post", label=label, **kw)


def error_cdf(runs: Sequence[Run], truth: Truth, path: Path) -> Path:
    """3D error CDF of every run, mean / median / p90 in the legend (paper Figs. 5 and 8)."""
    fig, axes = _new()
    ax = axes[0][0]
    for run in runs:
        _, err = pose_errors_mm(run.poses, truth)
        if err.size:
            label = (
                f"{run.label}: mean {err.mean():.1f}, median {np.percentile(err, 50):.1f}, "
                f"p90 {np.percentile(err, 90):.1f} mm (n={err.size})"
            )
            _cdf(ax, err, label)
    ax.set_xlabel("3D error (mm)")
    ax.set_ylabel("share of poses")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8, loc="lower right")
    ax.set_title("3D error against the truth")
    return _save(fig, path)


def error_vs_time(runs: Sequence[Run], truth: Truth, path: Path) -> Path:
    fig, axes = _new()
    ax = axes[0][0]
    for run in runs:
        kept, err = pose_errors_mm(run.poses, truth)
        ax.plot([p["t"] for p in kept], err, ".-", ms=3, lw=0.6, label=run.label)
    ax.set_xlabel("gateway time (s)")
    ax.set_ylabel("3D error (mm)")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8)
    ax.set_title("3D error against time")
    return _save(fig, path)


def error_vs_views(runs: Sequence[Run], truth: Truth, path: Path) -> Path:
    """Box plot of the error for each number of views, one box per run side by side."""
    fig, axes = _new()
    ax = axes[0][0]
    width = 0.8 / max(len(runs), 1)
    counts: set[int] = set()
    for k, run in enumerate(runs):
        kept, err = pose_errors_mm(run.poses, truth)
        by_n: dict[int, list[float]] = {}
        for p, e in zip(kept, err, strict=True):
            by_n.setdefault(len(p["views"]), []).append(float(e))
        ns = sorted(by_n)
        counts.update(ns)
        if ns:
            pos = [n - 0.4 + width * (k + 0.5) for n in ns]
            bp = ax.boxplot(
                [by_n[n] for n in ns], positions=pos, widths=width * 0.9, patch_artist=True
            )
            colour = f"C{k}"
            for box in bp["boxes"]:
                box.set_facecolor(colour)
                box.set_alpha(0.5)
            ax.plot([], [], "s", color=colour, label=run.label)
    ax.set_xticks(sorted(counts))
    ax.set_xticklabels([str(n) for n in sorted(counts)])
    ax.set_xlabel("views in the pose")
    ax.set_ylabel("3D error (mm)")
    ax.grid(alpha=0.3, axis="y")
    _legend(ax, fontsize=8)
    ax.set_title("3D error against the number of views")
    return _save(fig, path)


def _truth_track(truth: Truth, robot: int, t0: float, t1: float) -> np.ndarray:
    ts = np.asarray(truth.times.get(robot, []))
    ps = np.asarray(truth.positions.get(robot, []))
    if ts.size == 0:
        return np.zeros((0, 4))
    keep = (ts >= t0) & (ts <= t1)
    return np.column_stack([ts[keep], ps[keep]])


def trajectory_top(
    runs: Sequence[Run],
    truth: Truth | None,
    cameras: Mapping[int, Any],
    path: Path,
) -> Path:
    """Top view: poses of every run, the truth, and the camera centres (paper Figs. 6, 9)."""
    fig, axes = _new(6.5, 6.0)
    ax = axes[0][0]
    span = [p["t"] for run in runs for p in run.poses]
    for k, run in enumerate(runs):
        xy = np.asarray([p["position"][:2] for p in run.poses]).reshape(-1, 2)
        ax.plot(xy[:, 0], xy[:, 1], ".", ms=3, color=f"C{k}", label=f"poses, {run.label}")
    if truth is not None and span:
        for robot in sorted(truth.times):
            tr = _truth_track(truth, robot, min(span), max(span))
            ax.plot(tr[:, 1], tr[:, 2], "-", color="k", lw=1, label=f"truth, robot {robot}")
    for cid, cam in sorted(cameras.items()):
        c = cam.center
        d = cam.viewing_direction
        ax.plot(c[0], c[1], "s", color="0.35")
        ax.annotate(
            "",
            (c[0] + 0.4 * d[0], c[1] + 0.4 * d[1]),
            (c[0], c[1]),
            arrowprops={"arrowstyle": "->"},
        )
        ax.annotate(f"cam {cid}", (c[0], c[1]), textcoords="offset points", xytext=(4, 4))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8, loc="best")
    ax.set_title("Trajectory, top view")
    return _save(fig, path)


def trajectory_xyz(runs: Sequence[Run], truth: Truth | None, path: Path) -> Path:
    """x, y and z against time, poses of every run and the truth."""
    fig, axes = _new(7.0, 6.5, rows=3)
    span = [p["t"] for run in runs for p in run.poses]
    for i, name in enumerate("xyz"):
        ax = axes[i][0]
        for k, run in enumerate(runs):
            ax.plot(
                [p["t"] for p in run.poses],
                [p["position"][i] for p in run.poses],
                ".",
                ms=3,
                color=f"C{k}",
                label=run.label,
            )
        if truth is not None and span:
            for robot in sorted(truth.times):
                tr = _truth_track(truth, robot, min(span), max(span))
                ax.plot(tr[:, 0], tr[:, 1 + i], "-", color="k", lw=1, label=f"truth {robot}")
        ax.set_ylabel(f"{name} (m)")
        ax.grid(alpha=0.3)
    _legend(axes[0][0], fontsize=7, loc="best")
    axes[2][0].set_xlabel("gateway time (s)")
    axes[0][0].set_title("Position against time")
    return _save(fig, path)


def views_per_group(runs: Sequence[Run], path: Path) -> Path:
    """Histogram of views per group (first revisions), one bar set per sync mode."""
    fig, axes = _new()
    ax = axes[0][0]
    seen: dict[str, Run] = {}
    for run in runs:
        seen.setdefault(run.sync, run)  # groups do not depend on the fusion method
    width = 0.8 / max(len(seen), 1)
    for k, (sync, run) in enumerate(seen.items()):
        n = [len(g["views"]) for g in run.groups if not g["late"]]
        if not n:
            continue
        values, counts = np.unique(n, return_counts=True)
        ax.bar(values - 0.4 + width * (k + 0.5), counts, width, label=f"{sync} sync")
    ax.set_xlabel("views in the group")
    ax.set_ylabel("groups")
    ax.grid(alpha=0.3, axis="y")
    _legend(ax, fontsize=8)
    ax.set_title("Views per group")
    return _save(fig, path)


def t_u_cdf(runs: Sequence[Run], node_sync: str | None, path: Path) -> Path:
    """t^u as a CDF, overall and per node (paper Figs. 11-13); beside it, per gateway sync
    mode, the spread of the estimated sampling instants."""
    fig, axes = _new(10.0, 4.2, cols=2)
    run = runs[0]
    ax = axes[0][0]
    overall = t_u_ms(run.groups)
    if overall.size:
        _cdf(ax, overall, f"overall (mean {overall.mean():.2f} ms)", color="k", lw=2)
    for node, vals in node_t_u_ms(run.groups).items():
        if vals.size:
            _cdf(ax, vals, f"node {node} (mean {vals.mean():.2f} ms)", lw=1)
    sync_name = f"nodes in {node_sync} sync" if node_sync else "nodes' sync not recorded"
    ax.set_title(f"t^u of claimed timestamps ({sync_name})")
    ax.set_xlabel("ms")
    ax.set_ylabel("share of groups")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=7, loc="lower right")
    ax = axes[0][1]
    seen: dict[str, Run] = {}
    for r in runs:
        seen.setdefault(r.sync, r)
    for sync, r in seen.items():
        est = np.asarray(
            [g["spread_est_ms"] for g in r.groups if not g["late"] and len(g["views"]) >= 2]
        )
        if est.size:
            _cdf(ax, est, f"gateway {sync} sync (mean {est.mean():.2f} ms)")
    ax.set_title("spread of estimated sampling instants")
    ax.set_xlabel("ms")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8, loc="lower right")
    return _save(fig, path)


def latency(runs: Sequence[Run], path: Path) -> Path:
    """CDF of the latency from the key-frame instant to the pose."""
    fig, axes = _new()
    ax = axes[0][0]
    seen: dict[str, Run] = {}
    for r in runs:
        seen.setdefault(r.sync, r)
    for sync, r in seen.items():
        lat = np.asarray([p["latency_s"] for p in r.poses])
        if lat.size:
            _cdf(ax, lat, f"{sync} sync: median {np.median(lat):.2f} s, max {lat.max():.2f} s")
    ax.set_xlabel("key frame to pose (s, gateway time)")
    ax.set_ylabel("share of poses")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8, loc="lower right")
    ax.set_title("Latency")
    return _save(fig, path)


def links(run: Run, path: Path) -> Path:
    """Per node: reports received and lost (estimated), duplicates, beacon retries/failures."""
    fig, axes = _new(8.0, 4.2)
    ax = axes[0][0]
    ids = [n["node"] for n in run.nodes]
    x = np.arange(len(ids))
    keys = ("reports", "lost_reports", "duplicates", "beacon_retries", "beacons_failed")
    width = 0.8 / len(keys)
    for k, key in enumerate(keys):
        vals = [n[key] for n in run.nodes]
        ax.bar(x - 0.4 + width * (k + 0.5), vals, width, label=key.replace("_", " "))
    ax.set_xticks(x)
    ax.set_xticklabels([str(i) for i in ids])
    ax.set_xlabel("node")
    ax.set_ylabel("count")
    ax.grid(alpha=0.3, axis="y")
    _legend(ax, fontsize=8)
    ax.set_title("Link statistics per node (lost: expected from the report period)")
    return _save(fig, path)


def nodemap(nm: Mapping[str, Any], path: Path) -> Path:
    """The node map aligned to the truth: estimates (green good, red bad) with headings,
    truth as hollow circles, a line from each estimate to its true position (residual)."""
    fig, axes = _new(6.5, 6.0)
    ax = axes[0][0]
    for n in nm["nodes"]:
        true = n.get("true_position")
        if true is not None:
            ax.plot(true[0], true[1], "o", mfc="none", mec="0.4", ms=7)
            th = n.get("true_heading")
            if th is not None:
                tip = (true[0] + 0.3 * math.cos(th), true[1] + 0.3 * math.sin(th))
                ax.annotate("", tip, tuple(true), arrowprops={"arrowstyle": "-", "color": "0.6"})
        pos = n.get("aligned_position")
        if pos is None:
            continue
        colour = "tab:green" if n["good"] else "tab:red"
        ax.plot(pos[0], pos[1], "o", color=colour, ms=4)
        if true is not None:
            ax.plot([pos[0], true[0]], [pos[1], true[1]], "-", color=colour, lw=0.8)
        h = n.get("aligned_heading")
        if h is not None and math.isfinite(h):
            ax.annotate(
                "",
                (pos[0] + 0.3 * math.cos(h), pos[1] + 0.3 * math.sin(h)),
                (pos[0], pos[1]),
                arrowprops={"arrowstyle": "->", "color": colour, "lw": 0.8},
            )
    ax.plot([], [], "o", color="tab:green", label="good")
    ax.plot([], [], "o", color="tab:red", label="bad")
    ax.plot([], [], "o", mfc="none", mec="0.4", label="truth (grey line: true heading)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8)
    ax.set_title(f"Node map ({nm['method']}) against the truth")
    return _save(fig, path)
