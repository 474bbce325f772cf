"""The emulator as one discrete-event simulation, usable in-process.

    emu = Emulator(scenario("paper-room1"), seed=1, api_mode=2)
    emu.write(frame_bytes, at_us=...)     # what the gateway writes to the coordinator's port
    out = emu.advance(to_us)              # what the coordinator's port outputs up to to_us
    emu.truth                             # ground-truth records (dicts) produced so far

Time is simulated, in integer microseconds since the emulator started (= gateway time in
`--fast` mode, whose stand-in gateway's clock is perfect). The output of a run is a pure
function of the scenario, the seed and the sequence of (time, bytes) written: the real-time pty
mode (gateway/emulator/pty.py) drives the very same object with wall-clock times, so a pty run
and a fast run given the same inbound bytes at the same simulated times produce the same bytes.
AT queries draw from their own random stream, so asking them never changes what nodes do.

Firmware in the loop (`firmware=FirmwareSpec(elf)`): the scenario's camera nodes (or the ones
`FirmwareSpec.node_ids` names) run as simavr instances of the real firmware
(firmware_node.FirmwareCamera) instead of the Python model (node.py); the others, if any, stay
Python. Each firmware node's PIXY frames come from the same camera model, its UART hears what
its XBee would pass on (0x8A joined, 0x90 beacons, 0x8B statuses for its own 0x10s) and the
0x10 frames it writes go through the same radio links and coordinator. The firmware runs ahead
of the event queue, in steps the harnesses of all firmware nodes take at the same time (one
process each): the queue only runs up to where every node's output is known, and a node only
runs as far as no input can reach it unseen. Inputs come from the gateway's frames, through
the coordinator, at least DOWNLINK_LEAD_US (the XBee's turnaround and one radio attempt) after
the coordinator's next event, and from the node's own frames (0x8B), at least the turnaround
after them (firmware_node.FirmwareCamera says how it keeps to that, and checks it). So a fast
run takes steps of up to a fast-mode step, not of a radio attempt. Same seed, same inbound
bytes: same outbound bytes (two events at the very same microsecond may swap places between
differently chunked runs, pty against --fast). Key-frame truth records come only from Python
nodes (the firmware's sampling instants are not observable).
"""

from __future__ import annotations

import heapq
import random
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gateway.emulator import radio
from gateway.emulator.coordinator import MAX_PAYLOAD, PROCESS_US, Coordinator, byte_time_us
from gateway.emulator.firmware_node import FirmwareCamera, build_harness
from gateway.emulator.node import CameraNode, NodeConfig
from gateway.emulator.radio import Link
from gateway.emulator.scenarios import ScenarioParams, World, build
from gateway.emulator.sim import Sim
from protocol import layout as L
from protocol import messages as M
from protocol import xbee as X

COORDINATOR64 = 0x0013A20040B0C0DE
PAN_ID = 0x0000000000001234
CHANNEL = 0x11  # 2435 MHz, where the paper's packet analyser listened
TRUTH_STEP_US = 10_000
# The shortest way from a coordinator event to a node's UART: the XBee's turnaround and one
# radio attempt of an empty payload.
DOWNLINK_LEAD_US = PROCESS_US + radio.airtime_us(0)


def _rng(seed: int, what: str) -> random.Random:
    return random.Random(f"wmsn-emulator:{seed}:{what}")


@dataclass(frozen=True, slots=True)
class FirmwareSpec:
    """Which nodes run as the real firmware: `elf` (an AVR ELF), on `node_ids` (None: every
    camera node), with the simavr harness at `harness` (None: build firmware/arduino's)."""

    elf: Path
    node_ids: frozenset[int] | None = None
    harness: Path | None = None

    def select(self, world: World) -> list[NodeConfig]:
        """The nodes of `world` to run as firmware; ValueError naming a node that cannot."""
        cameras = [c for c in world.nodes if c.camera is not None and c.detections]
        if self.node_ids is None:
            if not cameras:
                raise ValueError(
                    f"scenario {world.params.name} has no camera nodes to run as firmware"
                )
            return cameras
        known = {c.node_id: c for c in world.nodes}
        for node_id in sorted(self.node_ids):
            cfg = known.get(node_id)
            if cfg is None:
                raise ValueError(
                    f"no node {node_id} in scenario {world.params.name} "
                    f"(nodes {min(known, default=0)}..{max(known, default=0)})"
                )
            if cfg.camera is None or not cfg.detections:
                raise ValueError(f"node {node_id} has no camera: it cannot run the firmware")
        return [c for c in world.nodes if c.node_id in self.node_ids]


@dataclass(slots=True)
class NodeRuntime:
    cfg: NodeConfig
    node: CameraNode | None  # the Python model, or None when the node runs as `firmware`
    up_link: Link
    down_link: Link
    rng_up: random.Random
    rng_down: random.Random
    joined: bool = False
    firmware: FirmwareCamera | None = None

    @property
    def name(self) -> str:
        return f"CAM{self.cfg.node_id:02d}"


