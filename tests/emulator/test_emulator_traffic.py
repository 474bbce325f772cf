"""Robots keep clear of each other (gateway/emulator/traffic.py, docs/emulator.md "Robots keep
clear"): never closer than their clearance, a robot that waited goes on along its own path,
and a robot that is never in another's way walks exactly as before."""

from __future__ import annotations

import math
import random

import pytest

from gateway.emulator.scenarios import SCENARIOS, build, scenario
from gateway.emulator.traffic import CLEARANCE_MARGIN_M, ROUNDING_M, RightOfWay
from gateway.emulator.world import Robot, Trajectory


def _traffic(robot: Robot) -> RightOfWay:
    assert isinstance(robot.traffic, RightOfWay)
    return robot.traffic


def _closest(robots: list[Robot], duration_s: float, stride_s: float) -> tuple[float, float]:
    """(least distance minus the pair's clearance, at t) over samples every stride_s."""
    traffic = _traffic(robots[0])
    worst, when = math.inf, 0.0
    for k in range(int(duration_s / stride_s)):
        t = k * stride_s
        ps = [r.position(t) for r in robots]
        for a in range(len(robots)):
            for b in range(a + 1, len(robots)):
                gap = math.dist(ps[a], ps[b]) - traffic.clearance(
                    robots[a].robot_id, robots[b].robot_id
                )
                if gap < worst:
                    worst, when = gap, t
    return worst, when


# Every preset with two or more robots, and every preset with rooms given two robots on each
# path shape (the bench's cases); 30 emulated minutes, sampled off the rule's 1 ms grid.
CASES: list[tuple[str, dict[str, object]]] = [
    (name, {}) for name, p in SCENARIOS.items() if p.robots >= 2
]
CASES += [
    (name, {"robots": 2, "trajectory": shape})
    for name, p in SCENARIOS.items()
    if p.rooms
    for shape in ("circle", "cross", "square")
]


@pytest.mark.parametrize(("name", "over"), CASES, ids=[f"{n}-{o}" for n, o in CASES])
def test_no_two_robots_come_closer_than_their_clearance(name: str, over: dict[str, object]) -> None:
    world = build(scenario(name, **over), 1)
    assert len(world.robots) >= 2
    worst, when = _closest(world.robots, 1800.0, 0.0311)
    assert worst >= -ROUNDING_M, (
        f"{name} {over}: {-worst * 1000:.2f} mm too close at t = {when:.3f} s"
    )


def test_five_robots_on_one_square_keep_clear() -> None:
    world = build(scenario("paper-room1", robots=5, trajectory="square"), 2)
    worst, when = _closest(world.robots, 300.0, 0.0173)
    assert worst >= -ROUNDING_M, f"{-worst * 1000:.2f} mm too close at t = {when:.3f} s"


def test_the_clearance_is_the_two_helmets_and_the_margin() -> None:
    world = build(scenario("paper-room1", robots=2, trajectory="cross"), 1)
    traffic = _traffic(world.robots[0])
    assert traffic.clearance(1, 2) == pytest.approx(2 * 0.13 + CLEARANCE_MARGIN_M)
    # Without the rule the two robots would start on the same spot (the cross's centre).
    a, b = (r.trajectory for r in world.robots)
    assert math.dist(a.xy(0.0), b.xy(0.0)) == pytest.approx(0.0)
    assert math.dist(world.robots[0].position(0.0), world.robots[1].position(0.0)) >= (
        traffic.clearance(1, 2)
    )


def _on_cross(traj: Trajectory, xy: tuple[float, float]) -> bool:
    cx, cy = traj.centre
    sx, sy = traj.size, traj.size_y or traj.size
    x, y = xy
    along_x = abs(y - cy) < 1e-9 and cx - sx - 1e-9 <= x <= cx + sx + 1e-9
    along_y = abs(x - cx) < 1e-9 and cy - sy - 1e-9 <= y <= cy + sy + 1e-9
    return along_x or along_y


def test_a_robot_that_waited_goes_on_along_its_own_path() -> None:
    world = build(scenario("paper-room1-hard", robots=2), 1)
    first, second = world.robots
    traffic = _traffic(second)
    held = traffic.held(2, 600.0)
    assert held, "robot 2 should have had to wait for robot 1 at the cross's centre"
    assert traffic.held(1, 600.0) == []
    # Robot 1 has right of way: its own clock, exactly.
    for k in range(0, 600_000, 997):
        t = k / 1000.0
        assert first.position(t)[:2] == first.trajectory.xy(t)
    # Robot 2 stays on its cross and never goes back here; after its last wait it walks at
    # the path's speed again, along its own path.
    last = -math.inf
    for k in range(0, 600_000, 113):
        t = k / 1000.0
        xy = second.position(t)[:2]
        assert _on_cross(second.trajectory, xy), (t, xy)
        s = traffic.progress(2, t)
        assert s >= last - 1e-12
        assert xy == pytest.approx(second.trajectory.point(s), abs=1e-12)
        last = s
    end = max(b for _, b in held)
    s_end = traffic.progress(2, end)
    for dt in (1.0, 10.0, 100.0):
        assert traffic.progress(2, end + dt) == pytest.approx(s_end + 0.25 * dt)
    # It still reaches every arm's tip (it skips no piece of its path).
    cx, cy = second.trajectory.centre
    tips = {(cx + 1.5, cy), (cx - 1.5, cy), (cx, cy + 1.95), (cx, cy - 1.95)}
    reached = set()
    for k in range(0, 120_000, 1):
        x, y = second.position(k / 1000.0)[:2]
        for tip in tips:
            if math.dist((x, y), tip) < 0.001:
                reached.add(tip)
    assert reached == tips


