"""`wmsn-gateway emulate`: the emulated network on a pty in real time, or a fast capture.

    wmsn-gateway emulate --scenario paper-room1 [--api-mode 2] [--baud 115200] [--seed N]
    wmsn-gateway emulate --scenario S --duration 60 --fast --capture FILE [--truth FILE]
    wmsn-gateway emulate ... --firmware firmware/arduino/build-uno/wmsn_node.elf [--firmware-nodes 1,2]

Scenarios and parameters: docs/emulator.md (`--set name=value` changes any parameter).
`--firmware` runs the camera nodes as the real firmware in simavr (firmware/arduino/README.md,
"Firmware in the loop"), on the pty or with --fast alike.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from contextlib import ExitStack, closing
from typing import TYPE_CHECKING, Any

from gateway.commands import CommandError

if TYPE_CHECKING:
    from gateway.emulator.engine import FirmwareSpec
    from gateway.emulator.scenarios import World


def register(sub: Any) -> None:
    from gateway.emulator.scenarios import SCENARIOS

    p: argparse.ArgumentParser = sub.add_parser(
        "emulate",
        help="run an emulated camera network behind a virtual XBee coordinator",
        description="Run an emulated network. Without --fast: open a pseudo-terminal, print "
        "its path on the first line and run in real time until stopped. With --fast: write "
        "--duration simulated seconds to --capture as fast as possible, with a stand-in "
        "gateway that sends the sync beacons.",
    )
    p.add_argument("--scenario", default="paper-room1", choices=sorted(SCENARIOS))
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--api-mode", type=int, choices=(1, 2), default=2, help="coordinator AP")
    p.add_argument("--baud", type=int, default=115200, help="coordinator UART baud")
    p.add_argument("--ao", type=int, choices=(0, 1), default=0, help="AO=1 gives 0x91 frames")
    p.add_argument(
        "--sync", choices=("coarse", "fine"), default=None, help="sync mode of the beacons"
    )
    p.add_argument("--duration", type=float, default=None, help="simulated seconds")
    p.add_argument("--fast", action="store_true", help="no pty: write a capture at full speed")
    p.add_argument("--capture", metavar="FILE", help="write a capture of the port traffic")
    p.add_argument("--truth", metavar="FILE", help="write ground truth as JSON lines")
    p.add_argument("--calibration-obs", metavar="FILE", help="write OBS.json of the boards")
    p.add_argument(
        "--calibration-images", metavar="DIR", help="write PNG frames of the boards and BOARDS.json"
    )
    p.add_argument("--session", choices=("wand",), help="a calibration session (docs/emulator.md)")
    p.add_argument("--points", metavar="FILE", help="with --session wand: write POINTS.json")
    p.add_argument("--measurements", metavar="FILE", help="write MEAS.json (thesis-grid)")
    p.add_argument(
        "--exit-with-parent",
        action="store_true",
        help="stop when the process that started this one ends (how `demo` and "
        "`run --serial emulator` start it)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a scenario parameter, or the coordinator's radio with xbee.ap=0|1|2, "
        "xbee.function=router, xbee.silent=NODE,... (repeatable)",
    )
    p.add_argument(
        "--firmware",
        metavar="PATH.elf",
        help="run camera nodes as this firmware ELF in simavr (make -C firmware/arduino)",
    )
    p.add_argument(
        "--firmware-nodes",
        metavar="IDS",
        help="with --firmware: only these node ids, comma-separated (default: every camera node)",
    )
    p.set_defaults(func=run)


def _firmware_spec(args: argparse.Namespace, world: World) -> FirmwareSpec | None:
    """The FirmwareSpec of --firmware / --firmware-nodes (None without --firmware)."""
    from gateway.emulator.engine import FirmwareSpec
    from gateway.emulator.firmware_node import FirmwareError, build_harness, check_elf

    if args.firmware is None:
        if args.firmware_nodes is not None:
            raise CommandError("--firmware-nodes needs --firmware PATH.elf")
        return None
    ids: frozenset[int] | None = None
    if args.firmware_nodes is not None:
        try:
            ids = frozenset(int(x) for x in args.firmware_nodes.split(",") if x.strip())
        except ValueError:
            raise CommandError(
                f"--firmware-nodes: expected node ids like 1,2, got {args.firmware_nodes!r}"
            ) from None
        if not ids:
            raise CommandError("--firmware-nodes: no node ids given")
    try:
        spec = FirmwareSpec(check_elf(args.firmware), ids, build_harness())
        spec.select(world)
    except FirmwareError as exc:
        raise CommandError(f"--firmware: {exc}") from None
    except ValueError as exc:
        raise CommandError(f"{'--firmware-nodes' if ids else '--firmware'}: {exc}") from None
    return spec


def run(args: argparse.Namespace) -> int:
    import json

    from gateway.emulator.beacons import calibration_observations, grid_measurements, write_json
    from gateway.emulator.coordinator import split_radio_settings
    from gateway.emulator.engine import Emulator
    from gateway.emulator.fast import WALL_EPOCH_NS, run_fast
    from gateway.emulator.firmware_node import FirmwareError
    from gateway.emulator.pty import run_pty
    from gateway.emulator.scenarios import build, parse_override, scenario
    from gateway.io.capture import CaptureWriter

    overrides: dict[str, Any] = {}
    try:
        radio, args.set = split_radio_settings(args.set)  # xbee.NAME=VALUE: the coordinator's
        for item in args.set:
            k, v = parse_override(item)
            overrides[k] = v
        if args.sync:
            overrides["sync"] = args.sync
        params = scenario(args.scenario, **overrides)
        world = build(params, args.seed)
    except (ValueError, KeyError, TypeError) as exc:
        raise CommandError(str(exc).strip("'\"")) from None
    _check_node_ids(world, args.scenario, overrides)
    if args.duration is not None and args.duration <= 0:
        raise CommandError(f"--duration must be positive (simulated seconds), got {args.duration}")
    if args.fast and radio:
        raise CommandError("xbee.* settings are for the pty (without --fast)")
    if args.fast and args.duration is None and args.session is None:
        raise CommandError("--fast needs --duration (simulated seconds)")
    firmware = _firmware_spec(args, world)
    if args.calibration_obs:
        write_json(args.calibration_obs, calibration_observations(world, args.seed))
    if args.calibration_images:
        from gateway.emulator.render import write_calibration_images

        write_calibration_images(world, args.seed, args.calibration_images)
    if args.measurements:
        try:
            write_json(args.measurements, grid_measurements(world))
        except ValueError as exc:
            raise CommandError(str(exc)) from None
    meta = {
        "source": "emulator",
        "scenario": params.name,
        "seed": args.seed,
        "api_mode": args.api_mode,
        "baud": args.baud,
        "sync": params.sync,
        "fast": bool(args.fast),
        "wall_epoch_ns": WALL_EPOCH_NS if args.fast else None,
    }
    if firmware is not None:
        meta["firmware"] = {
            "elf": str(firmware.elf),
            "nodes": sorted(c.node_id for c in firmware.select(world)),
        }
    with ExitStack() as stack:
        try:
            cap = stack.enter_context(CaptureWriter(args.capture, meta)) if args.capture else None
            truth = stack.enter_context(open(args.truth, "w")) if args.truth else None
        except OSError as exc:
            raise CommandError(f"cannot write {exc.filename}: {exc.strerror}") from None
        if args.fast and args.session == "wand":
            from gateway.emulator.wand import run_wand_session

            run_wand_session(
                params,
                args.seed,
                args.duration,
                api_mode=args.api_mode,
                baud=args.baud,
                ao=args.ao,
                capture=cap,
                truth=truth,
                points=args.points,
            )
            return 0
        if args.fast:
            try:
                run_fast(
                    params,
                    args.seed,
                    args.duration,
                    api_mode=args.api_mode,
                    baud=args.baud,
                    ao=args.ao,
                    capture=cap,
                    truth=truth,
                    firmware=firmware,
                )
            except FirmwareError as exc:
                raise CommandError(f"firmware node failed: {exc}") from None
            if cap is not None:
                print(f"wrote {cap.records} records to {args.capture}", file=sys.stderr)
            return 0

        def sink(rec: dict[str, Any]) -> None:
            if truth is not None:
                truth.write(json.dumps(rec, separators=(",", ":")) + "\n")
                truth.flush()

        try:
            emu = Emulator(
                params,
                seed=args.seed,
                api_mode=args.api_mode,
                baud=args.baud,
                ao=args.ao,
                truth=sink if truth else False,
                firmware=firmware,
            )
            stack.enter_context(closing(emu))
            emu.coordinator.configure(radio)
            run_pty(emu, args.duration, capture=cap, stop_event=_parent_watch(args))
        except FirmwareError as exc:
            raise CommandError(f"firmware node failed: {exc}") from None
    return 0


def _check_node_ids(world: World, name: str, overrides: dict[str, Any]) -> None:
    """Every node id must fit the wire format (SPEC.md: 1..254, one byte with 0 for "none"
    and 255 for "every node"); a bigger grid is a CommandError saying the limit."""
    from protocol import layout as L

    lo, hi = next(f for f in L.DETECTION_HEADER.fields if f.name == "node_id").range
    ids = [n.node_id for n in world.nodes]
    if ids and (max(ids) > hi or min(ids) < lo):
        given = " ".join(f"{k}={v}" for k, v in overrides.items()) or "its defaults"
        raise CommandError(
            f"scenario {name} with {given} has {len(ids)} nodes (ids up to {max(ids)}), but node "
            f"ids are {lo}..{hi} (SPEC.md): at most {hi - lo + 1} nodes"
        )


def _parent_watch(args: argparse.Namespace) -> threading.Event | None:
    """With --exit-with-parent: an event set once this process's parent is gone (it runs in a
    session of its own, so nothing else would stop it if the gateway were killed)."""
    if not args.exit_with_parent:
        return None
    parent = os.getppid()
    gone = threading.Event()

    def watch() -> None:
        while not gone.wait(0.5):
            if os.getppid() != parent:
                gone.set()

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    return gone
