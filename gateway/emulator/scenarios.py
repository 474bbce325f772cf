"""Named scenarios: the rooms, cameras, robots, clocks and radio links of an emulated run.

A scenario is a flat set of documented parameters (`ScenarioParams`); `SCENARIOS` holds the
presets and `scenario(name, **overrides)` returns one with any parameter changed (the command
line's `--set name=value`). `build(params, seed)` turns it into concrete nodes: every random
choice (clock rates, boot times, PIXY phases, link qualities, the grid) comes from the seed.
docs/emulator.md describes each preset and what `paper-room1` produces.

Geometry (paper section 4, Fig. 3): the origin is a floor corner of room 1, X along its 3.6 m
side, Y along the 4.5 m side, Z up. Cameras hang `camera_height` high, `camera_inset` from both
walls of each corner, and look at a point `camera_target_height` above the room's centre
(moved by `camera_target_shift` towards the camera's own corner). Room 2 of `paper-two-rooms`
lies beside room 1 along X.
"""

from __future__ import annotations

import dataclasses
import math
import random
from dataclasses import dataclass, field
from typing import Any

from gateway.emulator.camera import BlobModel, CameraEffects, CameraModel
from gateway.emulator.clock import NodeClock
from gateway.emulator.node import NodeConfig
from gateway.emulator.radio import Link
from gateway.emulator.traffic import RightOfWay
from gateway.emulator.world import Robot, Room, Trajectory

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class ScenarioParams:
    """Every parameter of a scenario; units: metres, seconds, degrees, ppm, milliseconds."""

    name: str = "paper-room1"
    # rooms and cameras
    rooms: tuple[str, ...] = ("room1",)  # "room1" 3.6 x 4.5 x 2.5 m, "room2" 3.3 x 4.5 x 2.5 m
    cameras_per_room: int = 4  # 4 in the corners; a 5th looks from the middle of a long wall
    camera_height: float = 2.3
    camera_inset: float = 0.15
    camera_target_height: float = 1.2
    camera_target_shift: float = (
        -0.8
    )  # metres towards the camera's own corner (< 0: beyond the centre)
    hfov_deg: float = 60.0
    distortion: tuple[float, float, float, float, float] = (-0.28, 0.09, 0.0006, -0.0004, 0.0)
    distortion_spread: float = 0.15  # relative spread of k1, k2 between cameras
    principal_spread_px: float = 4.0
    centroid_noise_px: float = 0.5
    min_blob_height: int = 3
    # robots
    robots: int = 1
    trajectory: str = "circle"  # circle, cross, square, still
    trajectory_size: float = 1.0  # circle radius / cross arm / half side of the square
    speed: float = 0.25
    robot_height: float = 0.75
    helmet_radius: float = 0.13
    # node clocks and firmware
    sync: str = "coarse"  # the paper's coarse sync; "fine" for SPEC.md 5.2
    clock_rate_ppm: float = 1000.0  # sigma of the resonators' rate error
    # main-loop latency between a PIXY frame being ready (or a beacon parsed) and the firmware
    # acting on it: SPI, UART parsing, a Serial write blocked on the 64-byte TX buffer. SPEC.md
    # 5.3 allows up to 5 ms (SAMPLE_TOLERANCE_MS = 20 + 5); 3 ms lets a few claimed t^u pass
    # 20 ms, as in the paper (docs/emulator.md, paper-room1 tuning).
    loop_jitter_us: int = 3000
    pixy_read_us: int = 1800  # SPI read of a frame's blocks after the frame is complete
    boot_spread_s: tuple[float, float] = (0.2, 1.0)
    join_delay_s: tuple[float, float] = (0.1, 0.6)
    node_baud: int = 115200
    # radio (each node's link to the coordinator; drawn per node between the bounds)
    loss: tuple[float, float] = (0.02, 0.08)
    burst_fraction: tuple[float, float] = (0.15, 0.45)
    burst_mean_ms: float = 600.0
    ack_loss: float = 0.02
    mac_retries: int = 3
    hops: int = 1
    latency_ms: float = 2.0
    jitter_ms: float = 1.5
    reorder_prob: float = 0.01
    reorder_ms: float = 60.0
    late_joiners: int = 0  # this many nodes boot `late_join_s` after the others
    late_join_s: float = 20.0
    dropouts: int = 0  # this many nodes lose their link from dropout_s[0] to dropout_s[1]
    dropout_s: tuple[float, float] = (30.0, 40.0)
    # stand-in gateway of --fast mode
    beacons: bool = True
    sync_period_s: float = 5.0
    first_beacon_s: float = 1.5
    # thesis grid (RangingReport / VisionReport nodes)
    grid_n: int = 0
    grid_spacing: float = 1.0
    grid_placement_error: float = 0.1
    grid_radio_range: float = 1.95
    grid_vision_range: float = 3.1
    grid_ranging_error: float = 0.02
    grid_report_period_s: float = 10.0
    # hard-room effects (all off by default; docs/emulator.md "Hard rooms" gives the sources).
    # Each draws from its own random stream, so switching one on shifts no other draw.
    clock_tolerance_pct: float = 0.0  # > 0: rates uniform in +/- this (replaces clock_rate_ppm)
    clock_warm_ppm: float = 0.0  # rate change after warm-up, sign drawn per node
    clock_warm_tau_s: float = 600.0  # warm-up time constant
    outage_fraction: float = 0.0  # share of time in long interference outages (both ways)
    outage_mean_ms: float = 10_000.0
    cross_arms: tuple[float, ...] = ()  # cross arms along X and Y (empty: trajectory_size)
    lighting_loss: tuple[float, ...] = ()  # per camera of a room: share of time in glare/shadow
    lighting_episode_ms: float = 1000.0
    floor_index: float = 0.0  # glossy floor's refractive index (0: no floor reflections)
    reflection_min: float = 0.05  # least Fresnel reflectance the PIXY still keeps
    decoy: tuple[float, ...] = ()  # x, y, z, radius from each room's floor corner: same colour
    partial_occlusion: bool = False  # partly covered boxes lose the covered part
    same_signature: bool = False  # every robot wears signature 1
    # --- node markers (SPEC.md 5.5): a sphere of signature 7 on every camera node -------
    markers: bool = False  # nodes carry markers and send VisionReports of those they see
    marker_below_m: float = 0.5  # the marker hangs this far below its node's camera


