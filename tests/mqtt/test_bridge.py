"""The MQTT bridge against a real Mosquitto: topics, payloads, retained state, the last will,
broker restarts, a frozen broker, a missing broker and bad events.

Payload bytes are compared with the WebSocket's encoding (Starlette's send_json is
json.dumps with separators=(",", ":") and ensure_ascii=False, which gateway.io.json_records.encode_event
reproduces; test_payloads_are_the_websocket_encoding checks that claim on a real WebSocket).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from bridge_runtime import BridgeThread, RecordRuntime, node_record, pose_record
from mqtt_broker import MOSQUITTO, Broker, Subscriber, free_port, wait_until

from gateway.config import MqttSettings
from gateway.io.json_records import encode_event

HERE = Path(__file__).resolve().parent
pytestmark = pytest.mark.skipif(
    MOSQUITTO is None, reason="mosquitto is not installed (Debian package `mosquitto`)"
)


def settings(broker: Broker, prefix: str, **kw: Any) -> MqttSettings:
    base: dict[str, Any] = {
        "enabled": True,
        "host": broker.host,
        "port": broker.port,
        "topic_prefix": prefix,
        "reconnect_min_s": 0.1,
        "reconnect_max_s": 0.4,
        "keepalive_s": 10,
    }
    base.update(kw)
    return MqttSettings(**base)


def runtime_with_nodes() -> RecordRuntime:
    rt = RecordRuntime()
    rt.node_records = {1: node_record(1, 3), 2: node_record(2, 7)}
    rt.nodemap_record = {"method": "ours", "nodes": [{"id": 1, "position": [0.0, 0.0, 2.5]}]}
    return rt


def connected(b: BridgeThread, connects: int = 1) -> Callable[[], bool]:
    return lambda: (s := b.stats())["connected"] and s["connects"] >= connects


def drained(b: BridgeThread) -> Callable[[], bool]:
    def done() -> bool:
        s = b.stats()
        ok: bool = s["connected"] and s["queued"] == s["state_pending"] == s["inflight"] == 0
        return ok

    return done


def test_events_reach_their_topics_with_the_websocket_payloads(
    broker: Broker, subscribe: Callable[..., Subscriber]
) -> None:
    rt = runtime_with_nodes()
    live = subscribe("gw1/#")
    with BridgeThread(settings(broker, "gw1"), rt) as b:
        assert live.next("gw1/status").payload == b"online"
        wait_until(drained(b), "the first snapshot to be sent")
        poses = [pose_record(1, k) for k in range(5)] + [pose_record(2, k) for k in range(2)]
        for p in poses:
            b.call(rt.publish, p)
        rt.node_records[1] = node_record(1, 9)
        b.call(rt.publish, {"type": "node", "node": 1, "t": 4.5})
        b.call(rt.publish, {"type": "group", "robot": 1, "index": 3, "t": 1.5, "views": []})

        got = [live.next("gw1/robots/1/pose").payload for _ in range(5)]
        assert got == [encode_event(p) for p in poses[:5]]
        got = [live.next("gw1/robots/2/pose").payload for _ in range(2)]
        assert got == [encode_event(p) for p in poses[5:]]
        node1 = live.next("gw1/nodes/1")
        while json.loads(node1.payload)["reports"] != 9:
            node1 = live.next("gw1/nodes/1")
        assert node1.payload == encode_event(node_record(1, 9))
        wait_until(drained(b), "everything to be sent")

        # A client that arrives later gets the retained records, and no pose.
        late = subscribe("gw1/#")
        retained: dict[str, bytes | bytearray] = {}
        while len(retained) < 5:
            m = late.next()
            assert m.retain, f"{m.topic} came to a late subscriber without the retain flag"
            retained[m.topic] = m.payload
        assert retained == {
            "gw1/status": b"online",
            "gw1/health": encode_event(rt.health()),
            "gw1/nodes/1": encode_event(node_record(1, 9)),
            "gw1/nodes/2": encode_event(node_record(2, 7)),
            "gw1/nodemap": encode_event(rt.nodemap_record),
        }
        stats = b.stats()
    # Groups are off by default: nothing was sent for the group event.
    assert not [m for m in live.received() if "/group" in m.topic]
    assert stats["published"] >= 13 and stats["dropped_oldest"] == 0
    assert stats["bad_events"] == 0 and stats["publish_errors"] == 0


def test_groups_are_published_when_asked(
    broker: Broker, subscribe: Callable[..., Subscriber]
) -> None:
    rt = RecordRuntime()
    live = subscribe("gw2/robots/#")
    group = {"type": "group", "robot": 3, "index": 8, "t": 4.0, "t_u_ms": 9.5, "views": []}
    with BridgeThread(settings(broker, "gw2", groups=True, qos=0), rt) as b:
        wait_until(drained(b), "the first snapshot to be sent")
        b.call(rt.publish, group)
        assert live.next("gw2/robots/3/group").payload == encode_event(group)


def test_provisional_poses_are_published_unless_turned_off(
    broker: Broker, subscribe: Callable[..., Subscriber]
) -> None:
    pose = {"type": "pose", "robot": 2, "index": 8, "t": 4.0, "views": [1, 2]}
    provisional = {**pose, "provisional": True}
    final = {**pose, "views": [1, 2, 3], "provisional": False}
    for prefix, on in (("gw8", True), ("gw9", False)):
        rt = RecordRuntime()
        live = subscribe(f"{prefix}/robots/#")
        with BridgeThread(settings(broker, prefix, qos=1, provisional=on), rt) as b:
            wait_until(drained(b), "the first snapshot to be sent")
            b.call(rt.publish, provisional)
            b.call(rt.publish, final)
            first = live.next(f"{prefix}/robots/2/pose").payload
            assert first == encode_event(provisional if on else final)
            if on:
                assert live.next(f"{prefix}/robots/2/pose").payload == encode_event(final)


def test_a_clean_stop_says_offline(broker: Broker, subscribe: Callable[..., Subscriber]) -> None:
    status = subscribe("gw3/status")
    b = BridgeThread(settings(broker, "gw3"), RecordRuntime())
    with b:
        assert status.next().payload == b"online"
    assert status.next().payload == b"offline"
    late = subscribe("gw3/status")
    msg = late.next()
    assert (msg.payload, msg.retain) == (b"offline", True)


def test_a_killed_bridge_leaves_its_last_will(
    broker: Broker, subscribe: Callable[..., Subscriber]
) -> None:
    status = subscribe("gw4/status")
    proc = subprocess.Popen(
        [sys.executable, str(HERE / "bridge_process.py"), str(broker.port), "gw4"],
        cwd=HERE.parents[1],
        env={**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE.parents[1]), str(HERE)])},
    )
    try:
        assert status.next(timeout=20).payload == b"online"
        proc.send_signal(signal.SIGKILL)  # no DISCONNECT: the broker sends the will
        proc.wait(timeout=10)
        msg = status.next()
        assert msg.payload == b"offline"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    late = subscribe("gw4/status")
    msg = late.next()
    assert (msg.payload, msg.retain) == (b"offline", True)


def test_events_waiting_while_the_broker_restarts_are_delivered_after(
    tmp_path: Path, subscribe: Callable[..., Subscriber]
) -> None:
    # A persistent broker keeps the subscriber's session (clean_session=False) over the
    # restart, so what the bridge sends just after reconnecting waits there for it.
    broker = Broker(tmp_path / "persistent", persistence=True)
    broker.workdir.mkdir()
    broker.start()
    try:
        sub = Subscriber(broker, "gw5/robots/#", client_id="gw5-sub", clean=False)
        rt = RecordRuntime()
        try:
            with BridgeThread(settings(broker, "gw5"), rt) as b:
                wait_until(drained(b), "the first snapshot to be sent")
                for k in range(3):
                    b.call(rt.publish, pose_record(1, k))
                assert [json.loads(sub.next().payload)["index"] for _ in range(3)] == [0, 1, 2]
                wait_until(drained(b), "the first poses to be acknowledged")

                broker.stop()
                wait_until(lambda: not b.stats()["connected"], "the bridge to see the broker go")
                for k in range(3, 8):
                    b.call(rt.publish, pose_record(1, k))
                assert b.stats()["queued"] == 5
                broker.start()
                wait_until(connected(b, 2), "the bridge to reconnect")
                got: list[int] = []
                while not got or got[-1] != 7:
                    msg = sub.next(timeout=20)
                    index = json.loads(msg.payload)["index"]
                    # QoS 1 is at least once: the broker may hand the subscriber again, marked
                    # as a duplicate, a pose whose acknowledgement it had not saved.
                    if not (msg.dup and index < 3):
                        got.append(index)
                assert got == [3, 4, 5, 6, 7]
                wait_until(drained(b), "the waiting poses to be acknowledged")
                stats = b.stats()
        finally:
            sub.close()
    finally:
        broker.stop()
    assert stats["disconnects"] == 1 and stats["dropped_oldest"] == 0


def test_retained_state_is_sent_again_to_a_broker_that_forgot_it(
    broker: Broker, subscribe: Callable[..., Subscriber]
) -> None:
    rt = runtime_with_nodes()
    # No periodic refresh in this test: only the snapshot taken on reconnecting can do it.
    with BridgeThread(settings(broker, "gw6", state_interval_s=3600.0), rt) as b:
        wait_until(drained(b), "the first snapshot to be sent")
        broker.restart()  # no persistence: every retained record is gone
        wait_until(connected(b, 2), "the bridge to reconnect")
        wait_until(drained(b), "the snapshot after reconnecting")
        late = subscribe("gw6/#")
        topics = {late.next().topic for _ in range(5)}
    assert topics == {"gw6/status", "gw6/health", "gw6/nodes/1", "gw6/nodes/2", "gw6/nodemap"}


def test_a_frozen_broker_makes_the_bridge_drop_the_oldest_and_count_them(
    broker: Broker, subscribe: Callable[..., Subscriber]
) -> None:
    # QoS 1: a publication is in flight until the broker's PUBACK. With the broker frozen
    # (SIGSTOP), 5 fly, 10 wait, and of 40 poses the oldest waiting ones are dropped.
    rt = RecordRuntime()
    sub = subscribe("gw7/robots/#")
    s = settings(broker, "gw7", qos=1, queue_size=10, state_interval_s=3600.0)
    with BridgeThread(s, rt, max_inflight=5) as b:
        wait_until(drained(b), "the first snapshot to be sent")
        broker.pause()
        try:
            for k in range(5):  # one by one, each in flight before the next comes
                b.call(rt.publish, pose_record(1, k))

                def in_flight(n: int = k + 1) -> bool:
                    return bool(b.stats()["inflight"] == n)

                wait_until(in_flight, f"pose {k} in flight")
            for k in range(5, 40):
                b.call(rt.publish, pose_record(1, k))
            wait_until(lambda: b.stats()["dropped_oldest"] == 25, "25 dropped")
            stats = b.stats()
            assert (stats["inflight"], stats["queued"], stats["dropped_oldest"]) == (5, 10, 25)
            assert b.call(lambda: "the loop answers") == "the loop answers"
        finally:
            broker.resume()
        got = [json.loads(sub.next().payload)["index"] for _ in range(15)]
        wait_until(drained(b), "the waiting poses to be sent")
        stats = b.stats()
    assert got == [0, 1, 2, 3, 4, *range(30, 40)]
    assert stats["dropped_oldest"] == 25


def test_starts_without_a_broker_and_connects_when_one_appears(tmp_path: Path) -> None:
    # The subscriber's session is made first and kept by a persistent broker, so the pose
    # that waited in the bridge waits for the subscriber there, whoever connects first.
    broker = Broker(tmp_path / "late", persistence=True)
    broker.workdir.mkdir()
    broker.start()
    Subscriber(broker, "gw8/robots/#", client_id="gw8-sub", clean=False).close()
    broker.stop()
    rt = RecordRuntime()
    try:
        with BridgeThread(settings(broker, "gw8"), rt) as b:
            wait_until(lambda: b.stats()["connect_failures"] >= 2, "two failed attempts")
            b.call(rt.publish, pose_record(4, 1))
            assert b.stats()["connected"] is False
            assert (b.stats()["queued"], b.stats()["state_pending"]) == (1, 1)  # pose, health
            broker.start()
            wait_until(connected(b), "the bridge to connect to the new broker")
            wait_until(drained(b), "the waiting pose to be sent")
            assert b.stats()["published"] == 3  # online, health, the pose
        sub = Subscriber(broker, "gw8/robots/#", client_id="gw8-sub", clean=False)
        try:
            msg = sub.next()
        finally:
            sub.close()
    finally:
        broker.stop()
    assert (msg.topic, msg.payload) == ("gw8/robots/4/pose", encode_event(pose_record(4, 1)))


def test_bad_events_are_counted_and_skipped(
    broker: Broker, subscribe: Callable[..., Subscriber]
) -> None:
    rt = RecordRuntime()
    sub = subscribe("gw9/robots/#")
    with BridgeThread(settings(broker, "gw9"), rt) as b:
        wait_until(drained(b), "the first snapshot to be sent")
        b.call(rt.publish, {"type": "pose", "robot": "one"})
        b.call(rt.publish, {"no": "type"})
        b.call(rt.publish, {"type": "pose", "robot": 1, "t": {1, 2}})  # not JSON
        b.call(rt.publish, pose_record(1, 0))
        assert sub.next().payload == encode_event(pose_record(1, 0))
        assert b.stats()["bad_events"] == 3


def test_payloads_are_the_websocket_encoding(tmp_path: Path) -> None:
    """encode_event gives the very bytes the real WebSocket endpoint sends."""
    import threading

    import uvicorn
    import websockets.sync.client

    from gateway.api.app import create_app

    class Rt(RecordRuntime):
        store = None

    rt = Rt()
    app = create_app(rt)  # type: ignore[arg-type]
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    loops: list[Any] = []

    def serve() -> None:
        import asyncio

        loop = asyncio.new_event_loop()
        loops.append(loop)
        loop.run_until_complete(server.serve())

    t = threading.Thread(target=serve)
    t.start()
    try:
        wait_until(lambda: server.started, "uvicorn to start")
        event = {**pose_record(2, 7), "note": "é ü"}
        with websockets.sync.client.connect(f"ws://127.0.0.1:{port}/api/v1/ws") as ws:
            wait_until(lambda: len(rt.queues) == 1, "the WebSocket to subscribe")
            loops[0].call_soon_threadsafe(rt.publish, event)
            text = ws.recv(timeout=10)
        assert isinstance(text, str)
        assert text.encode("utf-8") == encode_event(event)
    finally:
        server.should_exit = True
        t.join(timeout=10)


def test_stops_cleanly_while_the_broker_is_away(tmp_path: Path) -> None:
    nowhere = Broker(tmp_path / "never-started")
    rt = RecordRuntime()
    b = BridgeThread(settings(nowhere, "gw10"), rt)
    with b:
        wait_until(lambda: b.stats()["connect_failures"] >= 1, "a failed attempt")
        b.call(rt.publish, pose_record(1, 0))
    # BridgeThread.close asserted that run() returned without raising.
    assert rt.queues == set()  # it unsubscribed
    assert b.bridge.stats()["connected"] is False


def test_credentials_from_the_environment_and_a_refusal_that_is_retried(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from gateway.config import load_settings

    broker = Broker(tmp_path / "auth", users={"gateway": "right-pw"})
    broker.workdir.mkdir()
    broker.start()
    try:
        monkeypatch.setenv("WMSN_MQTT__USERNAME", "gateway")
        monkeypatch.setenv("WMSN_MQTT__PASSWORD", "wrong-pw")
        base = settings(broker, "gw11").model_dump()
        options = {f"mqtt.{k}": v for k, v in base.items() if k not in ("username", "password")}
        refused = load_settings(None, **options).mqtt
        assert refused.username == "gateway"
        with BridgeThread(refused, RecordRuntime()) as b:
            wait_until(lambda: b.stats()["connect_failures"] >= 2, "two refused attempts")
            stats = b.stats()
        assert stats["connected"] is False and stats["connects"] == 0
        assert "refused" in stats["last_error"] and "authori" in stats["last_error"].lower()

        monkeypatch.setenv("WMSN_MQTT__PASSWORD", "right-pw")
        accepted = load_settings(None, **options).mqtt
        with BridgeThread(accepted, RecordRuntime()) as b:
            wait_until(connected(b), "the bridge to connect with the right password")
    finally:
        broker.stop()


def _strict_json(payload: bytes | bytearray) -> Any:
    """json.loads that refuses NaN, Infinity and -Infinity, as JavaScript's JSON.parse does."""

    def refuse(token: str) -> Any:
        raise ValueError(f"{token} is not JSON")

    return json.loads(payload, parse_constant=refuse)


