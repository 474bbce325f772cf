"""A node's camera lost or swapped (SPEC 5.3) reaches the service as a CameraChanged event."""

from __future__ import annotations

from gateway.core.events import CameraChanged
from gateway.core.pipeline import Pipeline, PipelineConfig
from protocol import layout as L
from protocol.messages import NodeStatus, encode
from protocol.xbee import ReceivePacket


def test_a_camera_lost_or_changed_is_an_event_but_not_at_a_reboot() -> None:
    p = Pipeline(PipelineConfig.for_mode("fine"))

    def status(seq: int, pixy: int) -> list[object]:
        msg = NodeStatus(1, seq, L.DR_FLAG_PIXY_OK, 1, 0, 800 + seq, 900, pixy, 0)
        rx = ReceivePacket(0x0013A20000000001, 0x1001, 0x01, encode(msg))
        return [e for e in p.feed_received(float(seq), rx) if isinstance(e, CameraChanged)]

    assert status(0, L.PIXY_NONE) == []  # boot: no camera recognised yet
    assert status(1, L.PIXY_PIXY2) == [CameraChanged(1.0, 1, L.PIXY_NONE, L.PIXY_PIXY2)]
    assert status(2, L.PIXY_PIXY2) == []
    assert status(3, L.PIXY_NONE) == [CameraChanged(3.0, 1, L.PIXY_PIXY2, L.PIXY_NONE)]
    assert status(0, L.PIXY_NONE) == []  # rebooted: its boot status is no loss
