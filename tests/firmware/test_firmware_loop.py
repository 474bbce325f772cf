"""Firmware in the loop: the real ELF as every camera node of paper-room1, end to end.

`wmsn-gateway emulate --firmware ELF --fast` runs the four camera nodes as simavr instances
of the firmware (one ELF, each node's id written to its EEPROM by the harness) behind the
emulated radio and coordinator, with the stand-in gateway's fine-mode beacons, and writes a
capture; `calibrate cameras` turns the emulator's board observations into CAMERAS.json, and
`replay --cameras --out` runs the capture through the gateway's pipeline into poses. The
poses must be near the robot's true position, about as near as the Python node model's are
for the same scenario and seed, and every frame the firmware sent must decode. The same
seed must give the same bytes, on `--fast` and on the pty alike.
"""

from __future__ import annotations

import bisect
import contextlib
import io
import json
import os
import random
import statistics
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import serial

from gateway import cli
from gateway.emulator.engine import Emulator, FirmwareSpec
from gateway.emulator.fast import run_fast
from gateway.emulator.firmware_node import FirmwareCamera, FirmwareError, FirmwareNode
from gateway.emulator.scenarios import build, scenario
from gateway.io.capture import read_capture
from protocol import layout as L
from protocol import messages as M
from protocol import xbee as X
from protocol.messages import Block

pytestmark = pytest.mark.firmware

SEED = 0
SIM_S = 12
NODE64_BASE = 0x0013A20040A00000  # scenarios.build: address64 = base + node id
SETTINGS = ["--sync", "fine", "--set", "sync_period_s=2"]


@dataclass
class Run:
    capture: Path
    poses: list[dict[str, object]]
    robot_truth: list[tuple[float, list[float]]]
    replay_out: str


def _cli(*args: str) -> None:
    assert cli.main(list(args)) == 0, args


def _run(tmp: Path, firmware: Path | None) -> Run:
    tmp.mkdir()
    cap, truth, obs = tmp / "run.wcap", tmp / "truth.jsonl", tmp / "obs.json"
    cams, poses = tmp / "cameras.json", tmp / "poses.jsonl"
    args = ["emulate", "--seed", str(SEED), "--fast", "--duration", str(SIM_S), *SETTINGS]
    args += ["--capture", str(cap), "--truth", str(truth), "--calibration-obs", str(obs)]
    if firmware is not None:
        args += ["--firmware", str(firmware)]
    _cli(*args)
    _cli("calibrate", "cameras", str(obs), "--out", str(cams))
    replay = ["replay", str(cap), "--sync", "fine", "--cameras", str(cams), "--out", str(poses)]
    with contextlib.redirect_stdout(io.StringIO()) as out:
        _cli(*replay)
    robots = []
    for line in truth.read_text().splitlines():
        rec = json.loads(line)
        if rec["type"] == "robot":
            robots.append((rec["t"], rec["position"]))
    return Run(cap, [json.loads(x) for x in poses.read_text().splitlines()], robots, out.getvalue())


@pytest.fixture(scope="module")
def firmware_run(
    tmp_path_factory: pytest.TempPathFactory, firmware_elf: Path, harness: Path
) -> Run:
    return _run(tmp_path_factory.mktemp("loop") / "firmware", firmware_elf)


@pytest.fixture(scope="module")
def model_run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    return _run(tmp_path_factory.mktemp("loop") / "model", None)


def _truth_at(run: Run, t: float) -> np.ndarray:
    times = [r[0] for r in run.robot_truth]
    i = bisect.bisect(times, t)
    (t0, p0), (t1, p1) = run.robot_truth[i - 1], run.robot_truth[i]
    w = (t - t0) / (t1 - t0)
    return np.asarray(p0) * (1 - w) + np.asarray(p1) * w


def _errors_m(run: Run) -> list[float]:
    return [
        float(np.linalg.norm(np.asarray(p["position"]) - _truth_at(run, float(p["t"]))))  # type: ignore[arg-type]
        for p in run.poses
    ]


