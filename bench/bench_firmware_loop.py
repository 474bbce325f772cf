"""Firmware in the loop: simulated seconds per wall second for N firmware nodes.

Runs paper-room1 (fine sync, seed 1) in `--fast` mode (gateway/emulator/fast.py's run_fast,
the code behind `emulate --fast`) for --duration simulated seconds, first with every node
the Python model (the baseline, same process), then with nodes 1..N as the real firmware in
simavr (`--firmware-nodes 1..N`, the rest Python), for each N asked. Prints, per run: wall
seconds, simulated seconds per wall second (above 1: `emulate --firmware` can keep up with
real time on the pty), the harnesses' CPU seconds per simulated second and node, the
firmware steps per simulated second and node, and the speed as a fraction of the
baseline's.

    python bench/bench_firmware_loop.py [--duration 20] [--nodes 1,2,4]

Needs the AVR toolchain and simavr (firmware/arduino/README.md); builds the ELF and harness.
"""

from __future__ import annotations

import argparse
import os
import resource
import time

from gateway.emulator.engine import FirmwareSpec
from gateway.emulator.fast import run_fast
from gateway.emulator.firmware_node import build_firmware, build_harness
from gateway.emulator.scenarios import scenario


def children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--nodes", default="1,2,4", help="firmware node counts to run")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    params = scenario("paper-room1", sync="fine")
    elf, harness = build_firmware(), build_harness()

    t0 = time.perf_counter()
    run_fast(params, args.seed, args.duration)
    base_wall = time.perf_counter() - t0
    base_speed = args.duration / base_wall
    print(f"paper-room1, fine sync, seed {args.seed}, {args.duration:g} simulated s per run")
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    print(f"baseline (Python nodes): {base_wall:.2f} s wall, {base_speed:.1f} sim s / wall s")
    print("| firmware nodes | wall s | sim s / wall s | harness CPU s / sim s / node "
          "| steps / sim s / node | speed vs baseline |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for n in (int(x) for x in args.nodes.split(",")):
        spec = FirmwareSpec(elf, frozenset(range(1, n + 1)), harness)
        cpu0 = children_cpu_s()
        t0 = time.perf_counter()
        emu = run_fast(params, args.seed, args.duration, firmware=spec)
        steps = sum(rt.firmware.steps for rt in emu.firmware_nodes if rt.firmware)
        wall = time.perf_counter() - t0
        cpu = children_cpu_s() - cpu0
        speed = args.duration / wall
        print(
            f"| {n} | {wall:.2f} | {speed:.2f} | {cpu / args.duration / n:.3f} "
            f"| {steps / args.duration / n:.0f} | {speed / base_speed:.4f} |"
        )
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
