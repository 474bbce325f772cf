"""Right of way: robots on one floor never occupy the same space.

What it is for: each robot walks its own closed path (world.Trajectory) at its own speed, and
two robots whose paths cross or share a piece (two robots on one cross, or on one circle) would
otherwise pass through each other, which two real robots cannot do. `RightOfWay` gives every
robot a progress clock, the distance it has walked along its own path, and decides it from the
robots' sizes alone:

- Clearance: robots i and j keep their helmet centres at least r_i + r_j + CLEARANCE_MARGIN_M
  apart (the helmet is the robot's only body the emulator has; see the constant's reason).
- Priority: the lower robot id has right of way. Time is cut in steps of STEP_S. In each step
  the robots decide in id order; the first never waits. Every other robot takes the first of
  these that keeps it clear, at the step's end, of every robot with right of way over it (at
  that robot's position at the step's end, already decided): advance along its path, wait
  where it is, or back away along its own path (when one with right of way comes at it, e.g.
  head-on on the arm of a cross). "Clear" means the clearance plus what both robots can walk
  in one step, so the robots are at least the clearance apart at every instant, not only at
  the steps' ends (a path is walked by arc length: a robot moves at most its speed times the
  time), to within float rounding (ROUNDING_M, a nanometre).
- Start: a robot whose starting point is not clear of those with right of way starts behind
  it on its own path, at the nearest whole step of its walk that is clear, as if it had
  waited there.

Guarantees: a robot's position is a pure function of time (the steps are decided once, from
t = 0 up, as far as anything has asked; every sampler, the cameras, the truth writer, fast and
real-time runs, sees the same path whatever the order of its questions). A robot that never
comes within reach of another (one robot alone, robots in other rooms, two robots half a lap
apart on a circle or a square) is never held and keeps its trajectory's own clock, bit for
bit (`Trajectory.xy`). A robot that waited or backed away goes on along its own path from where
it stopped: it never leaves its path and never skips a piece of it.

What it does not do: robots do not leave their paths to let another pass, so the rule fails
where a robot is caught between two with right of way over it, or cannot back away (a 'still'
robot in another's way), or where no place on its path is clear at all (helmets wider than the
path: on a square of side 1 m, robots of clearance 1.02 m on opposite sides); `xy` then raises
ValueError saying which robots and when. `settle` finds that before a run: it decides the rule
until the robots walk in step, every one at its own speed, with every pair at least its
clearance (plus a step's reach) apart over a whole lap, so that the same lap repeats forever
and the rule can no longer fail; or it raises the rule's ValueError, or says the robots did not
get there within SETTLE_LAPS laps. It does not model acceleration (waiting and resuming are
instantaneous) nor the robots' bodies below the helmet. docs/emulator.md ("Robots keep clear")
lists the preset path shapes it has been checked on.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

from gateway.emulator.world import Trajectory

# The helmet (radius 0.13 m in the presets) is the only part of a robot the emulator has; the
# paper's robots carry it on a tripod and give no other size. Two helmets must not touch: the
# margin keeps a gap between the two spheres (2 cm: a few PIXY pixels at the room's distances,
# so that touching helmets of one colour are not drawn as one sphere) and is not a parameter
# of any result.
CLEARANCE_MARGIN_M = 0.02
# The rule's time step: 1 ms, 0.25 mm of walk at the presets' 0.25 m/s, far below the camera's
# 20 ms frame and the truth file's 10 ms.
STEP_S = 0.001

# Float rounding of a step: a robot backing away as fast as one with right of way comes at it
# keeps the distance it had, to a few ulps; the rule accepts that (1 nm, far below anything the
# cameras see), so "at least the clearance" below means to within ROUNDING_M.
ROUNDING_M = 1e-9

# How long `settle` lets the robots take to fall into step: the meetings it has to see are in
# the first laps (the presets' robots are in step after one second, or from the start).
SETTLE_LAPS = 20

_FORWARD, _WAIT, _BACK = 1.0, 0.0, -1.0


@dataclass(frozen=True, slots=True)
class _Walker:
    robot_id: int
    trajectory: Trajectory
    radius: float
    speed: float  # m/s along the path, signed as the trajectory's (0: it does not move)

    @property
    def reach(self) -> float:
        """The most it can move in a second (m)."""
        return abs(self.speed)


class RightOfWay:
    """The progress clocks of robots that share a floor (module docstring: the rule).

    walkers: (robot_id, trajectory, helmet_radius in metres) per robot; ids distinct.
    """

    def __init__(self, walkers: Sequence[tuple[int, Trajectory, float]]) -> None:
        ids = [w[0] for w in walkers]
        if len(set(ids)) != len(ids):
            raise ValueError(f"robot ids must be distinct, got {ids}")
        self._walkers = [
            _Walker(rid, traj, radius, traj.speed if traj.moves else 0.0)
            for rid, traj, radius in sorted(walkers, key=lambda w: w[0])
        ]
        self._index = {w.robot_id: k for k, w in enumerate(self._walkers)}
        n = len(self._walkers)
        # Per robot, the runs of its progress: from t0[k] on, s = s0[k] + rate[k] * (t - t0[k]).
        self._t0: list[list[float]] = [[] for _ in range(n)]
        self._s0: list[list[float]] = [[] for _ in range(n)]
        self._rate: list[list[float]] = [[] for _ in range(n)]
        self._own_clock = [False] * n  # run 0 is the trajectory's own clock (Trajectory.xy)
        self._steps = 0  # steps decided: the runs hold for t < self._steps * STEP_S
        # Set by `settle` once no robot will ever change its rate again: the runs then hold for
        # every t and nothing is left to decide.
        self._in_step = False
        self._place()

    # --- public ---------------------------------------------------------------------------
    def clearance(self, a: int, b: int) -> float:
        """The least distance (m) between the helmet centres of robots a and b."""
        wa, wb = self._walkers[self._index[a]], self._walkers[self._index[b]]
        return wa.radius + wb.radius + CLEARANCE_MARGIN_M

    def xy(self, robot_id: int, t: float) -> tuple[float, float]:
        """Where robot `robot_id` is on the floor at time t (s; before 0: its first run)."""
        k = self._index[robot_id]
        self._decide_until(t)
        t0 = self._t0[k]
        run = max(0, bisect.bisect_right(t0, t) - 1)
        w = self._walkers[k]
        if run == 0 and self._own_clock[k]:
            return w.trajectory.xy(t)
        return w.trajectory.point(self._s0[k][run] + self._rate[k][run] * (t - t0[run]))

    def progress(self, robot_id: int, t: float) -> float:
        """Metres robot `robot_id` has walked along its own path by time t (from phase 0)."""
        k = self._index[robot_id]
        self._decide_until(t)
        t0 = self._t0[k]
        run = max(0, bisect.bisect_right(t0, t) - 1)
        return self._s0[k][run] + self._rate[k][run] * (t - t0[run])

    def held(self, robot_id: int, until_s: float) -> list[tuple[float, float]]:
        """The spans (start s, end s) before until_s in which the robot did not advance."""
        k = self._index[robot_id]
        self._decide_until(until_s)
        out = []
        t0, rate = self._t0[k], self._rate[k]
        for r in range(len(t0)):
            if rate[r] != self._walkers[k].speed and t0[r] < until_s:
                end = t0[r + 1] if r + 1 < len(t0) else until_s
                out.append((t0[r], min(end, until_s)))
        return out

    def settle(self) -> float:
        """Decide the rule until the robots are in step for good; the time (s) they are.

        In step: every robot walks on at its own speed (or stands, if it does not move), all
        moving robots take the same time for a lap, and over one whole lap from then on every
        pair keeps at least `_guard` apart (its clearance plus what both walk in a step). The
        lap then repeats, every step finds walking on clear, and no robot is held again: the
        rule cannot fail later in the run. Raises ValueError when the rule cannot resolve a
        meeting before that (the message of `xy`), or when the robots are not in step within
        SETTLE_LAPS laps (or their laps differ, so no lap repeats).
        """
        moving = [w for w in self._walkers if w.speed != 0.0]
        laps = {w.trajectory.length / abs(w.speed) for w in moving}
        if len(laps) > 1:
            raise ValueError(
                "the robots' laps take different times, so the right-of-way rule cannot show "
                "before the run that it resolves every meeting"
            )
        lap_s = laps.pop() if laps else 0.0
        t = 0.0
        while True:
            self._decide_until(t)
            if self._keeps_in_step(lap_s):
                self._in_step = True
                return t
            if t >= SETTLE_LAPS * lap_s:
                raise ValueError(
                    f"the robots do not fall into step within {SETTLE_LAPS} laps "
                    f"({SETTLE_LAPS * lap_s:.0f} s): the right-of-way rule cannot show before "
                    "the run that it resolves every meeting"
                )
            t += min(1.0, lap_s / 8)

    def _keeps_in_step(self, lap_s: float) -> bool:
        """Whether, from the end of the steps decided, nobody is held for a whole lap (then
        for ever): every robot at its own speed, every pair at least its guard apart."""
        n = len(self._walkers)
        if any(self._rate[i][-1] != self._walkers[i].speed for i in range(n)):
            return False
        t = self._steps * STEP_S
        s = [self._s(i, t) for i in range(n)]
        for a in range(n):
            for b in range(a + 1, n):
                least = _least_distance(self._walkers[a], s[a], self._walkers[b], s[b], lap_s)
                if least is None or least < self._guard(a, b) - ROUNDING_M / 2:
                    return False
        return True

    # --- the rule -------------------------------------------------------------------------
    def _guard(self, a: int, b: int) -> float:
        wa, wb = self._walkers[a], self._walkers[b]
        return wa.radius + wb.radius + CLEARANCE_MARGIN_M + (wa.reach + wb.reach) * STEP_S

    def _place(self) -> None:
        """Run 0 of every robot: its trajectory's start, or behind it where that is not clear."""
        starts: list[tuple[float, float]] = []
        for k, w in enumerate(self._walkers):
            traj = w.trajectory
            s_nominal = traj.phase * traj.length if traj.moves else 0.0
            step = w.speed * STEP_S  # signed: backing up goes against the walk
            limit = math.ceil(traj.length / abs(step)) if step != 0.0 else 0
            back = 0
            while True:
                s = s_nominal - back * step if back else s_nominal
                p = traj.point(s)
                blocked = [
                    self._walkers[j].robot_id
                    for j in range(k)
                    if math.dist(p, starts[j]) < self._guard(j, k)
                ]
                if not blocked:
                    break
                back += 1
                if back > limit:
                    raise ValueError(
                        f"robot {w.robot_id} cannot start clear of robot {blocked[0]} "
                        f"({self.clearance(blocked[0], w.robot_id):.3f} m between helmet centres) "
                        f"anywhere on its path ({traj.kind})"
                    )
            starts.append(p)
            self._t0[k].append(0.0)
            self._s0[k].append(s)
            self._rate[k].append(w.speed)
            self._own_clock[k] = back == 0

    def _s(self, k: int, t: float) -> float:
        return self._s0[k][-1] + self._rate[k][-1] * (t - self._t0[k][-1])

    def _decide_until(self, t: float) -> None:
        if self._in_step:
            return
        target = math.floor(t / STEP_S) + 1
        walkers = self._walkers
        n = len(walkers)
        while self._steps < target:
            k = self._steps
            t_k = k * STEP_S
            pos = [walkers[i].trajectory.point(self._s(i, t_k)) for i in range(n)]
            if all(self._rate[i][-1] == walkers[i].speed for i in range(n)):
                skip = self._free_steps(pos)
                if skip >= 1:
                    self._steps += skip
                    continue
            self._step(k, pos)
            self._steps += 1

    def _free_steps(self, pos: list[tuple[float, float]]) -> int:
        """Steps in which no robot can come within reach of another, all walking on."""
        n = len(pos)
        free = math.inf
        for a in range(n):
            for b in range(a + 1, n):
                closing = (self._walkers[a].reach + self._walkers[b].reach) * STEP_S
                if closing == 0.0:
                    continue
                slack = math.dist(pos[a], pos[b]) - self._guard(a, b)
                free = min(free, math.floor(slack / closing) - 1)
        return 1_000_000 if free == math.inf else max(0, int(free))

    def _step(self, k: int, pos: list[tuple[float, float]]) -> None:
        """Decide step k (from t_k to t_k+1) for every robot, in order of right of way."""
        t_k, t_next = k * STEP_S, (k + 1) * STEP_S
        walkers = self._walkers
        after: list[tuple[float, float]] = []
        for i, w in enumerate(walkers):
            s_now = self._s(i, t_k)
            choices = (_FORWARD, _WAIT, _BACK) if w.speed != 0.0 else (_WAIT,)
            if i == 0:
                choices = choices[:1]
            chosen = None
            for c in choices:
                rate = c * w.speed
                if rate == self._rate[i][-1]:
                    s_next = self._s(i, t_next)
                else:
                    s_next = s_now + rate * (t_next - t_k)
                p = w.trajectory.point(s_next)
                if all(math.dist(p, after[j]) >= self._guard(j, i) - ROUNDING_M for j in range(i)):
                    chosen = (rate, p)
                    break
            if chosen is None:
                j = min(range(i), key=lambda j: math.dist(pos[i], after[j]) - self._guard(j, i))
                raise ValueError(
                    f"robot {w.robot_id} can neither walk on, wait nor back away from robot "
                    f"{walkers[j].robot_id} at t = {t_k:.3f} s: the right-of-way rule keeps "
                    f"robots on their paths and cannot resolve this meeting "
                    f"({w.trajectory.kind} paths; docs/emulator.md, 'Robots keep clear')"
                )
            rate, p = chosen
            if rate != self._rate[i][-1] and self._t0[i][-1] == t_k:  # at t = 0 only
                self._rate[i][-1] = rate
                self._own_clock[i] = False
            elif rate != self._rate[i][-1]:
                self._t0[i].append(t_k)
                self._s0[i].append(s_now)
                self._rate[i].append(rate)
            after.append(p)


