"""`wmsn-gateway doctor`: find the coordinator, check its settings and the network, say what to fix.

    wmsn-gateway doctor                       the serial ports, with by-id names and USB ids
    wmsn-gateway doctor --serial PORT         find the XBee on PORT (any baud, API or
                                              transparent), read its settings, discover the
                                              nodes, listen to them, and name every problem
    wmsn-gateway doctor --serial PORT --fix   also write AP, BD and WR as the gateway needs,
                                              after asking (y/N; with no terminal only --yes)

The last line is "ok" when nothing is wrong (exit 0); otherwise each problem is one sentence
with its fix (exit 1). The gateway's baud and API mode come from the configuration like `run`'s
(`--config`, WMSN_* variables, --baud, --api-mode). The port work is gateway/io/doctor.py, the
rules gateway/core/commissioning.py.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, TextIO

from gateway.commands import CommandError


def register(sub: Any) -> None:
    p: argparse.ArgumentParser = sub.add_parser(
        "doctor",
        help="check the coordinator and the network, and say what to fix",
        description="List the serial ports; with --serial, find the XBee coordinator on the "
        "port at any baud and API mode (or transparent mode), read its settings, discover the "
        "nodes and listen to them, and name every problem in one sentence with its fix.",
    )
    p.add_argument("--serial", dest="serial_port", help="the coordinator's port")
    p.add_argument(
        "--config", type=Path, help="TOML configuration file (see deploy/wmsn-gateway.toml)"
    )
    p.add_argument("--baud", type=int, help="the baud the gateway uses (default: its config)")
    p.add_argument("--api-mode", type=int, choices=(1, 2), help="the gateway's AP (default 2)")
    p.add_argument(
        "--listen",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="how long to listen to the nodes, discovery included (default 10)",
    )
    p.add_argument(
        "--fix",
        action="store_true",
        help="write AP, BD and WR to the coordinator as the gateway needs them (asks first)",
    )
    p.add_argument("--yes", action="store_true", help="with --fix: do not ask")
    p.set_defaults(func=run)


def run(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    from gateway.commands.common import load_user_settings
    from gateway.core.commissioning import CODE_OF_BAUD, Wanted, diagnose
    from gateway.io.doctor import list_serial_ports

    settings = load_user_settings(
        args.config, {"serial.baud": args.baud, "serial.api_mode": args.api_mode}
    )
    want = Wanted(settings.serial.baud, settings.serial.api_mode)
    if want.baud not in CODE_OF_BAUD:
        raise CommandError(f"--baud {want.baud} is not a rate an XBee runs (9600 ... 230400)")
    if args.listen <= 0:
        raise CommandError(f"--listen must be positive, got {args.listen}")
    ports = list_serial_ports()
    print("serial ports:", file=out)
    for p in ports:
        print(f"  {p.describe()}", file=out)
    if not ports:
        print("  none found", file=out)
    port = args.serial_port
    if port is None:
        configured = settings.serial.port
        if configured in (None, "emulator"):
            print("pass the coordinator's port with --serial PORT", file=out)
            return 1
        port = configured
    if "://" not in port and not Path(port).exists():
        listing = ", ".join(p.device for p in ports) or "none found"
        raise CommandError(f"serial port {port} does not exist (ports present: {listing})")
    survey = _survey(port, want, args.listen, out)
    problems = diagnose(survey, want)
    fixable = survey.baud is not None and (
        survey.baud != want.baud or survey.api_mode != want.api_mode
    )
    if args.fix and fixable:
        assert survey.baud is not None and survey.api_mode is not None
        _report(problems, out)
        if not _confirmed(args, want):
            print("nothing written", file=out)
        else:
            _fix(port, survey.baud, survey.api_mode, want, out)
            survey = _survey(port, want, args.listen, out)
            problems = diagnose(survey, want)
    elif args.fix:
        print("--fix: nothing to write (AP and BD are as the gateway needs them)", file=out)
    return _report(problems, out)


def _survey(port: str, want: Any, listen_s: float, out: TextIO) -> Any:
    import serial

    from gateway.io.doctor import survey

    print(f"probing {port} ...", file=out, flush=True)
    try:
        s = survey(port, want, listen_s)
    except (serial.SerialException, OSError) as exc:
        raise CommandError(f"cannot open serial port {port}: {exc}") from None
    _print_survey(s, out)
    return s


def _print_survey(s: Any, out: TextIO) -> None:
    from gateway.core.commissioning import firmware_function
    from gateway.core.coordinator import BAUD_CODES

    if s.baud is None:
        return
    mode = "transparent mode (AP=0)" if s.api_mode == 0 else f"API mode AP={s.api_mode}"
    print(f"radio on {s.port}: answers at {s.baud} baud, {mode}", file=out)
    v = s.settings

    def show(name: str, fmt: str = "{:X}") -> str:
        return fmt.format(v[name]) if name in v else "-"

    if "VR" in v:
        print(f"  firmware  VR={v['VR']:04X} ({firmware_function(v['VR'], v.get('CE'))})", file=out)
    if s.api_mode == 0:
        return
    a64 = f"{v['SH']:08X}{v['SL']:08X}" if "SH" in v and "SL" in v else "-"
    bd = f"{v['BD']} ({BAUD_CODES.get(v['BD'], v['BD'])} baud)" if "BD" in v else "-"
    print(
        f"  HV={show('HV')} CE={show('CE')} ID={show('ID')} CH={show('CH', '0x{:02X}')} "
        f"AP={show('AP')} AO={show('AO')} BD={bd} NJ={show('NJ', '{:02X}')} "
        f"MY={show('MY', '{:04X}')} AI={show('AI', '{:02X}')}",
        file=out,
    )
    print(f"  address {a64}  NI {s.node_identifier or '-'}", file=out)
    if s.nodes is None:
        return
    print(f"nodes: {len(s.nodes)} joined (listened {s.listened_s:.0f} s)", file=out)
    for n in s.nodes:
        db = f"-{n.db} dBm" if n.db is not None else "DB ?"
        status = f"NodeStatus {n.statuses}" if n.statuses else "no NodeStatus yet (every 60 s)"
        print(
            f"  {n.name}  {n.address64:016X}  16-bit {n.address16:04X}  {db}  {status}  "
            f"DetectionReports {n.reports}{f'  other {n.other}' if n.other else ''}  "
            f"firmware {n.firmware or '?'}  "
            f"camera {_camera(n.camera)}",
            file=out,
        )


def _confirmed(args: argparse.Namespace, want: Any) -> bool:
    from gateway.core.commissioning import CODE_OF_BAUD

    if args.yes:
        return True
    if not sys.stdin.isatty():
        raise CommandError("--fix asks before it writes, and there is no terminal: add --yes")
    code = CODE_OF_BAUD[want.baud]
    answer = input(
        f"write AP={want.api_mode}, BD={code:X} ({want.baud} baud) and WR to the coordinator? "
        "[y/N] "
    )
    return answer.strip().lower() in ("y", "yes")


def _fix(port: str, baud: int, mode: int, want: Any, out: TextIO) -> None:
    from gateway.io.doctor import write_settings

    try:
        done = write_settings(port, baud, mode, want)
    except RuntimeError as exc:
        raise CommandError(f"--fix stopped: {exc}; set it in XCTU instead") from None
    print(f"wrote {', '.join(done)}; checking again", file=out, flush=True)


def _report(problems: list[str], out: TextIO) -> int:
    if not problems:
        print("ok", file=out)
        return 0
    print("problems:", file=out)
    for p in problems:
        print(f"  - {p}", file=out)
    return 1


def _camera(name: str | None) -> str:
    if name == "none":  # pixy_type 0: not recognised yet at boot, or lost (SPEC.md 5.3)
        return "none yet (if the next NodeStatus says so too, check the PIXY's ICSP cable)"
    return name or "?"
