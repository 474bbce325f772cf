"""The wand session: the user walks the helmet through the room, then holds it on floor marks.

For `calibrate wand` tests and benches (docs/emulator.md, "Wand session"). One helmet (robot 1,
signature 1) replaces the scenario's robots. Its path, in the scenario's first room:

1. `walk_s` (60 s) of waving: x, y on a Lissajous figure over `reach` (0.75) of the room's
   half-extents about its centre (periods 17 s and 23 s), height 1.1 m +- 0.45 m (period 7 s),
   so that the points fill a volume (a planar set would leave the essential matrices
   degenerate).
2. Then, for each of the `marks` (4) floor marks, a straight move of `move_s` (3 s) to the mark
   and a hold of `hold_s` (5 s): the wand (a rod of `wand_height`, 1.0 m, to the helmet's
   centre) stands on the mark. Marks are the corners of a rectangle at 0.55 of the room's
   half-extents about its centre, counter-clockwise from (-x, -y).

POINTS.json lists the helmet centres at the marks, in the order they are visited:
`{"points": [{"name": "P1", "position": [x, y, z]}, ...]}` (metres; z = wand_height).
The session then runs like `emulate --fast` (the same engine, beacons and capture) for
walk_s + marks (move_s + hold_s) seconds unless a duration is given.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gateway.emulator.engine import Emulator
from gateway.emulator.fast import RecordSink, TextSink, _run
from gateway.emulator.scenarios import ScenarioParams

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class WandSession:
    """The session's timing and shape (see the module note); metres and seconds."""

    centre: tuple[float, float]
    half: tuple[float, float]
    walk_s: float = 60.0
    move_s: float = 3.0
    hold_s: float = 5.0
    marks: int = 4
    reach: float = 0.75
    wand_height: float = 1.0
    mark_spread: float = 0.55

    @property
    def duration_s(self) -> float:
        return self.walk_s + self.marks * (self.move_s + self.hold_s)

    def mark_points(self) -> list[Vec3]:
        cx, cy = self.centre
        hx, hy = self.mark_spread * self.half[0], self.mark_spread * self.half[1]
        corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
        out = []
        for k in range(self.marks):
            sx, sy = corners[k % 4]
            shrink = 1.0 - 0.3 * (k // 4)
            out.append((cx + sx * hx * shrink, cy + sy * hy * shrink, self.wand_height))
        return out

    def walk(self, t: float) -> Vec3:
        cx, cy = self.centre
        ax, ay = self.reach * self.half[0], self.reach * self.half[1]
        return (
            cx + ax * math.sin(2 * math.pi * t / 17.0),
            cy + ay * math.sin(2 * math.pi * t / 23.0 + 0.7),
            1.1 + 0.45 * math.sin(2 * math.pi * t / 7.0),
        )

    def position(self, t: float) -> Vec3:
        if t <= self.walk_s:
            return self.walk(t)
        prev = self.walk(self.walk_s)
        s = t - self.walk_s
        for p in self.mark_points():
            if s <= self.move_s:
                f = s / self.move_s
                return (
                    prev[0] + f * (p[0] - prev[0]),
                    prev[1] + f * (p[1] - prev[1]),
                    prev[2] + f * (p[2] - prev[2]),
                )
            s -= self.move_s
            if s <= self.hold_s:
                return p
            s -= self.hold_s
            prev = p
        return prev


@dataclass(frozen=True, slots=True)
class WandRobot:
    """What the camera nodes and the truth writer need of a robot (world.Robot's fields)."""

    robot_id: int
    session: WandSession
    helmet_radius: float
    signature: int

    def position(self, t: float) -> Vec3:
        return self.session.position(t)


def points_document(session: WandSession) -> dict[str, Any]:
    return {
        "points": [
            {"name": f"P{k + 1}", "position": list(p)} for k, p in enumerate(session.mark_points())
        ]
    }


def run_wand_session(
    params: ScenarioParams,
    seed: int,
    duration_s: float | None,
    *,
    api_mode: int = 2,
    baud: int = 115200,
    ao: int = 0,
    capture: RecordSink | None = None,
    truth: TextSink | None = None,
    points: str | Path | None = None,
) -> WandSession:
    """Run the session of the scenario's first room into `capture` / `truth` like run_fast,
    and write POINTS.json to `points`. Returns the session."""
    params = dataclasses.replace(params, robots=1)

    def sink(rec: dict[str, Any]) -> None:
        assert truth is not None
        truth.write(json.dumps(rec, separators=(",", ":")) + "\n")

    emu = Emulator(
        params, seed=seed, api_mode=api_mode, baud=baud, ao=ao, truth=sink if truth else False
    )
    room = emu.world.rooms[0]
    session = WandSession(room.centre, (room.size[0] / 2.0, room.size[1] / 2.0))
    # the nodes hold this very list: the helmet is replaced before anything has run
    emu.world.robots[:] = [WandRobot(1, session, params.helmet_radius, 1)]  # type: ignore[list-item]
    if points is not None:
        Path(points).write_text(json.dumps(points_document(session), indent=1) + "\n")
    try:
        _run(emu, params, api_mode, baud, duration_s or session.duration_s, capture)
    finally:
        emu.close()
    return session
