"""Results a person would rather look at: reports with the paper's figures, CSV exports.

- `analysis`: the numbers (3D errors against the emulator's truth, t^u per node, link
  statistics, latency), from replayed poses and groups; no plotting, no I/O but reading files.
- `figures`: the figures as PNG files (matplotlib, the optional `report` extra).
- `html`: one self-contained report.html with the figures embedded.
- `calibration`: the figure of a camera calibration (cameras, fields of view, boards,
  residuals).
- `exports`: poses and groups as CSV, and back.

What this package does not do: run the pipeline (it calls `replay`'s), or change any result.
"""
