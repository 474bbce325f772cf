"""`wmsn-gateway calibrate nodes MEAS.json [MEAS.json ...] --out NODEMAP.json [--method M]`.

Reads the nodes' measurements (docs/nodemap.md), from one file or merged from several (the
vision the gateway received, `GET /api/v1/nodemap/measurements`, and the ranges measured by
hand: XBee S2 radios cannot range), says what each file gave, calibrates the node map and
writes it.
`register_nodes(calib_sub)` adds the `nodes` sub-subcommand to the `calibrate` command's
subparsers; problems with the input become CommandError naming the field.
"""

from __future__ import annotations

import argparse
from typing import Any

from gateway.calibration.nodemap import DEFAULT_METHOD, METHODS
from gateway.commands import CommandError


def register_nodes(calib_sub: Any) -> None:
    p: argparse.ArgumentParser = calib_sub.add_parser(
        "nodes", help="node map (positions and headings) from ranging and vision measurements"
    )
    p.add_argument(
        "measurements",
        metavar="MEAS.json",
        nargs="+",
        help="measurements file(s), merged: e.g. the gateway's vision and hand-measured ranges",
    )
    p.add_argument(
        "--out", required=True, metavar="NODEMAP.json", help="where to write the node map"
    )
    p.add_argument(
        "--method",
        choices=METHODS,
        default=DEFAULT_METHOD,
        help=f"node-map method (default {DEFAULT_METHOD}; docs/nodemap.md)",
    )
    p.set_defaults(func=run_nodes)


def run_nodes(args: argparse.Namespace) -> int:
    from gateway.calibration.nodemap import MeasurementsError, calibrate_nodes
    from gateway.calibration.nodemap.measurements import (
        merge_documents,
        parse_measurements,
        read_document,
    )

    docs = []
    for path in args.measurements:
        try:
            docs.append((path, read_document(path)))
        except FileNotFoundError:
            raise CommandError(f"no such file: {path}") from None
        except MeasurementsError as exc:
            raise CommandError(f"{path}: {exc}") from None
    try:
        if len(docs) == 1:
            meas = parse_measurements(docs[0][1])
        else:
            merged, lines = merge_documents(docs)
            for line in lines:
                print(f"using {line}")
            meas = parse_measurements(merged)
    except MeasurementsError as exc:
        where = f"{args.measurements[0]}: " if len(docs) == 1 else ""
        raise CommandError(f"{where}{exc}") from None
    node_map = calibrate_nodes(meas, method=args.method)
    node_map.write(args.out)
    placed = int(sum(1 for p in node_map.positions if p[0] == p[0]))
    print(
        f"node map ({args.method}, {node_map.frame} frame): {placed} of {len(node_map.ids)} nodes "
        f"placed, {int(node_map.good.sum())} good -> {args.out}"
    )
    return 0
