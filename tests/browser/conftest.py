"""Fixtures of the dashboard tests: `chrome`, a headless Chromium (see browser_harness.py)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from browser_harness import HAVE_CHROME, start_chrome


@pytest.fixture
def chrome(tmp_path: Path) -> Iterator[Any]:
    if not HAVE_CHROME:
        pytest.skip("Debian's chromium and chromium-driver are not installed")
    driver = start_chrome(tmp_path / "chrome-profile")
    try:
        yield driver
    finally:
        driver.quit()
