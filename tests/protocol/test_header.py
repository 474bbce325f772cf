"""The firmware's C header is generated from protocol.layout and must be current."""

from __future__ import annotations

import subprocess
import sys

from protocol import gen_header
from protocol import layout as L


def test_committed_header_is_current() -> None:
    assert gen_header.HEADER_PATH.read_text() == gen_header.render(), (
        "firmware/arduino/src/wmsn_protocol.h is stale: run python -m protocol.gen_header"
    )


def test_check_mode_fails_on_a_stale_header(tmp_path) -> None:  # type: ignore[no-untyped-def]
    stale = tmp_path / "wmsn_protocol.h"
    stale.write_text(
        gen_header.render().replace("#define WMSN_VERSION 1", "#define WMSN_VERSION 9")
    )
    args = [sys.executable, "-m", "protocol.gen_header", "--check", "--out", str(stale)]
    assert subprocess.run(args, capture_output=True).returncode == 1
    stale.write_text(gen_header.render())
    assert subprocess.run(args, capture_output=True).returncode == 0


def test_header_offsets_match_layout() -> None:
    text = gen_header.render()
    assert f"#define WMSN_DR_OFF_KF0_TIME_MS {L.DETECTION_HEADER.offsets()['kf0_time_ms']} " in text
    assert "#define WMSN_DETECTION_REPORT_SIZE 72\n" in text
    assert "#define WMSN_BLOCK_X_SHIFT 39\n" in text