def test_non_finite_numbers_reach_the_broker_as_null_like_rest(
    broker: Broker, subscribe: Callable[..., Subscriber]
) -> None:
    from gateway.api.models import Node

    rt = RecordRuntime()
    node = {**node_record(1, 3), "offset_ms": float("nan"), "rate_ppm": float("-inf")}
    rt.node_records = {1: node}
    rt.health_record = {**rt.health_record, "uptime_s": float("nan")}
    pose = {
        **pose_record(4, 1),
        "reproj_rms_px": float("inf"),
        "position": [1.0, float("nan"), 0.3],
    }
    live = subscribe("gw9/#")
    with BridgeThread(settings(broker, "gw9"), rt) as b:
        wait_until(drained(b), "the first snapshot to be sent")
        b.call(rt.publish, pose)
        got_pose = _strict_json(live.next("gw9/robots/4/pose").payload)
        got_node = _strict_json(live.next("gw9/nodes/1").payload)
        got_health = _strict_json(live.next("gw9/health").payload)
        stats = b.stats()
    assert got_pose["reproj_rms_px"] is None and got_pose["position"] == [1.0, None, 0.3]
    assert got_node == json.loads(Node.model_validate(node).model_dump_json())  # what REST sends
    assert got_node["offset_ms"] is None and got_node["rate_ppm"] is None
    assert got_health["uptime_s"] is None
    assert stats["bad_events"] == 0