def test_head_on_on_one_segment_the_robot_without_right_of_way_backs_away() -> None:
    # Two crosses on one line: robot 1's +x arm (0..1 m) and robot 2's -x arm (1.5..0.5 m)
    # overlap; both set off along them, towards each other, at t = 0.
    one = Trajectory("cross", (0.0, 0.0), 1.0, 0.25)
    two = Trajectory("cross", (1.5, 0.0), 1.0, 0.25, phase=0.5)
    traffic = RightOfWay([(1, one, 0.13), (2, two, 0.13)])
    clearance = traffic.clearance(1, 2)
    backed = False
    last = traffic.progress(2, 0.0)
    for k in range(0, 40_000, 3):
        t = k / 1000.0
        a, b = traffic.xy(1, t), traffic.xy(2, t)
        assert math.dist(a, b) >= clearance - ROUNDING_M, t
        assert a == one.xy(t)
        s = traffic.progress(2, t)
        backed = backed or s < last - 1e-12
        last = s
    assert backed
    # Robot 1 turned at its tip (1, 0) on time; robot 2 then walked its arm to its own tip.
    assert traffic.xy(1, 4.0) == pytest.approx((1.0, 0.0))
    reached_tip = any(
        math.dist(traffic.xy(2, k / 1000.0), (0.5, 0.0)) < 0.001 for k in range(4_000, 20_000)
    )
    assert reached_tip
    assert math.dist(traffic.xy(2, 2.0), two.xy(2.0)) == 0.0  # before they met: its own clock


def test_positions_do_not_depend_on_the_order_they_are_asked_in() -> None:
    p = scenario("paper-room1", robots=2, trajectory="cross")
    forward, shuffled = build(p, 1), build(p, 1)
    times = [k * 0.0173 for k in range(20_000)]
    expected = {t: [r.position(t) for r in forward.robots] for t in times}
    order = times[:]
    random.Random(5).shuffle(order)
    for t in order:
        assert [r.position(t) for r in shuffled.robots] == expected[t]


# Robot.position at 0, 7.25, 123.456 and 1799.99 s from the emulator before robots kept clear
# (main at d4d14eb): a robot that is never in another's way must walk exactly as before.
BEFORE = {
    ("paper-room1-hard", 1): [
        (1.8, 2.25, 0.75),
        (2.9875, 2.25, 0.75),
        (1.8, 2.514000000000007, 0.75),
        (0.3024999999999054, 2.25, 0.75),
    ],
    ("paper-room1", 1): [
        (2.8, 2.25, 0.75),
        (1.5606428768586784, 3.2209315977974504, 0.75),
        (2.651515964883302, 1.725671322976838, 0.75),
        (1.0681411100131277, 1.5685437907340025, 0.75),
    ],
    ("paper-room1-hard square", 1): [
        (0.8, 1.25, 0.75),
        (2.6125, 1.25, 0.75),
        (0.8, 2.3859999999999992, 0.75),
        (2.797500000000002, 1.25, 0.75),
    ],
    ("paper-room1-hard square", 2): [
        (2.8, 3.25, 0.75),
        (0.9875, 3.25, 0.75),
        (2.8, 2.1140000000000043, 0.75),
        (0.8024999999999978, 3.25, 0.75),
    ],
}


def test_robots_never_in_each_others_way_walk_exactly_as_before() -> None:
    worlds = {
        "paper-room1-hard": build(scenario("paper-room1-hard"), 1),
        "paper-room1": build(scenario("paper-room1"), 1),
        "paper-room1-hard square": build(
            scenario("paper-room1-hard", robots=2, trajectory="square"), 1
        ),
    }
    assert worlds["paper-room1"].robots[0].traffic is None
    assert worlds["paper-room1-hard square"].robots[0].traffic is not None
    for (name, robot_id), positions in BEFORE.items():
        robot = worlds[name].robots[robot_id - 1]
        assert [robot.position(t) for t in (0.0, 7.25, 123.456, 1799.99)] == positions


