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
"""

from __future__ import annotations

import random
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from gateway.emulator import radio
from gateway.emulator.coordinator import PROCESS_US, Coordinator, byte_time_us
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


def _rng(seed: int, what: str) -> random.Random:
    return random.Random(f"wmsn-emulator:{seed}:{what}")


@dataclass(slots=True)
class NodeRuntime:
    cfg: NodeConfig
    node: CameraNode
    up_link: Link
    down_link: Link
    rng_up: random.Random
    rng_down: random.Random
    joined: bool = False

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
        self.coordinator = Coordinator(
            self.sim.at,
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
        for cfg in self.world.nodes:
            rng_node = _rng(seed, f"node:{cfg.node_id}")
            node = CameraNode(
                self.sim, cfg, self.world.robots, rng_node, self._uplink, self._record
            )
            rt = NodeRuntime(
                cfg,
                node,
                self.world.up_links[cfg.node_id],
                self.world.down_links[cfg.node_id],
                _rng(seed, f"up:{cfg.node_id}"),
                _rng(seed, f"down:{cfg.node_id}"),
            )
            self.nodes[cfg.node_id] = rt
            self.coordinator.nodes[cfg.address64] = rt
            node.boot()
            self.sim.at(cfg.join_us, self._joined, rt)
        for rec in self.world.node_truth:
            self._record(rec)
        if self.world.grid is not None:
            self._schedule_grid_reports()
        if self.world.robots and self._truth_sink is not None:
            self.sim.at(0, self._robot_truth)
        self.sim.at(0, self.coordinator.emit, X.ModemStatus(X.ModemStatusCode.COORDINATOR_STARTED))

    # --- public API ---------------------------------------------------------------------------
    @property
    def now_us(self) -> int:
        return self.sim.now_us

    def write(self, data: bytes, at_us: int | None = None) -> None:
        """Bytes the gateway writes to the coordinator's serial port at `at_us` (default: now)."""
        t = self.sim.now_us if at_us is None else at_us
        if t < self.sim.now_us:
            raise ValueError(f"cannot write in the past: {t} us < now {self.sim.now_us} us")
        self.coordinator.serial_in(data, t)

    def advance_chunks(self, to_us: int) -> list[tuple[int, bytes]]:
        """Run to `to_us`; the frames the port output, each with the time its last byte left."""
        self.sim.run_until(to_us)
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
        return self.sim.next_time()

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

    def _uplink(self, node: CameraNode, rf: bytes) -> int:
        """The node writes a 0x10 to its XBee; returns when the node's UART is free again."""
        rt = self.nodes[node.cfg.node_id]
        fid = node._next_frame_id()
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
        rx_wire = len(X.encode_frame(X.ReceivePacket(COORDINATOR64, 0, 0x01, rf), 2))
        for t in deliveries:
            parsed = (
                t + byte_time_us(rx_wire, rt.cfg.baud) + rt.cfg.clock.loop_delay_us(rt.rng_down)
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
        rt.node.extra_messages.extend(M.encode(m) for m in msgs)
        rt.node._loop()
        self.sim.at(self.sim.now_us + grid.period_us, self._grid_report, rt, entries, seen, rnd + 1)


def iter_frames(chunks: list[tuple[int, bytes]], api_mode: int) -> Iterator[tuple[int, X.Frame]]:
    dec = X.FrameDecoder(api_mode)
    for t, c in chunks:
        for f in dec.feed(c):
            yield t, f