class Emulator:
    """A scenario's nodes, radio and coordinator; see the module docstring."""

    def __init__(
        self,
        params: ScenarioParams,
        seed: int = 0,
        api_mode: int = 2,
        baud: int = 115200,
        ao: int = 0,
        truth: bool | Callable[[dict[str, Any]], None] = True,
        firmware: FirmwareSpec | None = None,
    ) -> None:
        self.params = params
        self.seed = seed
        self.sim = Sim()
        self.world: World = build(params, seed)
        self.truth: list[dict[str, Any]] = []
        if callable(truth):
            self._truth_sink: Callable[[dict[str, Any]], None] | None = truth
        else:
            self._truth_sink = self.truth.append if truth else None
        self._coordinator_events: list[int] = []  # heap: when the coordinator acts next
        self.firmware_nodes: list[NodeRuntime] = []
        self.coordinator: Coordinator[NodeRuntime] = Coordinator(
            self._coordinator_at,
            lambda: self.sim.now_us,
            api_mode,
            baud,
            COORDINATOR64,
            PAN_ID,
            CHANNEL,
            _rng(seed, "coordinator-at"),
            ao,
        )
        self.coordinator.send_to_node = self._downlink
        self._emitted = 0
        self.nodes: dict[int, NodeRuntime] = {}
        as_firmware = {c.node_id for c in firmware.select(self.world)} if firmware else set()
        if firmware is not None and firmware.harness is None:
            firmware = FirmwareSpec(firmware.elf, firmware.node_ids, build_harness())
        try:
            for cfg in self.world.nodes:
                self._add_node(cfg, firmware if cfg.node_id in as_firmware else None)
        except BaseException:
            self.close()
            raise
        for rec in self.world.node_truth:
            self._record(rec)
        if self.world.grid is not None:
            self._schedule_grid_reports()
        if self.world.robots and self._truth_sink is not None:
            self.sim.at(0, self._robot_truth)
        self.sim.at(0, self.coordinator.emit, X.ModemStatus(X.ModemStatusCode.COORDINATOR_STARTED))

    def _add_node(self, cfg: NodeConfig, firmware: FirmwareSpec | None) -> None:
        seed = self.seed
        rng_node = _rng(seed, f"node:{cfg.node_id}")
        rt = NodeRuntime(
            cfg,
            None,
            self.world.up_links[cfg.node_id],
            self.world.down_links[cfg.node_id],
            _rng(seed, f"up:{cfg.node_id}"),
            _rng(seed, f"down:{cfg.node_id}"),
        )
        self.nodes[cfg.node_id] = rt
        self.coordinator.nodes[cfg.address64] = rt
        if firmware is not None:
            fc = FirmwareCamera(cfg, self.world.robots, rng_node, firmware.elf, firmware.harness)
            rt.firmware = fc
            self.firmware_nodes.append(rt)
            # The node's XBee tells the sketch it has joined (0x8A status 2).
            joined = X.ModemStatus(X.ModemStatusCode.JOINED_NETWORK)
            fc.uart_in(cfg.join_us, X.encode_frame(joined, 2))
        else:
            rt.node = CameraNode(
                self.sim, cfg, self.world.robots, rng_node, self._uplink, self._record
            )
            rt.node.boot()
        self.sim.at(cfg.join_us, self._joined, rt)

    # --- public API ---------------------------------------------------------------------------
    @property
    def now_us(self) -> int:
        return self.sim.now_us

    def close(self) -> None:
        """Stop the firmware nodes' simulators (nothing to do without firmware nodes)."""
        for rt in self.firmware_nodes:
            assert rt.firmware is not None
            rt.firmware.close()

    def write(self, data: bytes, at_us: int | None = None) -> None:
        """Bytes the gateway writes to the coordinator's serial port at `at_us` (default: now)."""
        t = self.sim.now_us if at_us is None else at_us
        if t < self.sim.now_us:
            raise ValueError(f"cannot write in the past: {t} us < now {self.sim.now_us} us")
        self.coordinator.serial_in(data, t)

    def advance_chunks(self, to_us: int) -> list[tuple[int, bytes]]:
        """Run to `to_us`; the frames the port output, each with the time its last byte left."""
        self._run_until(to_us)
        out = self.coordinator.out
        k = self._emitted
        n = len(out)
        while k < n and out[k][0] <= to_us:
            k += 1
        chunks = out[self._emitted : k]
        self._emitted = k
        if k > 4096:  # keep the list short on long runs
            del out[:k]
            self._emitted = 0
        return chunks

    def advance(self, to_us: int) -> bytes:
        """Run to `to_us`; the bytes the coordinator's port output up to then."""
        return b"".join(c for _, c in self.advance_chunks(to_us))

    def next_output_us(self) -> int | None:
        """When the next output frame completes, if one is already queued."""
        out = self.coordinator.out
        return out[self._emitted][0] if self._emitted < len(out) else None

    def next_event_us(self) -> int | None:
        """When something next happens: an event, or the firmware nodes need to run on."""
        t = self.sim.next_time()
        if self.firmware_nodes:
            known = min(rt.firmware.reached_us for rt in self.firmware_nodes if rt.firmware)
            t = known if t is None else min(t, known)
        return t

    # --- wiring -------------------------------------------------------------------------------
    def _record(self, rec: dict[str, Any]) -> None:
        if self._truth_sink is not None:
            self._truth_sink(rec)

    def _robot_truth(self) -> None:
        t = self.sim.now_us / 1e6
        for r in self.world.robots:
            self._record(
                {"type": "robot", "robot": r.robot_id, "t": t, "position": list(r.position(t))}
            )
        self.sim.at(self.sim.now_us + TRUTH_STEP_US, self._robot_truth)

    def _joined(self, rt: NodeRuntime) -> None:
        rt.joined = True
        if not rt.up_link.is_offline(self.sim.now_us):
            self.coordinator.joined(rt)

    def _coordinator_at(self, t_us: int, fn: Callable[..., None], *args: Any) -> None:
        if self.firmware_nodes:
            heapq.heappush(self._coordinator_events, t_us)
        self.sim.at(t_us, fn, *args)

    def _next_coordinator_event_us(self) -> int:
        """The coordinator's next event (a frame from the gateway parsed, ...); only its events
        can send anything to a node (they are all it does besides answering the radio)."""
        ev = self._coordinator_events
        while ev and ev[0] < self.sim.now_us:
            heapq.heappop(ev)
        return ev[0] if ev else 1 << 62

    def _run_until(self, to_us: int) -> None:
        """sim.run_until with the firmware nodes run ahead of it (module docstring)."""
        fws = [(rt, rt.firmware) for rt in self.firmware_nodes if rt.firmware is not None]
        if not fws:
            self.sim.run_until(to_us)
            return
        while True:
            bound = min(to_us, self._next_coordinator_event_us()) + DOWNLINK_LEAD_US
            started = [(rt, fc) for rt, fc in fws if fc.start_step(bound)]
            for rt, fc in started:
                for t_done, frame in fc.finish_step():
                    self._firmware_frame(rt, frame, t_done)
            known = min(fc.reached_us for _, fc in fws)
            self.sim.run_until(min(to_us, known))
            if self.sim.now_us >= to_us:
                return

    def _firmware_frame(self, rt: NodeRuntime, frame: X.Frame, t_done: int) -> None:
        """A firmware node's XBee has read a whole API frame from the node's UART at `t_done`.

        Handled as soon as the frame is known (before the queue reaches `t_done`): its radio
        link and its random stream are the node's own, so nothing else changes its outcome.
        """
        fc = rt.firmware
        assert fc is not None
        if not isinstance(frame, X.TransmitRequest):
            return  # the sketch sends nothing else; an XBee would answer AT frames, not needed
        rf = frame.data
        t = t_done + PROCESS_US
        retries = 0
        if len(rf) > MAX_PAYLOAD:
            status = X.DeliveryStatus.PAYLOAD_TOO_LARGE
        elif frame.dest64 not in (0, COORDINATOR64):
            status = X.DeliveryStatus.ADDRESS_NOT_FOUND
        elif t_done < rt.cfg.join_us:  # (what rt.joined will say at t_done)
            status = X.DeliveryStatus.NOT_JOINED
        else:
            outcome = radio.unicast(rt.up_link, t, len(rf), rt.rng_up)
            for t_rx in outcome.deliveries:
                self.sim.at(t_rx, self.coordinator.received, rt, rf)
            t, retries = outcome.done_us, outcome.retries
            status = (
                X.DeliveryStatus.SUCCESS
                if outcome.success
                else X.DeliveryStatus.NETWORK_ACK_FAILURE
            )
        if frame.frame_id:
            reply = X.TransmitStatus(frame.frame_id, 0x0000, min(retries, 255), status, 0)
            fc.uart_in(t, X.encode_frame(reply, 2))

    def _uplink(self, node: CameraNode, rf: bytes) -> int:
        """The node writes a 0x10 to its XBee; returns when the node's UART is free again."""
        rt = self.nodes[node.cfg.node_id]
        fid = node.next_frame_id()
        wire = X.encode_frame(X.TransmitRequest(fid, X.COORDINATOR64, X.UNKNOWN16, 0, 0, rf), 2)
        now = self.sim.now_us
        uart_done = now + byte_time_us(len(wire), node.cfg.baud)
        start = uart_done + PROCESS_US
        if not rt.joined:
            self.sim.at(start, node.tx_done, False)
            return uart_done
        outcome = radio.unicast(rt.up_link, start, len(rf), rt.rng_up)
        for t in outcome.deliveries:
            self.sim.at(t, self.coordinator.received, rt, rf)
        self.sim.at(outcome.done_us, node.tx_done, outcome.success)
        return uart_done

    def _downlink(self, rt: NodeRuntime, rf: bytes, frame_id: int) -> None:
        """The coordinator sends RF data to a node (frame_id -1: broadcast, no status)."""
        now = self.sim.now_us + PROCESS_US
        if frame_id < 0:
            deliveries: tuple[int, ...] = ()
            if not rt.down_link.is_offline(now) and rt.rng_down.random() >= rt.down_link.loss:
                deliveries = (now + radio.airtime_us(len(rf)) * rt.down_link.hops,)
            done, success, retries = now, True, 0
        else:
            o = radio.unicast(rt.down_link, now, len(rf), rt.rng_down)
            deliveries, done, success, retries = o.deliveries, o.done_us, o.success, o.retries
        rx_frame = X.encode_frame(X.ReceivePacket(COORDINATOR64, 0, 0x01, rf), 2)
        for t in deliveries:
            if rt.firmware is not None:
                rt.firmware.uart_in(t, rx_frame)
                continue
            assert rt.node is not None
            parsed = (
                t
                + byte_time_us(len(rx_frame), rt.cfg.baud)
                + rt.cfg.clock.loop_delay_us(rt.rng_down)
            )
            self.sim.at(parsed, rt.node.beacon_parsed, rf)
        if frame_id > 0:
            status = X.DeliveryStatus.SUCCESS if success else X.DeliveryStatus.NETWORK_ACK_FAILURE
            frame = X.TransmitStatus(frame_id, rt.cfg.address16, min(retries, 255), status, 0)
            self.sim.at(done, self.coordinator.emit, frame)

    # --- thesis grid: ranging and vision reports ------------------------------------------
    def _schedule_grid_reports(self) -> None:
        grid = self.world.grid
        assert grid is not None
        gw = grid.world
        ids = [int(i) for i in gw.truth.ids]
        neighbours: dict[int, list[tuple[int, float]]] = {i: [] for i in ids}
        for a, b, d in gw.ranges:
            neighbours[int(a)].append((int(b), float(d)))
            neighbours[int(b)].append((int(a), float(d)))
        for node_id in ids:
            rt = self.nodes[node_id]
            entries = sorted(neighbours[node_id])
            vision = gw.vision.get(node_id)
            seen = [] if vision is None else [(float(r), float(b)) for r, b in vision]
            first = rt.cfg.join_us + 500_000 + 37_000 * node_id
            self.sim.at(first, self._grid_report, rt, entries, seen, 0)

    def _grid_report(
        self,
        rt: NodeRuntime,
        entries: list[tuple[int, float]],
        seen: list[tuple[float, float]],
        rnd: int,
    ) -> None:
        grid = self.world.grid
        assert grid is not None
        msgs: list[M.Message] = []
        rparts = [
            entries[i : i + L.RANGING_MAX_ENTRIES]
            for i in range(0, len(entries), L.RANGING_MAX_ENTRIES)
        ] or [[]]
        for k, part in enumerate(rparts):
            msgs.append(
                M.RangingReport(
                    rt.cfg.node_id,
                    rnd & 0xFFFF,
                    tuple(M.RangingEntry(n, min(0xFFFF, round(d * 1000))) for n, d in part),
                    k,
                    len(rparts),
                )
            )
        vparts = [
            seen[i : i + L.VISION_MAX_ENTRIES] for i in range(0, len(seen), L.VISION_MAX_ENTRIES)
        ] or [[]]
        for k, vpart in enumerate(vparts):
            msgs.append(
                M.VisionReport(
                    rt.cfg.node_id,
                    rnd & 0xFFFF,
                    tuple(
                        M.VisionEntry(
                            min(0xFFFF, round(r * 1000)),
                            max(-31416, min(31416, round(b * L.ANGLE_SCALE))),
                        )
                        for r, b in vpart
                    ),
                    None,
                    k,
                    len(vparts),
                )
            )
        assert rt.node is not None  # grid nodes have no camera, so never run the firmware
        rt.node.extra_messages.extend(M.encode(m) for m in msgs)
        rt.node.poll()
        self.sim.at(self.sim.now_us + grid.period_us, self._grid_report, rt, entries, seen, rnd + 1)


def iter_frames(chunks: list[tuple[int, bytes]], api_mode: int) -> Iterator[tuple[int, X.Frame]]:
    dec = X.FrameDecoder(api_mode)
    for t, c in chunks:
        for f in dec.feed(c):
            yield t, f
