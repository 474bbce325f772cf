"""Each extension point has one registry, and every place that lists its names takes them
from there: the CLI's choices, the settings' validation, the API's request model."""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import get_args

import pytest

from gateway.api.models import NodeMapRequest
from gateway.calibration.nodemap import METHODS as NODEMAP_METHODS
from gateway.cli import build_parser
from gateway.config import Settings, load_settings
from gateway.emulator.scenarios import SCENARIOS
from gateway.geometry.triangulation import METHODS


def _choices(parser: argparse.ArgumentParser, *path: str) -> dict[str, tuple[str, ...]]:
    """The `choices` of every option of the (sub)command at `path`."""
    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return {
        a.option_strings[0]: tuple(a.choices)
        for a in parser._actions
        if a.option_strings and a.choices is not None
    }


@pytest.mark.parametrize("command", ["run", "demo", "replay"])
def test_every_fusion_method_is_a_choice_of_every_command(command: str) -> None:
    assert _choices(build_parser(), command)["--method"] == METHODS


@pytest.mark.parametrize("method", METHODS)
def test_every_fusion_method_is_accepted_by_run_and_replay_and_the_settings(
    method: str, tmp_path: Path
) -> None:
    parser = build_parser()
    assert parser.parse_args(["run", "--method", method]).method == method
    assert parser.parse_args(["replay", "x.wcap", "--method", method]).method == method
    assert load_settings(None, method=method).method == method
    assert get_args(Settings.model_fields["method"].annotation) == METHODS


def test_node_map_methods_come_from_their_registry() -> None:
    assert _choices(build_parser(), "calibrate", "nodes")["--method"] == NODEMAP_METHODS
    assert [NodeMapRequest(method=m).method for m in NODEMAP_METHODS] == list(NODEMAP_METHODS)


@pytest.mark.parametrize("command", ["demo", "emulate"])
def test_every_scenario_is_a_choice(command: str) -> None:
    assert _choices(build_parser(), command)["--scenario"] == tuple(sorted(SCENARIOS))


def test_a_scenario_unknown_to_the_registry_is_one_sentence(tmp_path: Path) -> None:
    env = {**os.environ, "WMSN_SCENARIO": "nowhere"}
    cmd = [sys.executable, "-m", "gateway", "run", "--db", str(tmp_path / "d.db")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env)
    assert done.returncode == 2
    assert "bad setting scenario" in done.stderr and "unknown scenario 'nowhere'" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr


def _table_names(doc: str, after: str, before: str) -> tuple[str, ...]:
    """The names in the first column (`name`) of the table between two headings' texts."""
    text = (Path(__file__).resolve().parents[2] / "docs" / doc).read_text(encoding="utf-8")
    section = text.split(after, 1)[1].split(before, 1)[0]
    return tuple(re.findall(r"(?m)^\| `([\w-]+)` \|", section))


def test_the_docs_tables_list_exactly_the_registered_names() -> None:
    assert _table_names("cameras.md", "## Fusion", "Every method works") == METHODS
    presets = _table_names("emulator.md", "the other presets", "| `name` |")
    assert sorted(presets) == sorted(SCENARIOS)