def _place_markers(nodes: list[NodeConfig], below_m: float) -> None:
    """Give every camera node the markers of the other camera nodes (SPEC.md 5.5) and the
    focal length its EEPROM would hold after commissioning (its camera's fx, in 0.1 px)."""
    spots = {
        n.node_id: (n.camera.position[0], n.camera.position[1], n.camera.position[2] - below_m)
        for n in nodes
        if n.camera is not None
    }
    for n in nodes:
        if n.camera is not None:
            n.markers = tuple(m for i, m in sorted(spots.items()) if i != n.node_id)
            n.focal_dpx = round(n.camera.fx * 10)


SCENARIOS: dict[str, ScenarioParams] = {
    "paper-room1": ScenarioParams(),
    "paper-room2": ScenarioParams(name="paper-room2", rooms=("room2",), loss=(0.03, 0.12)),
    "paper-two-rooms": ScenarioParams(
        name="paper-two-rooms",
        rooms=("room1", "room2"),
        robots=2,
        hops=2,
        burst_fraction=(0.05, 0.35),
    ),
    "thesis-grid": ScenarioParams(
        name="thesis-grid",
        rooms=(),
        robots=0,
        grid_n=10,
        hops=3,
        burst_fraction=(0.0, 0.0),
        beacons=False,
    ),
}

# The paper's room 1 and room 2 under the hard conditions of docs/emulator.md ("Hard rooms").
# Lighting: 1 - Table 2's share of boxes >= 25 px per camera, circle and cross pooled.
_HARD = dict(
    trajectory="cross",
    clock_tolerance_pct=0.5,
    clock_warm_ppm=100.0,
    outage_fraction=0.1,
    outage_mean_ms=10_000.0,
    floor_index=1.5,
    reflection_min=0.05,
    partial_occlusion=True,
)
SCENARIOS["paper-room1-hard"] = dataclasses.replace(
    SCENARIOS["paper-room1"],
    name="paper-room1-hard",
    cross_arms=(1.5, 1.95),
    lighting_loss=(1 - 71 / 104, 1 - 432 / 434, 1 - 512 / 537, 1 - 513 / 537),
    decoy=(0.35, 2.25, 0.3, 0.12),
    **_HARD,  # type: ignore[arg-type]
)
SCENARIOS["paper-room2-hard"] = dataclasses.replace(
    SCENARIOS["paper-room2"],
    name="paper-room2-hard",
    cross_arms=(1.35, 1.95),
    lighting_loss=(1 - 252 / 286, 1 - 350 / 478, 1 - 535 / 575, 1 - 321 / 473),
    decoy=(0.35, 2.25, 0.3, 0.12),
    **_HARD,  # type: ignore[arg-type]
)

