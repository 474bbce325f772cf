"""`wmsn-gateway demo`: run the gateway against the emulator (filled in as the pipeline grows)."""

from __future__ import annotations

import argparse
from typing import Any


def register(sub: Any) -> None:
    p: argparse.ArgumentParser = sub.add_parser(
        "demo", help="run the gateway on an emulated room and print poses"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    print("wmsn-gateway demo: the emulator and pipeline are not built yet.")
    return 0
