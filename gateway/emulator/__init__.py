"""The emulator: a simulated room of camera nodes, their radio and the XBee coordinator.

It produces bytes only through `protocol` (like the firmware does) and never imports
gateway.core, gateway.geometry or gateway.calibration, so tests do not check the gateway
against itself. Entry points: `engine.Emulator` (in-process, simulated time),
`pty.run_pty` (a real pseudo-terminal in real time) and `engine.run_fast` (a capture as fast as
the machine can). Scenarios and their parameters: `scenarios.py` and docs/emulator.md.
"""
