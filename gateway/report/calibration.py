"""The figure of a camera calibration (`calibrate cameras ... --figure room.png`).

Three panels: the room from above and from the side (x-z) with each camera's centre, viewing
direction and field of view (a wedge between the rays through the middles of the image's
left and right edges from above, top and bottom edges from the side), and the board points
the cameras saw; then the reprojection residual of every board point, per camera, as a box
plot with its RMS.

`edge_rays` is plain numpy (no matplotlib), the construction the dashboard draws in
JavaScript. What it does not do: judge a calibration; the numbers are
`calibrate cameras`' own (RMS over all points of the camera).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gateway.calibration.cameras import CameraCalibration, CameraObservations
from gateway.geometry.camera import CameraModel


def edge_rays(cam: CameraModel, image_size: tuple[int, int]) -> Any:
    """(4, 3) unit world rays through the middles of the image's left, right, top and bottom
    edges: the left/right pair bounds the horizontal field of view, top/bottom the vertical."""
    w, h = image_size
    mids = np.array([[0.0, h / 2], [w, h / 2], [w / 2, 0.0], [w / 2, h]])
    return cam.rays(mids)


def residuals_px(cal: CameraCalibration, obs: CameraObservations) -> Any:
    """(N,) distance in pixels between each observed board point and its reprojection."""
    proj = cal.camera.project(obs.world)
    return np.linalg.norm(proj - obs.pixels, axis=1)


def write_calibration_figure(
    path: Path,
    observations: Sequence[CameraObservations],
    calibrations: Mapping[int, CameraCalibration],
    reach: float = 1.5,
) -> Path:
    """Draw the calibration figure into `path` (PNG, or any format matplotlib knows by the
    file's suffix); fields of view are drawn `reach` metres along their edge rays."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15, 5.2), dpi=100, layout="constrained")
    top, side, res = fig.subplots(1, 3, width_ratios=[1.0, 1.0, 0.9])
    by_id = {o.camera_id: o for o in observations}
    boards: dict[str, list[Any]] = {}
    for o in observations:
        for name, p in zip(o.boards, o.world, strict=True):
            boards.setdefault(name, []).append(p)
    for k, (name, pts) in enumerate(sorted(boards.items())):
        a = np.unique(np.round(np.asarray(pts), 6), axis=0)
        top.plot(a[:, 0], a[:, 1], ".", ms=2, color=f"C{k + 4}", label=f"board {name}")
        side.plot(a[:, 0], a[:, 2], ".", ms=2, color=f"C{k + 4}")
    residuals = []
    for k, (cid, cal) in enumerate(sorted(calibrations.items())):
        cam = cal.camera
        colour = f"C{k % 4}"
        c, d = cam.center, cam.viewing_direction
        size = cam.image_size or by_id[cid].image_size
        rays = edge_rays(cam, size)
        for ax, (i, j), pair in ((top, (0, 1), rays[:2]), (side, (0, 2), rays[2:])):
            ax.plot(c[i], c[j], "s", color=colour, ms=7)
            ax.annotate(f"cam {cid}", (c[i], c[j]), textcoords="offset points", xytext=(5, 5))
            ax.annotate(
                "",
                (c[i] + 0.8 * d[i], c[j] + 0.8 * d[j]),
                (c[i], c[j]),
                arrowprops={"arrowstyle": "->", "color": colour, "lw": 1.5},
            )
            a, b = (c + reach * pair[0]), (c + reach * pair[1])
            label = f"cam {cid} field of view" if ax is top else None
            ax.fill([c[i], a[i], b[i]], [c[j], a[j], b[j]], color=colour, alpha=0.12, label=label)
        if cid in by_id:
            residuals.append((cid, residuals_px(cal, by_id[cid]), cal.rms_px))
    for ax, ylabel, title in (
        (top, "y (m)", "Top view: cameras, fields of view, boards"),
        (side, "z (m)", "Side view (x, z)"),
    ):
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.set_title(title)
    top.legend(fontsize=7, loc="best")
    if residuals:
        res.boxplot([r for _, r, _ in residuals], showfliers=True)
        res.set_xticks(range(1, len(residuals) + 1))
        res.set_xticklabels([f"cam {cid}\nrms {rms:.2f}" for cid, _, rms in residuals])
    res.set_ylabel("reprojection residual (px)")
    res.grid(alpha=0.3, axis="y")
    res.set_title("Reprojection residuals of the board points")
    fig.savefig(path)
    return path
