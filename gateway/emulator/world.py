"""Rooms and robots: where every helmet is at any simulated time.

The paper's robots carry a coloured helmet on a tripod (paper section 3, "a red helmet that we
fix atop the tripod") and follow three trajectories (section 5): a circle around the room's
centre, a cross (out and back along two perpendicular arms through the centre) and a square.
A trajectory is a closed path walked at constant speed; `Robot.position(t)` is exact for any t.
Robots that share a floor keep clear of each other by a right-of-way rule (traffic.py): a robot
without right of way waits, or backs away along its own path, so its progress is not always its
trajectory's own clock.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, field
from typing import Protocol

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Room:
    """An axis-aligned room: origin (x0, y0) of its floor corner and size in metres."""

    name: str
    origin: tuple[float, float]
    size: Vec3

    @property
    def centre(self) -> tuple[float, float]:
        return (self.origin[0] + self.size[0] / 2.0, self.origin[1] + self.size[1] / 2.0)


@functools.lru_cache(maxsize=64)
def _polyline(
    points: tuple[tuple[float, float], ...],
) -> tuple[tuple[tuple[float, float], ...], list[float]]:
    cum = [0.0]
    for a, b in itertools.pairwise(points):
        cum.append(cum[-1] + math.hypot(b[0] - a[0], b[1] - a[1]))
    return points, cum


@dataclass(frozen=True, slots=True)
class Trajectory:
    """A closed path: 'circle' (radius = size), 'cross' (arm length = size), 'square' (half side)."""

    kind: str
    centre: tuple[float, float]
    size: float
    speed: float  # m/s along the path
    phase: float = 0.0  # fraction of the path at t = 0
    size_y: float = 0.0  # cross only: the arms along Y (0: the same as along X, `size`)

    def __post_init__(self) -> None:
        if self.kind not in ("circle", "cross", "square", "still"):
            raise ValueError(f"unknown trajectory {self.kind!r} (circle, cross, square, still)")

    def _points(self) -> tuple[tuple[float, float], ...]:
        cx, cy = self.centre
        s = self.size
        if self.kind == "cross":
            sy = self.size_y or s
            return (
                (cx, cy),
                (cx + s, cy),
                (cx, cy),
                (cx, cy + sy),
                (cx, cy),
                (cx - s, cy),
                (cx, cy),
                (cx, cy - sy),
                (cx, cy),
            )
        return (
            (cx - s, cy - s),
            (cx + s, cy - s),
            (cx + s, cy + s),
            (cx - s, cy + s),
            (cx - s, cy - s),
        )

    @property
    def length(self) -> float:
        if self.kind == "still":
            return 0.0
        if self.kind == "circle":
            return 2.0 * math.pi * self.size
        return _polyline(self._points())[1][-1]

    @property
    def moves(self) -> bool:
        """Whether the path has a length and is walked (a 'still' robot, or speed or size 0,
        stays at the centre)."""
        return not (self.kind == "still" or self.speed == 0.0 or self.size == 0.0)

    def corners(self) -> list[float]:
        """Metres along the path (from its start) at which it turns: a polyline's vertices but
        its closing one; none for a circle or a path that does not move."""
        if not self.moves or self.kind == "circle":
            return []
        return _polyline(self._points())[1][:-1]

    def xy(self, t: float) -> tuple[float, float]:
        """Where the path is at time t (s), walked from `phase` at constant `speed`."""
        if not self.moves:
            return self.centre
        total = self.length
        return self.point((self.phase * total + self.speed * t) % total)

    def point(self, s: float) -> tuple[float, float]:
        """The point `s` metres along the path from its start (taken modulo the length)."""
        if not self.moves:
            return self.centre
        total = self.length
        s = s % total
        if self.kind == "circle":
            a = s / self.size
            return (
                self.centre[0] + self.size * math.cos(a),
                self.centre[1] + self.size * math.sin(a),
            )
        pts, cum = _polyline(self._points())
        for i in range(1, len(cum)):
            if s <= cum[i] or i == len(cum) - 1:
                seg = cum[i] - cum[i - 1]
                f = 0.0 if seg == 0 else (s - cum[i - 1]) / seg
                p0, p1 = pts[i - 1], pts[i]
                return (p0[0] + f * (p1[0] - p0[0]), p0[1] + f * (p1[1] - p0[1]))
        return pts[-1]


class RightOfWayClock(Protocol):
    """What a Robot needs of traffic.RightOfWay (which imports this module)."""

    def xy(self, robot_id: int, t: float) -> tuple[float, float]: ...


@dataclass(frozen=True, slots=True)
class Robot:
    """A robot with a helmet (sphere of `helmet_radius` at `height`) and a PIXY signature."""

    robot_id: int
    trajectory: Trajectory
    height: float
    helmet_radius: float
    signature: int
    # The progress clocks of the robots sharing its floor (traffic.RightOfWay); None: the
    # robot walks its trajectory's own clock (alone, or nothing ever in its way).
    traffic: RightOfWayClock | None = field(default=None, compare=False, repr=False)

    def position(self, t: float) -> Vec3:
        if self.traffic is None:
            x, y = self.trajectory.xy(t)
        else:
            x, y = self.traffic.xy(self.robot_id, t)
        return (x, y, self.height)
