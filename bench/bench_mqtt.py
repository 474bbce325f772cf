"""Poses per second through the MQTT bridge against paho publishing the same payloads directly.

A real Mosquitto on 127.0.0.1 (the tests' fixture, tests/mqtt/mqtt_broker.py). For QoS 0 and 1:

- baseline: one paho client publishing N pose payloads (the bridge's own encoding) to the
  broker, with the bridge's in-flight window (20), timed until the last is acknowledged by
  paho's on_publish;
- bridge: gateway.mqtt.MqttBridge on its own event loop, fed the same N poses through a
  Runtime's subscriber queue in bursts of 500, timed until its counters say all were published.

Same process, same broker, same payloads. Prints both rates, the ratio bridge / direct, and how
many poses the bridge dropped (its queue is sized so none should be).
Usage: ``python bench/bench_mqtt.py [N]`` (needs the mosquitto binary).
"""

from __future__ import annotations

import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Literal

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "mqtt"))

from bridge_runtime import BridgeThread, RecordRuntime, pose_record
from mqtt_broker import Broker, wait_until

from gateway.config import MqttSettings
from gateway.io.json_records import encode_event

BURST = 500
INFLIGHT = 20
QoS = Literal[0, 1, 2]
QOS_MEASURED: tuple[QoS, ...] = (0, 1)


def direct(broker: Broker, payloads: list[bytes], qos: QoS) -> float:
    client = mqtt.Client(CallbackAPIVersion.VERSION2)
    done = threading.Event()
    count = [0]

    def on_publish(*_: object) -> None:
        count[0] += 1
        if count[0] == len(payloads):
            done.set()

    client.on_publish = on_publish
    client.max_inflight_messages_set(INFLIGHT)
    client.connect(broker.host, broker.port)
    client.loop_start()
    t0 = time.perf_counter()
    for p in payloads:
        client.publish("direct/robots/1/pose", p, qos=qos)
    if not done.wait(120):
        raise RuntimeError("the broker did not acknowledge every direct publish")
    dt = time.perf_counter() - t0
    client.disconnect()
    client.loop_stop()
    return dt


def bridged(broker: Broker, poses: list[dict[str, object]], qos: QoS) -> tuple[float, int]:
    runtime = RecordRuntime()
    settings = MqttSettings(
        enabled=True,
        port=broker.port,
        topic_prefix="bench",
        qos=qos,
        queue_size=len(poses) + 10,
        state_interval_s=3600,
    )
    with BridgeThread(settings, runtime, max_inflight=INFLIGHT) as bridge:

        def idle() -> bool:
            st = bridge.stats()
            return bool(st["connected"]) and st["queued"] == 0 and st["inflight"] == 0

        wait_until(idle, "the bridge connected and idle")
        p0 = bridge.stats()["published"]
        t0 = time.perf_counter()
        for i in range(0, len(poses), BURST):

            def publish_burst(start: int = i) -> None:
                for p in poses[start : start + BURST]:
                    runtime.publish(p)

            bridge.call(publish_burst)
        wait_until(lambda: bridge.stats()["published"] - p0 >= len(poses), "all", timeout=120)
        dt = time.perf_counter() - t0
        return dt, int(bridge.stats()["dropped_oldest"])


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20_000
    broker = Broker(Path(tempfile.mkdtemp(prefix="wmsn-bench-mqtt-")))
    broker.start()
    try:
        poses = [pose_record(1, k) for k in range(n)]
        payloads = [encode_event(p) for p in poses]
        print(f"{n} poses of {len(payloads[0])} bytes to mosquitto on 127.0.0.1:{broker.port}")
        for qos in QOS_MEASURED:
            t_direct = direct(broker, payloads, qos)
            t_bridge, dropped = bridged(broker, poses, qos)
            print(
                f"qos {qos}: paho direct {n / t_direct:,.0f}/s, bridge {n / t_bridge:,.0f}/s, "
                f"ratio bridge/direct {t_direct / t_bridge:.2f}; dropped {dropped}"
            )
    finally:
        broker.stop()


if __name__ == "__main__":
    main()