def test_every_frame_the_firmware_nodes_sent_decodes(firmware_run: Run) -> None:
    capture = read_capture(firmware_run.capture)
    assert capture.meta["firmware"]["nodes"] == [1, 2, 3, 4]
    decoder = X.FrameDecoder(2)
    reports: dict[int, list[M.DetectionReport]] = {n: [] for n in (1, 2, 3, 4)}
    statuses: list[M.NodeStatus] = []
    for rec in capture.records:
        if rec.direction != "rx":
            continue
        for frame in decoder.feed(rec.data):
            if not isinstance(frame, X.ReceivePacket):
                continue
            msg = M.decode(frame.data)  # raises on any payload the firmware got wrong
            # One ELF for all four nodes: each takes its id from EEPROM byte 0.
            assert msg.node_id == frame.src64 - NODE64_BASE  # type: ignore[union-attr]
            if isinstance(msg, M.DetectionReport):
                reports[msg.node_id].append(msg)
            else:
                assert isinstance(msg, M.NodeStatus), msg
                statuses.append(msg)
    assert decoder.stats.checksum_errors == 0 and decoder.stats.discarded_bytes == 0
    for node_id, rs in reports.items():
        # One report a second from about 1 s after boot, less what the bursty links lose.
        assert len(rs) >= SIM_S // 2, (node_id, len(rs))
        by_seq: dict[int, M.DetectionReport] = {}
        for r in rs:  # a lost ACK delivers a report twice: then the same report
            assert by_seq.setdefault(r.seq, r) == r
        by_time = sorted(by_seq.values(), key=lambda r: r.key_frames[0].time_ms)
        assert [r.seq for r in by_time] == sorted(by_seq), "seq must count the periods up"
        assert any(r.flags & L.DR_FLAG_FINE for r in rs)
    # The boot NodeStatus goes out right after the join, often into the links' first burst.
    assert statuses
    for st in statuses:
        # A CMUcam5 is recognised by its first frame; one that has seen nothing yet sent none,
        # and then a second status (seq 1) as soon as it is recognised (SPEC 5.3).
        want = L.PIXY_CMUCAM5 if st.pixy_frames else L.PIXY_NONE
        assert (st.fw_major, st.pixy_type) == (1, want) and st.seq in (0, 1), st
        if st.seq == 1:
            assert st.pixy_type == L.PIXY_CMUCAM5, st
    assert any(st.pixy_type == L.PIXY_CMUCAM5 for st in statuses)
    assert "0 bad payloads, 0 frame checksum errors" in firmware_run.replay_out


def test_the_gateway_gets_poses_near_the_truth_from_the_firmware_nodes(firmware_run: Run) -> None:
    poses = firmware_run.poses
    assert len(poses) >= 12, firmware_run.replay_out
    assert any(len(p["views"]) >= 3 for p in poses)  # type: ignore[arg-type]
    errors = _errors_m(firmware_run)
    assert statistics.median(errors) < 0.04, errors
    assert max(errors) < 0.15, errors


def test_firmware_poses_are_as_good_as_the_python_models(firmware_run: Run, model_run: Run) -> None:
    fw, model = _errors_m(firmware_run), _errors_m(model_run)
    assert len(firmware_run.poses) >= len(model_run.poses) - 3
    assert statistics.median(fw) < 1.5 * statistics.median(model) + 0.01, (fw, model)


def _fast_capture(path: Path, elf: Path, seed: int) -> bytes:
    _cli(
        "emulate", "--seed", str(seed), "--fast", "--duration", "3.5", *SETTINGS,
        "--firmware", str(elf), "--firmware-nodes", "1,2", "--capture", str(path),
    )  # fmt: skip
    return path.read_bytes()


def test_same_seed_gives_the_same_bytes(tmp_path: Path, firmware_elf: Path, harness: Path) -> None:
    a = _fast_capture(tmp_path / "a.wcap", firmware_elf, 5)
    b = _fast_capture(tmp_path / "b.wcap", firmware_elf, 5)
    assert a == b
    capture = read_capture(tmp_path / "a.wcap")
    assert capture.meta["firmware"]["nodes"] == [1, 2]
    senders = set()
    decoder = X.FrameDecoder(2)
    for rec in capture.records:
        for f in decoder.feed(rec.data) if rec.direction == "rx" else ():
            if isinstance(f, X.ReceivePacket):
                senders.add(f.src64 - NODE64_BASE)
    assert {1, 2} <= senders  # the firmware nodes did send (and nodes 3 and 4, Python, too)


