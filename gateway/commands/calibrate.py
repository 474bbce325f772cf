"""`wmsn-gateway calibrate`: the calibration commands, one sub-subcommand each.

`cameras` (calibrate_cameras.py) computes projection matrices from board observations;
`nodes` (calibrate_nodes.py, when present) computes the node map.
"""

from __future__ import annotations

import argparse
import importlib
from typing import Any

from gateway.commands.calibrate_cameras import register_cameras
from gateway.commands.calibrate_images import register_images
from gateway.commands.calibrate_wand import register_wand


def register(sub: Any) -> None:
    p: argparse.ArgumentParser = sub.add_parser(
        "calibrate", help="calibrate cameras from boards, or the node map"
    )
    calib_sub = p.add_subparsers(dest="calibrate_command", metavar="WHAT")
    calib_sub.required = True
    register_cameras(calib_sub)
    register_images(calib_sub)
    register_wand(calib_sub)
    try:
        nodes = importlib.import_module("gateway.commands.calibrate_nodes")
    except ModuleNotFoundError as exc:
        if exc.name != "gateway.commands.calibrate_nodes":
            raise
    else:
        nodes.register_nodes(calib_sub)