ROOM_SIZES: dict[str, Vec3] = {"room1": (3.6, 4.5, 2.5), "room2": (3.3, 4.5, 2.5)}


def scenario(name: str, **overrides: Any) -> ScenarioParams:
    if name not in SCENARIOS:
        raise KeyError(f"unknown scenario {name!r}; known: {', '.join(sorted(SCENARIOS))}")
    return dataclasses.replace(SCENARIOS[name], **overrides) if overrides else SCENARIOS[name]


_EMPTY_TUPLE_TYPES: dict[str, Any] = {"cross_arms": 0.0, "lighting_loss": 0.0, "decoy": 0.0}


def parse_override(text: str) -> tuple[str, Any]:
    """`name=value` -> (name, typed value) for a ScenarioParams field (tuples comma-separated)."""
    if "=" not in text:
        raise ValueError(f"expected name=value, got {text!r}")
    key, raw = (s.strip() for s in text.split("=", 1))
    fields = {f.name: f for f in dataclasses.fields(ScenarioParams)}
    if key not in fields:
        raise ValueError(f"unknown scenario parameter {key!r}; known: {', '.join(sorted(fields))}")
    default = getattr(ScenarioParams(), key)
    if key in _EMPTY_TUPLE_TYPES:
        default = (_EMPTY_TUPLE_TYPES[key],)

    def conv(proto: Any, s: str) -> Any:
        if isinstance(proto, bool):
            if s.lower() not in ("1", "0", "true", "false", "yes", "no"):
                raise ValueError(f"{key}: expected true or false, got {s!r}")
            return s.lower() in ("1", "true", "yes")
        if isinstance(proto, int):
            return int(s)
        if isinstance(proto, float):
            return float(s)
        return s

    try:
        if isinstance(default, tuple):
            parts = [p.strip() for p in raw.split(",") if p.strip()]
            proto = default[0] if default else ""
            return key, tuple(conv(proto, p) for p in parts)
        return key, conv(default, raw)
    except ValueError as exc:
        raise ValueError(f"bad value for {key}: {exc}") from None


@dataclass(slots=True)
class GridExtras:
    world: Any  # grid_world.GridWorld
    period_us: int


@dataclass(slots=True)
class World:
    params: ScenarioParams
    rooms: list[Room]
    robots: list[Robot]
    nodes: list[NodeConfig]
    up_links: dict[int, Link]
    down_links: dict[int, Link]
    node_truth: list[dict[str, Any]] = field(default_factory=list)
    grid: GridExtras | None = None


def _rng(seed: int, what: str) -> random.Random:
    return random.Random(f"wmsn-emulator:{seed}:{what}")


def _room_layout(names: tuple[str, ...]) -> list[Room]:
    rooms = []
    x = 0.0
    for name in names:
        if name not in ROOM_SIZES:
            raise ValueError(f"unknown room {name!r}; known: {', '.join(ROOM_SIZES)}")
        size = ROOM_SIZES[name]
        rooms.append(Room(name, (x, 0.0), size))
        x += size[0]
    return rooms


def _camera_spots(room: Room, p: ScenarioParams) -> list[tuple[Vec3, Vec3]]:
    x0, y0 = room.origin
    sx, sy, _ = room.size
    cx, cy = room.centre
    i = p.camera_inset
    corners = [
        (x0 + i, y0 + i),
        (x0 + sx - i, y0 + i),
        (x0 + sx - i, y0 + sy - i),
        (x0 + i, y0 + sy - i),
    ]
    spots = []
    for k in range(p.cameras_per_room):
        if k < 4:
            px, py = corners[k]
        else:
            px, py = (x0 + i, cy) if k == 4 else (x0 + sx - i, cy)
        dx, dy = px - cx, py - cy
        d = math.hypot(dx, dy) or 1.0
        tx = cx + dx / d * p.camera_target_shift
        ty = cy + dy / d * p.camera_target_shift
        spots.append(((px, py, p.camera_height), (tx, ty, p.camera_target_height)))
    return spots


