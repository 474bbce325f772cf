"""Fixtures of the report tests: one emulated 120 s paper-room1 run (report_rooms.py), made
once per session."""

from __future__ import annotations

import pytest
from report_rooms import Room, make_room1


@pytest.fixture(scope="session")
def room1(tmp_path_factory: pytest.TempPathFactory) -> Room:
    return make_room1(tmp_path_factory.mktemp("room1"))
