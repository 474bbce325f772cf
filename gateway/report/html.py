"""report.html: one self-contained file, the summary table first, then the figures.

Figures are embedded as base64 `data:` PNGs and the style sheet is inline, so the file opens
offline and can be mailed on its own; it loads nothing. The tables show the numbers of
`summary.json` (gateway.report.analysis.summarize) and nothing else.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5rem auto; max-width: 70rem; color: #222; }
h1 { font-size: 1.4rem; } h2 { font-size: 1.1rem; margin-top: 2rem; }
table { border-collapse: collapse; font-size: .85rem; margin: .5rem 0; }
td, th { padding: .2rem .6rem; border-bottom: 1px solid #ddd; text-align: right; }
th { background: #f2f4f7; } td:first-child, th:first-child { text-align: left; }
figure { margin: 1rem 0; } figcaption { font-size: .85rem; color: #555; }
img { max-width: 100%; border: 1px solid #eee; }
p.note { font-size: .85rem; color: #555; }
"""


def _fmt(v: Any, digits: int = 1) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return html.escape(str(v))


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], ident: str) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table id="{ident}"><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>'


def summary_table(summary: Mapping[str, Any]) -> str:
    head = ["method", "sync", "poses", "coverage", "views (mean)", "error mean (mm)"]
    head += ["median (mm)", "p90 (mm)", "max (mm)", "t^u mean (ms)", "t^u p90 (ms)"]
    head += ["latency median (s)", "lost reports", "duplicates"]
    rows = []
    for r in summary["runs"]:
        e = r.get("error_mm") or {}
        rows.append(
            [
                _fmt(r["method"]),
                _fmt(r["sync"]),
                _fmt(r["poses"]),
                _fmt(None if r["coverage"] is None else 100 * r["coverage"], 1) + " %",
                _fmt(r["views_mean"], 2),
                _fmt(e.get("mean")),
                _fmt(e.get("median")),
                _fmt(e.get("p90")),
                _fmt(e.get("max")),
                _fmt(r["t_u_ms"]["mean"], 2),
                _fmt(r["t_u_ms"]["p90"], 2),
                _fmt(r["latency_s"]["median"], 2),
                _fmt(r["lost_reports"]),
                _fmt(r["duplicates"]),
            ]
        )
    return _table(head, rows, "summary")


def calibration_table(cal: Mapping[str, Any]) -> str:
    rows = [
        [
            _fmt(cal["cameras"]),
            _fmt(cal["rms_px_mean"], 3),
            _fmt(cal["rms_px_max"], 3),
            _fmt(cal["world_error_mm_mean"], 2),
        ]
    ]
    head = ["cameras", "rms mean (px)", "rms max (px)", "world error mean (mm)"]
    return _table(head, rows, "calibration")


def links_table(nodes: Sequence[Mapping[str, Any]]) -> str:
    keys = ["node", "reports", "expected_reports", "lost_reports", "duplicates"]
    keys += ["beacons_sent", "beacons_delivered", "beacons_failed", "beacon_retries", "reboots"]
    rows = [[_fmt(n[k]) for k in keys] for n in nodes]
    return _table([k.replace("_", " ") for k in keys], rows, "links")


def nodemap_table(nm: Mapping[str, Any]) -> str:
    s = nm["score"]
    rows = [
        [
            _fmt(nm["method"]),
            _fmt(s["nodes"]),
            _fmt(s["placed"]),
            _fmt(s["good"]),
            _fmt(s["error_m"]["mean"], 3),
            _fmt(s["error_m"]["median"], 3),
            _fmt(s["error_m"]["max"], 3),
            _fmt(s["heading_error_deg"]["median"], 1),
        ]
    ]
    head = ["method", "nodes", "placed", "good", "error mean (m)", "median (m)", "max (m)"]
    head += ["heading error median (°)"]
    return _table(head, rows, "nodemap")


def _img(path: Path, caption: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (
        f'<figure id="fig-{path.stem}"><img alt="{html.escape(caption)}" '
        f'src="data:image/png;base64,{data}"><figcaption>{html.escape(caption)} '
        f"({html.escape(path.name)})</figcaption></figure>"
    )


def write_report(
    path: Path,
    title: str,
    summary: Mapping[str, Any],
    nodes: Sequence[Mapping[str, Any]],
    figures: Sequence[tuple[str, Sequence[tuple[Path, str]]]],
    notes: Sequence[str] = (),
) -> None:
    """Write report.html: `figures` is a list of (section heading, [(png, caption), ...])."""
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>{html.escape(title)}</title><style>{STYLE}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        "<h2>Summary</h2>",
        summary_table(summary),
        "<p class='note'>Errors: 3D distance from the truth at the pose's time, final revision "
        "of each pose. Coverage: poses per key-frame instant of the capture and robot. t^u: "
        "spread of claimed timestamps in groups of 2+ views. Lost reports: expected from each "
        "node's report period between its first and last message, minus those received.</p>",
        "<h2>Calibration</h2>",
        calibration_table(summary["calibration"]),
    ]
    if "nodemap" in summary:
        parts += ["<h2>Node map</h2>", nodemap_table(summary["nodemap"])]
    parts += [f"<p class='note'>{html.escape(n)}</p>" for n in notes]
    for heading, figs in figures:
        parts.append(f"<h2>{html.escape(heading)}</h2>")
        parts += [_img(p, c) for p, c in figs]
        if heading.startswith("Links"):
            parts.append(links_table(nodes))
    parts.append("</body></html>\n")
    path.write_text("\n".join(parts), encoding="utf-8")
