"""deploy/wmsn-gateway.service as systemd itself judges it: `systemd-analyze security` (the
exposure score, offline, from the file alone) and `systemd-analyze verify` (syntax, known
settings, an executable ExecStart)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "deploy" / "wmsn-gateway.service"
ANALYZE = shutil.which("systemd-analyze")
pytestmark = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze is not installed (Debian package `systemd`)"
)
EXEC_START = re.compile(r"^ExecStart=(\S+)", re.MULTILINE)


def test_the_unit_is_rated_at_most_3_0_by_systemd_analyze_security() -> None:
    assert ANALYZE is not None
    out = subprocess.run(
        [ANALYZE, "security", "--offline=yes", "--no-pager", str(UNIT)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d)", out)
    assert m, out[-500:]
    assert float(m.group(1)) <= 3.0, out


def test_the_unit_verifies_with_the_documented_venv(tmp_path: Path) -> None:
    """verify also checks that ExecStart is executable, so the unit is verified with its
    /opt/wmsn-gateway/.venv replaced by the venv running this test, which the documented
    install steps build the same way (`python3 -m venv`, `pip install .`)."""
    assert ANALYZE is not None
    text = UNIT.read_text()
    m = EXEC_START.search(text)
    assert m, "no ExecStart="
    exe = Path(m.group(1))
    venv = exe.parents[1]
    assert f"python3 -m venv {venv}" in text, f"the install steps do not create {venv}"
    assert f"{venv}/bin/pip install ." in text, f"the install steps do not install into {venv}"
    here = Path(sys.executable).parent / exe.name
    assert here.is_file(), f"{here} missing: install the project into this venv (pip install -e .)"
    unit = tmp_path / UNIT.name
    unit.write_text(text.replace(str(exe), str(here)))
    done = subprocess.run([ANALYZE, "verify", str(unit)], capture_output=True, text=True)
    assert (done.returncode, done.stderr.strip(), done.stdout.strip()) == (0, "", "")