def test_paths_the_rule_cannot_resolve_are_refused_with_a_sentence() -> None:
    with pytest.raises(ValueError, match="at most two robots per room"):
        build(scenario("paper-room1", robots=3, trajectory="cross"), 1)
    with pytest.raises(ValueError, match="cannot start clear of robot 1"):
        build(scenario("paper-room1", robots=2, trajectory="still"), 1)
    # Placed by hand (the preset check above keeps scenarios from it): robot 3 follows robot 1
    # onto an arm, robot 1 comes back after its U-turn, and robot 2 comes the other way.
    one = Trajectory("cross", (0.0, 0.0), 1.0, 0.25)
    three = Trajectory("cross", (0.0, 0.0), 1.0, 0.25, phase=0.5)
    traffic = RightOfWay([(1, one, 0.13), (2, three, 0.13), (3, one, 0.13)])
    with pytest.raises(ValueError, match="can neither walk on, wait nor back away"):
        traffic.xy(3, 60.0)


# A square of side 1 m with robots of 1.02 m clearance (0.5 m helmets): half a lap apart they
# start clear at opposite corners, but two robots on opposite sides are 1 m apart, and 3.185 s
# in robot 2 has no clear place left to go to. The rule used to raise that mid-run, from the
# first camera frame or truth line that asked for t >= 3.185 s.
SQUARE_TOO_SMALL = {
    "robots": 2,
    "trajectory": "square",
    "trajectory_size": 0.5,
    "helmet_radius": 0.5,
}


def test_a_meeting_the_rule_cannot_resolve_is_refused_when_the_world_is_built() -> None:
    with pytest.raises(ValueError) as err:
        build(scenario("paper-room1", **SQUARE_TOO_SMALL), 0)
    assert str(err.value) == (
        "robots=2 in 1 room, trajectory=square, trajectory_size=0.5, speed=0.25, "
        "helmet_radius=0.5: robot 2 can neither walk on, wait nor back away from robot 1 at "
        "t = 3.185 s: the right-of-way rule keeps robots on their paths and cannot resolve this "
        "meeting (square paths; docs/emulator.md, 'Robots keep clear')"
    )
    # Five robots of 1.02 m clearance on a square of side 2 m: robot 5 is caught between
    # robot 2 and robot 1 at 11.9 s.
    with pytest.raises(
        ValueError, match=r"robots=5 .*robot 5 can neither .* robot 2 at t = 11\.936"
    ):
        build(scenario("paper-room1", robots=5, trajectory="square", helmet_radius=0.5), 0)
    # Where no start is clear the sentence names the settings too.
    with pytest.raises(ValueError, match=r"^robots=3 in 1 room, trajectory=circle, .*cannot start"):
        build(scenario("paper-room1", robots=3, trajectory_size=0.5, helmet_radius=0.5), 0)


def test_settling_the_rule_leaves_every_position_as_the_rule_steps_it() -> None:
    # `build` settles the rule (decides it until the robots are in step for good, then stops
    # deciding); the same robots stepped by an unsettled rule walk bit for bit the same.
    for over in (
        {"robots": 5, "trajectory": "square"},
        {"robots": 2, "trajectory": "cross"},
        {"robots": 4, "trajectory": "circle", "trajectory_size": 0.5},
    ):
        world = build(scenario("paper-room1", **over), 1)
        stepped = RightOfWay([(r.robot_id, r.trajectory, r.helmet_radius) for r in world.robots])
        for k in range(0, 300_000, 37):
            t = k / 1000.0
            for r in world.robots:
                assert r.position(t)[:2] == stepped.xy(r.robot_id, t), (over, r.robot_id, t)


def test_settle_says_when_the_robots_fell_into_step() -> None:
    # The preset cross: robot 2 crawls behind robot 1 at the centre for 0.77 s, then the two
    # walk in step (checked once a second).
    world = build(scenario("paper-room1-hard", robots=2), 1)
    traffic = _traffic(world.robots[0])
    assert traffic.held(2, 1e6)[-1] == pytest.approx((0.768, 0.769))
    again = RightOfWay([(r.robot_id, r.trajectory, r.helmet_radius) for r in world.robots])
    assert again.settle() == 1.0
    # Two robots half a lap apart on a circle never meet: in step from the start.
    circle = build(scenario("paper-room1", robots=2), 1).robots
    assert RightOfWay([(r.robot_id, r.trajectory, r.helmet_radius) for r in circle]).settle() == 0.0
    # Laps of different times never repeat together: settle cannot vouch for them.
    one = Trajectory("circle", (0.0, 0.0), 1.0, 0.25)
    two = Trajectory("circle", (5.0, 0.0), 1.0, 0.5)
    with pytest.raises(ValueError, match="laps take different times"):
        RightOfWay([(1, one, 0.13), (2, two, 0.13)]).settle()