def _least_distance(a: _Walker, s_a: float, b: _Walker, s_b: float, lap_s: float) -> float | None:
    """The least distance (m) between robots a and b over the lap (lap_s seconds) in which they
    walk on from progress s_a and s_b (m) at their own speeds; None where this cannot tell
    (a circle beside a polyline, circles of other radii or senses: never in one scenario).

    Polylines (cross, square) and standing robots: in between the instants either robot passes
    a corner both move on straight lines at constant speed, so their difference moves on a
    straight line too and its least length is that of the segment between its ends. Two
    circles of one radius walked in one sense: the difference is the centres' offset plus a
    vector of constant length (the chord between the robots) turning at constant speed.
    """
    ta, tb = a.trajectory, b.trajectory
    circles = [w for w in (a, b) if w.speed != 0.0 and w.trajectory.kind == "circle"]
    if circles:
        if len(circles) == 1 and (a.speed == 0.0 or b.speed == 0.0):
            mover, other = (a, b) if a.speed != 0.0 else (b, a)
            q = other.trajectory.point(0.0)
            centre = mover.trajectory.centre
            return abs(math.dist(centre, q) - mover.trajectory.size)
        if len(circles) != 2 or ta.size != tb.size or a.speed != b.speed:
            return None
        pa, pb = ta.point(s_a), tb.point(s_b)
        chord = math.dist(
            (pa[0] - ta.centre[0], pa[1] - ta.centre[1]),
            (pb[0] - tb.centre[0], pb[1] - tb.centre[1]),
        )
        return abs(math.dist(ta.centre, tb.centre) - chord)
    # Instants in [0, lap_s] at which either passes a corner of its path.
    cuts = {0.0, lap_s}
    for w, s in ((a, s_a), (b, s_b)):
        if w.speed == 0.0:
            continue
        length = w.trajectory.length
        for corner in w.trajectory.corners():
            dt = (
                ((corner - s) % length) / w.speed
                if w.speed > 0
                else ((s - corner) % length) / -w.speed
            )
            if 0.0 < dt < lap_s:
                cuts.add(dt)
    least = math.inf
    times = sorted(cuts)
    ends = []
    for dt in times:
        pa, pb = ta.point(s_a + a.speed * dt), tb.point(s_b + b.speed * dt)
        ends.append((pa[0] - pb[0], pa[1] - pb[1]))
    for d0, d1 in itertools.pairwise(ends):
        least = min(least, _origin_to_segment(d0, d1))
    return least if len(ends) > 1 else math.hypot(*ends[0])


def _origin_to_segment(d0: tuple[float, float], d1: tuple[float, float]) -> float:
    """The least length of d0 + f (d1 - d0) for f in [0, 1]."""
    ex, ey = d1[0] - d0[0], d1[1] - d0[1]
    span = ex * ex + ey * ey
    f = 0.0 if span == 0.0 else min(1.0, max(0.0, -(d0[0] * ex + d0[1] * ey) / span))
    return math.hypot(d0[0] + f * ex, d0[1] + f * ey)
