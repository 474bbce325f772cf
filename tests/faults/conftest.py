"""Fixtures of the fault tests: `coordinator`, a pty the test plays the XBee coordinator on."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from gateway_process import Coordinator


@pytest.fixture
def coordinator() -> Iterator[Coordinator]:
    c = Coordinator()
    try:
        yield c
    finally:
        c.close()
