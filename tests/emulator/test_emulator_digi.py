"""digi-xbee, Digi's own Python library, as an oracle: it must take the emulator for an XBee.

`XBeeDevice.open()` on the emulator's pty reads the module's parameters (AP, HV, VR, SH, SL, NI,
MY, AO ...) and its Zigbee role with a ZDO Node Descriptor request; network discovery (NT, ND)
must find every node; `read_data` must hand back a node's RF data, which `protocol` decodes.
"""

from __future__ import annotations

import io
import threading
import time

from digi.xbee.devices import XBeeDevice
from digi.xbee.models.mode import OperatingMode
from digi.xbee.models.protocol import XBeeProtocol
from emu_live import HeldLink

from gateway.emulator.engine import COORDINATOR64, Emulator
from gateway.emulator.pty import run_pty
from gateway.emulator.scenarios import scenario
from protocol import messages as M


def test_digi_xbee_opens_the_pty_discovers_every_node_and_reads_their_data() -> None:
    emu = Emulator(scenario("paper-room1"), seed=2)
    link = HeldLink()
    stop = threading.Event()
    runner = threading.Thread(
        target=run_pty,
        args=(emu, 60.0),
        kwargs={"link": link, "out": io.StringIO(), "stop_event": stop},
    )
    device = XBeeDevice(link.path, 115200)
    runner.start()
    try:
        device.open()
        assert device.operating_mode == OperatingMode.ESCAPED_API_MODE
        assert device.get_protocol() == XBeeProtocol.ZIGBEE
        assert int(str(device.get_64bit_addr()), 16) == COORDINATOR64
        assert device.get_node_id() == "COORDINATOR"
        assert device.get_parameter("NP") == b"\x00\x54"
        while not all(rt.joined for rt in emu.nodes.values()):
            time.sleep(0.05)
        network = device.get_network()
        network.set_discovery_timeout(3.2)  # the shortest NT an XBee ZB accepts
        network.start_discovery_process()
        while network.is_discovery_running():
            time.sleep(0.05)
        found = {(int(str(d.get_64bit_addr()), 16), d.get_node_id()) for d in network.get_devices()}
        assert found == {(rt.cfg.address64, rt.name) for rt in emu.nodes.values()}
        message = device.read_data(10)
        assert message is not None
        sender = int(str(message.remote_device.get_64bit_addr()), 16)
        assert sender in {rt.cfg.address64 for rt in emu.nodes.values()}
        decoded = M.decode(bytes(message.data))
        assert isinstance(decoded, M.NodeStatus | M.DetectionReport)
        assert emu.nodes[decoded.node_id].cfg.address64 == sender
    finally:
        if device.is_open():
            device.close()
        stop.set()
        runner.join()
        link.really_close()
