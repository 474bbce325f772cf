"""Bad input to the real `wmsn-gateway` command is one sentence on stderr and exit 2: the
config file that is not TOML (file, line, column), a log level or a scenario that does not
exist (from a flag or a WMSN_* variable: named as such), a grid too big for one-byte node
ids, a number that is not finite, a capture folder on a read-only disk or under a file, an
output file in a folder that does not exist. Never a traceback, never the whole usage.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
from gateway_process import tmpfs


def _gateway(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "gateway", *args]
    environ = {k: v for k, v in os.environ.items() if not k.startswith("WMSN_")}
    return subprocess.run(
        cmd, capture_output=True, text=True, timeout=120, env={**environ, **env}, cwd="/"
    )


def _one_sentence(done: subprocess.CompletedProcess[str], *expected: str) -> str:
    err = done.stderr.strip()
    assert done.returncode == 2, (done.returncode, err)
    assert "Traceback" not in err and "usage:" not in err, err
    assert len(err.splitlines()) == 1, err
    for text in expected:
        assert text in err, (text, err)
    return err


def test_a_config_file_that_is_not_toml_names_file_line_and_column(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[serial]\nbaud = 9600\nport = "/dev/ttyUSB0\n')
    done = _gateway("run", "--config", str(bad))
    _one_sentence(done, f"config file {bad} is not valid TOML", "at line 3, column 21")


def test_the_config_file_of_wmsn_config_is_checked_like_the_flag(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    done = _gateway("run", "--serial", "/dev/null", WMSN_CONFIG=str(missing))
    _one_sentence(done, f"config file {missing} (WMSN_CONFIG) does not exist")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("loglevel = 'INFO'\n")
    done = _gateway("doctor", "--config", str(unknown))
    _one_sentence(done, f"bad setting loglevel from config file {unknown}: no such setting")


def test_an_unknown_log_level_lists_the_valid_ones() -> None:
    done = _gateway("run", "--serial", "/dev/null", "--log-level", "LOUD")
    _one_sentence(done, "'LOUD'", "DEBUG, INFO, WARNING, ERROR, CRITICAL")
    done = _gateway("run", "--serial", "/dev/null", WMSN_LOG_LEVEL="chatty")
    _one_sentence(done, "the environment variable WMSN_LOG_LEVEL", "'chatty'")


def test_a_bad_scenario_in_the_environment_names_the_variable() -> None:
    done = _gateway("run", "--serial", "emulator", WMSN_SCENARIO="paper-room9")
    err = _one_sentence(done, "the environment variable WMSN_SCENARIO", "'paper-room9'")
    assert "paper-room1" in err  # the known ones
    done = _gateway("doctor", WMSN_SERIAL__BAUD="fast")
    _one_sentence(done, "bad setting serial.baud from the environment variable WMSN_SERIAL__BAUD")


def test_a_grid_beyond_one_byte_node_ids_says_the_limit(tmp_path: Path) -> None:
    cap = tmp_path / "grid.wcap"
    done = _gateway(
        "emulate", "--scenario", "thesis-grid", "--set", "grid_n=16", "--fast", "--duration",
        "1", "--capture", str(cap),
    )  # fmt: skip
    _one_sentence(done, "256 nodes", "node ids are 1..254")


@pytest.mark.parametrize(
    "args",
    [
        ("emulate", "--fast", "--duration", "nan", "--capture", "x.wcap"),
        ("replay", "--speed", "inf", "x.wcap"),
    ],
)
def test_a_number_that_is_not_finite_is_refused(args: tuple[str, ...]) -> None:
    _one_sentence(_gateway(*args), "must be a finite number")


@pytest.mark.parametrize("case", ["read-only folder", "missing under read-only", "under a file"])
def test_an_unusable_capture_folder_is_one_sentence_naming_it(tmp_path: Path, case: str) -> None:
    ctx: contextlib.AbstractContextManager[Path | None] = contextlib.nullcontext()
    if case == "under a file":
        (tmp_path / "file").write_text("x")
        folder, expected = tmp_path / "file" / "captures", "cannot be created: Not a directory"
    else:
        ctx = tmpfs(tmp_path / "ro", "1m", read_only=True)
        if case == "read-only folder":
            folder, expected = tmp_path / "ro", "cannot be written: it is on a read-only disk"
        else:
            folder, expected = tmp_path / "ro" / "captures", "cannot be created: Read-only"
    with ctx:
        done = _gateway(
            "run", "--serial", "/dev/null", "--db", str(tmp_path / "gw.sqlite3"),
            "--capture-dir", str(folder),
        )  # fmt: skip
    err = _one_sentence(done, f"capture folder {folder} {expected}")
    assert "HTTP server" not in err


def test_an_output_file_in_a_missing_folder_is_one_sentence_naming_it(tmp_path: Path) -> None:
    cap = tmp_path / "room.wcap"
    obs = tmp_path / "OBS.json"
    done = _gateway("emulate", "--fast", "--duration", "2", "--capture", str(cap))
    assert done.returncode == 0, done.stderr
    missing = tmp_path / "no" / "such"
    done = _gateway("replay", str(cap), "--groups", str(missing / "groups.jsonl"))
    _one_sentence(done, f"cannot use {missing / 'groups.jsonl'}: No such file or directory")
    done = _gateway(
        "emulate", "--fast", "--duration", "1", "--calibration-obs", str(missing / "OBS.json")
    )
    _one_sentence(done, f"cannot use {missing / 'OBS.json'}: No such file or directory")
    done = _gateway("emulate", "--fast", "--duration", "1", "--calibration-obs", str(obs))
    assert done.returncode == 0, done.stderr
    cams = tmp_path / "CAMERAS.json"
    done = _gateway(
        "calibrate", "cameras", str(obs), "--out", str(cams), "--figure", str(missing / "f.png")
    )
    _one_sentence(done, f"cannot use {missing / 'f.png'}")


@pytest.mark.parametrize(
    ("flag", "value", "setting"),
    [("--port", "99999", "http.port"), ("--baud", "-5", "serial.baud")],
)
def test_a_number_out_of_range_names_the_setting_and_flag(
    flag: str, value: str, setting: str
) -> None:
    done = _gateway("run", "--serial", "/dev/null", flag, value)
    _one_sentence(done, f"bad setting {setting} from the flag {flag}")