def _link(
    p: ScenarioParams, rng: random.Random, node_id: int, offline: list[tuple[int, int]]
) -> Link:
    return Link(
        loss=rng.uniform(*p.loss),
        burst_fraction=rng.uniform(*p.burst_fraction),
        burst_mean_ms=p.burst_mean_ms,
        ack_loss=p.ack_loss,
        mac_retries=p.mac_retries,
        hops=p.hops,
        latency_ms=p.latency_ms,
        jitter_ms=p.jitter_ms,
        reorder_prob=p.reorder_prob,
        reorder_ms=p.reorder_ms,
        offline=list(offline),
    )


def _effects(
    p: ScenarioParams, seed: int, node_id: int, k: int, rooms: list[Room], cam: CameraModel | None
) -> CameraEffects | None:
    """Node k's hard-room effects, or None when the scenario switches none on."""
    if cam is None or not (
        p.lighting_loss or p.floor_index > 0.0 or p.decoy or p.partial_occlusion
    ):
        return None
    room = rooms[k // p.cameras_per_room] if rooms else None
    decoys: tuple[tuple[int, Vec3, float], ...] = ()
    if p.decoy and room is not None:
        x, y, z, radius = p.decoy
        decoys = ((1, (room.origin[0] + x, room.origin[1] + y, z), radius),)
    loss = (
        p.lighting_loss[(k % p.cameras_per_room) % len(p.lighting_loss)] if p.lighting_loss else 0.0
    )
    return CameraEffects(
        rng=_rng(seed, f"effects:{node_id}"),
        lighting_loss=loss,
        lighting_episode_ms=p.lighting_episode_ms,
        floor_index=p.floor_index,
        reflection_min=p.reflection_min,
        decoys=decoys,
        partial_occlusion=p.partial_occlusion,
    )


def _robot_settings(p: ScenarioParams) -> str:
    """The settings that decide where robots meet, as `--set` would give them."""
    size = (
        f"cross_arms={p.cross_arms[0]:g},{p.cross_arms[1]:g}"
        if p.cross_arms and p.trajectory == "cross"
        else f"trajectory_size={p.trajectory_size:g}"
    )
    return (
        f"robots={p.robots} in {len(p.rooms)} room{'s' if len(p.rooms) != 1 else ''}, "
        f"trajectory={p.trajectory}, {size}, speed={p.speed:g}, helmet_radius={p.helmet_radius:g}"
    )


def build(p: ScenarioParams, seed: int) -> World:
    """Concrete rooms, robots and nodes of scenario `p` for `seed`."""
    if p.sync not in ("coarse", "fine"):
        raise ValueError(f"sync must be 'coarse' or 'fine', got {p.sync!r}")
    rooms = _room_layout(p.rooms)
    rng_cam = _rng(seed, "cameras")
    rng_clock = _rng(seed, "clocks")
    rng_link = _rng(seed, "links")
    if p.cross_arms and len(p.cross_arms) != 2:
        raise ValueError(f"cross_arms takes two lengths (along X, along Y), got {p.cross_arms}")
    if p.decoy and len(p.decoy) != 4:
        raise ValueError(f"decoy takes x, y, z, radius, got {p.decoy}")
    if p.trajectory == "cross" and rooms and p.robots > 2 * len(rooms):
        raise ValueError(
            f"robots={p.robots} on the cross: at most two robots per room (half a lap apart); a "
            "third follows another onto an arm, meets it head-on after its U-turn and is caught "
            "between two robots with right of way (docs/emulator.md, 'Robots keep clear')"
        )
    robots: list[Robot] = []
    for r in range(p.robots):
        room = rooms[r % len(rooms)] if rooms else Room("none", (0.0, 0.0), (1.0, 1.0, 1.0))
        size, size_y = p.cross_arms if p.cross_arms else (p.trajectory_size, 0.0)
        traj = Trajectory(
            p.trajectory,
            room.centre,
            size if p.trajectory == "cross" else p.trajectory_size,
            p.speed,
            phase=0.5 * (r // max(1, len(rooms))),
            size_y=size_y if p.trajectory == "cross" else 0.0,
        )
        sig = 1 if p.same_signature else r + 1
        robots.append(Robot(r + 1, traj, p.robot_height, p.helmet_radius, sig))
    if len(robots) >= 2:
        # Robots never occupy the same space: the lower id has right of way (traffic.py). The
        # rule is decided here until it can no longer fail, so that settings it cannot resolve
        # are refused before a run, never in the middle of one.
        try:
            traffic = RightOfWay([(r.robot_id, r.trajectory, r.helmet_radius) for r in robots])
            traffic.settle()
        except ValueError as exc:
            raise ValueError(f"{_robot_settings(p)}: {exc}") from None
        robots = [dataclasses.replace(r, traffic=traffic) for r in robots]
    cameras: list[CameraModel | None] = []
    truths: list[dict[str, Any]] = []
    for room in rooms:
        for pos, target in _camera_spots(room, p):
            k1, k2, p1, p2, k3 = p.distortion
            s = p.distortion_spread
            kc = (k1 * (1 + rng_cam.uniform(-s, s)), k2 * (1 + rng_cam.uniform(-s, s)), p1, p2, k3)
            off = (rng_cam.gauss(0, p.principal_spread_px), rng_cam.gauss(0, p.principal_spread_px))
            cameras.append(CameraModel.pixy(pos, target, p.hfov_deg, kc, off))
    positions: list[tuple[Vec3, float]] = [
        ((c.position), c.heading()) for c in cameras if c is not None
    ]
    grid = None
    if p.grid_n:
        from gateway.emulator.grid_world import generate_grid

        gw = generate_grid(
            seed,
            n=p.grid_n,
            spacing=p.grid_spacing,
            placement_error=p.grid_placement_error,
            radio_range=p.grid_radio_range,
            vision_range=p.grid_vision_range,
            ranging_error=p.grid_ranging_error,
        )
        grid = GridExtras(gw, int(p.grid_report_period_s * 1e6))
        for k in range(len(gw.truth.ids)):
            cameras.append(None)
            x, y = (float(v) for v in gw.truth.positions[k])
            positions.append(((x, y, 0.0), float(gw.truth.headings[k])))
    n_nodes = len(cameras)
    late = set(rng_clock.sample(range(n_nodes), min(p.late_joiners, n_nodes)))
    drop = set(rng_link.sample(range(n_nodes), min(p.dropouts, n_nodes)))
    nodes: list[NodeConfig] = []
    up: dict[int, Link] = {}
    down: dict[int, Link] = {}
    blob = BlobModel(centroid_noise_px=p.centroid_noise_px, min_blob_height=p.min_blob_height)
    rng_res = _rng(seed, "resonators")
    for k, cam in enumerate(cameras):
        node_id = k + 1
        boot = rng_clock.uniform(*p.boot_spread_s) + (p.late_join_s if k in late else 0.0)
        join = boot + rng_clock.uniform(*p.join_delay_s)
        clock = NodeClock(int(boot * 1e6), rng_clock.gauss(0.0, p.clock_rate_ppm), p.loop_jitter_us)
        if p.clock_tolerance_pct > 0.0:
            clock.rate_ppm = rng_res.uniform(-1.0, 1.0) * p.clock_tolerance_pct * 1e4
        if p.clock_warm_ppm != 0.0:
            clock.warm_ppm = p.clock_warm_ppm * (1.0 if rng_res.random() < 0.5 else -1.0)
            clock.warm_tau_us = p.clock_warm_tau_s * 1e6
        nodes.append(
            NodeConfig(
                node_id=node_id,
                address64=0x0013A20040A00000 + node_id,
                address16=rng_link.randint(0x0001, 0xFFF0),
                camera=cam,
                clock=clock,
                join_us=int(join * 1e6),
                pixy_phase_us=rng_clock.randint(0, 19_999),
                pixy_rate_ppm=rng_clock.gauss(0.0, 30.0),
                pixy_read_us=p.pixy_read_us,
                baud=p.node_baud,
                blob_model=blob,
                detections=cam is not None,
                effects=_effects(p, seed, node_id, k, rooms, cam),
            )
        )
        offline = [(int(p.dropout_s[0] * 1e6), int(p.dropout_s[1] * 1e6))] if k in drop else []
        up[node_id] = _link(p, rng_link, node_id, offline)
        down[node_id] = dataclasses.replace(up[node_id], offline=list(offline))
        if p.outage_fraction > 0.0:
            for d, links in (("up", up), ("down", down)):
                links[node_id].outage_fraction = p.outage_fraction
                links[node_id].outage_mean_ms = p.outage_mean_ms
                links[node_id].outage_rng = _rng(seed, f"outage:{d}:{node_id}")
        pos, heading = positions[k]
        truths.append({"type": "node", "node": node_id, "position": list(pos), "heading": heading})
    if p.markers:
        _place_markers(nodes, p.marker_below_m)
    return World(p, rooms, robots, nodes, up, down, truths, grid)