def test_emulate_on_the_pty_runs_the_firmware(firmware_elf: Path, harness: Path) -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    emulate = ["emulate", "--duration", "6", "--seed", "2", "--firmware", str(firmware_elf)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "gateway.cli", *emulate, "--firmware-nodes", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/"), path
        data = bytearray()
        with serial.Serial(path, 115200, timeout=0.2) as port:
            while True:
                try:  # never ask for more than is waiting: a read cut by the close loses it
                    data += port.read(max(1, port.in_waiting))
                except (serial.SerialException, OSError):
                    break  # the emulator closed its side at the end of --duration
        _, err = proc.communicate(timeout=60)  # a hang guard, not a timed assertion
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    frames = X.FrameDecoder(2).feed(bytes(data))
    node2 = [
        M.decode(f.data)
        for f in frames
        if isinstance(f, X.ReceivePacket) and f.src64 == NODE64_BASE + 2
    ]
    # Boot within 1 s, NodeStatus at join, the first report a second or two later.
    assert node2 and all(m.node_id == 2 for m in node2), node2  # type: ignore[union-attr]
    assert any(isinstance(m, M.DetectionReport) for m in node2), node2


def test_a_missing_or_foreign_elf_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = tmp_path / "notes.elf"
    text.write_text("not a firmware\n")
    cases = [
        (tmp_path / "none.elf", "no such file"),
        (text, "not an ELF file"),
        (Path(sys.executable).resolve(), "not an AVR ELF"),
    ]
    for elf, message in cases:
        code = cli.main(["emulate", "--fast", "--duration", "1", "--firmware", str(elf)])
        assert code == 2
        assert message in capsys.readouterr().err, elf


def test_firmware_nodes_must_be_camera_nodes_of_the_scenario(
    firmware_elf: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["emulate", "--fast", "--duration", "1", "--firmware", str(firmware_elf)]
    assert cli.main([*base, "--firmware-nodes", "7"]) == 2
    assert "no node 7 in scenario paper-room1 (nodes 1..4)" in capsys.readouterr().err
    assert cli.main([*base, "--scenario", "thesis-grid", "--firmware-nodes", "3"]) == 2
    assert "node 3 has no camera" in capsys.readouterr().err


def test_an_input_from_the_firmwares_past_is_refused(firmware_elf: Path, harness: Path) -> None:
    world = build(scenario("paper-room1"), SEED)
    cfg = world.nodes[0]
    fc = FirmwareCamera(cfg, world.robots, random.Random(1), firmware_elf, harness)
    try:
        fc.start_step(cfg.clock.boot_us + 10_000)
        fc.finish_step()
        fc.uart_in(cfg.clock.boot_us + 9_000, b"\x7e")
        with pytest.raises(FirmwareError, match="came after the firmware ran to"):
            fc.start_step(cfg.clock.boot_us + 20_000)
    finally:
        fc.close()


def test_the_harness_never_runs_out_of_room_for_pixy_frames(
    firmware_elf: Path, harness: Path
) -> None:
    # The harness keeps 4096 frame changes not yet shown; shown ones must make room again.
    with FirmwareNode(firmware_elf, 1, harness=harness) as node:
        for batch in range(3):
            base = batch * 30_000
            for k in range(3000):
                node.set_pixy_frame(base + k, [Block(1, k % 300, 50, 10, 10)])
            node.advance_to(base + 25_000)  # one 20 ms PIXY frame takes them all
        assert node.now_us >= 85_000


def test_a_fast_run_stops_every_harness_it_started(firmware_elf: Path, harness: Path) -> None:
    spec = FirmwareSpec(firmware_elf, frozenset({1}), harness)
    emu = run_fast(scenario("paper-room1"), SEED, 0.2, firmware=spec)
    (fc,) = [rt.firmware for rt in emu.firmware_nodes]
    assert fc is not None and fc.fw._proc.poll() == 0  # told to quit, and it did


class _Records:
    """What run_fast needs of a capture: (direction, bytes, time) in memory."""

    def __init__(self) -> None:
        self.records: list[tuple[str, bytes, int]] = []

    def write(
        self, direction: str, data: bytes, mono_ns: int | None = None, wall_ns: int | None = None
    ) -> None:
        assert mono_ns is not None
        self.records.append((direction, bytes(data), mono_ns // 1000))


def test_output_does_not_depend_on_how_the_run_is_chunked(
    firmware_elf: Path, harness: Path
) -> None:
    # The pty advances the emulator to wall-clock instants, --fast in 50 ms steps (and to the
    # beacon rounds): given the same writes at the same times, the bytes must be the same.
    params = scenario("paper-room1", sync="fine", sync_period_s=2.0)
    spec = FirmwareSpec(firmware_elf, frozenset({1, 2}), harness)
    fast = _Records()
    run_fast(params, 7, 4.0, capture=fast, firmware=spec)
    writes = [(t, data) for d, data, t in fast.records if d == "tx"]
    want = b"".join(data for d, data, _ in fast.records if d == "rx")
    senders = {
        f.src64 - NODE64_BASE
        for f in X.FrameDecoder(2).feed(want)
        if isinstance(f, X.ReceivePacket)
    }
    assert len(writes) == 2 and {1, 2} <= senders

    rng = random.Random(11)
    got = bytearray()
    emu = Emulator(params, seed=7, firmware=spec)
    try:
        t = 0
        while t < 4_000_000:
            t = min(4_000_000, t + rng.choice((1, 37, 600, 1_900, 7_000, 33_000)))
            if writes and writes[0][0] <= t:
                t = writes[0][0]
            got += emu.advance(t)
            while writes and writes[0][0] == t:
                emu.write(writes.pop(0)[1], t)
    finally:
        emu.close()
    assert bytes(got) == want
