"""Fixtures of the fault tests: `coordinator`, a pty the test plays the XBee coordinator on, and
`broker`, a real Mosquitto (tests/mqtt/mqtt_broker.py, put on the path here)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from gateway_process import Coordinator

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "mqtt"))
from mqtt_broker import Broker, running_broker


@pytest.fixture
def coordinator() -> Iterator[Coordinator]:
    c = Coordinator()
    try:
        yield c
    finally:
        c.close()


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    with running_broker(tmp_path / "broker") as b:
        yield b
