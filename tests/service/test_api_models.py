"""Every API response declares its fields, and the live service answers exactly those.

The service runs on the emulator's pty (paper-room1, its cameras calibrated from the
emulator's boards, so there are poses), HTTP on 127.0.0.1. Each REST answer is walked
against the service's own /openapi.json: every object must list exactly the keys its schema
declares, no more and no fewer, with values of the declared types. The schema itself must
declare every object's properties (no free-form `dict` records), which is what makes /docs
document every field.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any, get_args

import httpx
import pytest
from live_gateway import WAIT_S, live_service

from gateway.commands.demo import calibrate
from gateway.config import load_settings
from gateway.core.events import Event
from gateway.core.timesync import TimeSync
from gateway.emulator.process import EmulatorProcess
from gateway.service import GatewayService
from protocol import layout as L
from protocol.messages import NodeStatus, encode
from protocol.xbee import ReceivePacket

Schema = dict[str, Any]


def _resolve(schema: Schema, root: Schema) -> Schema:
    while "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[1]
        schema = root["components"]["schemas"][name]
    return schema


def _declared_objects(schema: Schema, root: Schema, where: str, seen: set[str]) -> None:
    """Fails on any object schema reachable from `schema` that does not list its properties."""
    if "$ref" in schema:
        name = schema["$ref"]
        if name in seen:
            return
        seen.add(name)
    schema = _resolve(schema, root)
    for key in ("anyOf", "oneOf", "allOf"):
        for i, sub in enumerate(schema.get(key, [])):
            _declared_objects(sub, root, f"{where}.{key}[{i}]", seen)
    if schema.get("type") == "object":
        assert schema.get("properties"), f"{where}: an object whose fields are not declared"
        assert schema.get("additionalProperties") in (None, False), f"{where}: free-form"
        for name, sub in schema["properties"].items():
            _declared_objects(sub, root, f"{where}.{name}", seen)
    if schema.get("type") == "array":
        _declared_objects(schema.get("items", {}), root, f"{where}[]", seen)


_SCALARS = {
    "integer": (int,),
    "number": (int, float),
    "string": (str,),
    "boolean": (bool,),
    "null": (type(None),),
}


def matches_schema(value: Any, schema: Schema, root: Schema, where: str) -> None:
    """Fails unless `value` is exactly what `schema` declares (every key, no other)."""
    schema = _resolve(schema, root)
    if "anyOf" in schema:
        branches = [_resolve(s, root) for s in schema["anyOf"]]
        if value is None:
            assert any(b.get("type") == "null" for b in branches), f"{where}: null not allowed"
            return
        errors = []
        for b in branches:
            if b.get("type") == "null":
                continue
            try:
                matches_schema(value, b, root, where)
                return
            except AssertionError as exc:
                errors.append(str(exc))
        raise AssertionError(f"{where}: matches no branch: {errors}")
    kind = schema.get("type")
    if kind == "object":
        assert isinstance(value, dict), f"{where}: expected an object, got {value!r}"
        declared = set(schema["properties"])
        assert set(value) == declared, (
            f"{where}: undeclared {sorted(set(value) - declared)}, "
            f"missing {sorted(declared - set(value))}"
        )
        for key, item in value.items():
            matches_schema(item, schema["properties"][key], root, f"{where}.{key}")
    elif kind == "array":
        assert isinstance(value, list), f"{where}: expected a list, got {value!r}"
        for i, item in enumerate(value):
            matches_schema(item, schema.get("items", {}), root, f"{where}[{i}]")
    elif kind in _SCALARS:
        ok = isinstance(value, _SCALARS[kind]) and (kind == "boolean") == isinstance(value, bool)
        assert ok, f"{where}: expected {kind}, got {value!r}"
        if "enum" in schema:
            assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
        if "const" in schema:
            assert value == schema["const"], f"{where}: {value!r} is not {schema['const']!r}"
    else:
        raise AssertionError(f"{where}: schema without a type: {schema}")


def response_schema(root: Schema, path: str, method: str = "get") -> Schema:
    content = root["paths"][path][method]["responses"]["200"]["content"]
    schema: Schema = content["application/json"]["schema"]
    return schema


def test_every_response_schema_declares_its_fields(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from gateway.api.app import create_app

    settings = load_settings(None, **{"database": tmp_path / "gw.sqlite3"})
    root = TestClient(create_app(GatewayService(settings, port="loop://"))).get("/openapi.json")
    spec = root.json()
    routes = [(p, m) for p, ops in spec["paths"].items() for m in ops]
    assert len(routes) >= 9
    for path, method in routes:
        _declared_objects(response_schema(spec, path, method), spec, f"{method} {path}", set())


def test_every_event_type_of_the_core_has_a_handler(tmp_path: Path) -> None:
    settings = load_settings(None, **{"database": tmp_path / "gw.sqlite3"})
    service = GatewayService(settings, port="loop://")
    assert service.handled_event_types() == set(get_args(Event))


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Any:
    tmp = tmp_path_factory.mktemp("api_models")
    obs, cams = tmp / "OBS.json", tmp / "CAMERAS.json"
    emu = EmulatorProcess("paper-room1", 1, 2, 115200, "fine", calibration_obs=obs)
    try:
        calibrate(obs, cams)
        with live_service(emu.path, tmp, cameras=cams) as (service, base):
            yield service, base
    finally:
        emu.close()


def _get(url: str) -> Any:
    r = httpx.get(url, timeout=10)
    assert r.status_code == 200, (url, r.status_code, r.text)
    return r.json()


@pytest.mark.slow  # the emulator on a pty, its cameras calibrated
def test_the_live_services_answers_are_exactly_the_declared_fields(live: Any) -> None:
    _, base = live
    api = base + "/api/v1"
    end = time.monotonic() + WAIT_S

    # wait for what fills the optional parts: a node with a clock fit and a fused pose (a
    # node's status comes once a minute: test_a_node_status_is_declared_field_by_field)
    def full(n: dict[str, Any]) -> bool:
        return bool(n["pairs"])

    while True:
        nodes = _get(api + "/nodes")
        robots = _get(api + "/robots")
        if (robots and any(full(n) for n in nodes)) or time.monotonic() > end:
            break
        time.sleep(0.5)
    assert robots, "no pose within the wait"
    assert any(full(n) for n in nodes), nodes
    spec = _get(base + "/openapi.json")
    robot = robots[0]["robot"]
    node = next(n["node"] for n in nodes if full(n))
    answers = {
        "/api/v1/health": _get(api + "/health"),
        "/api/v1/nodes": nodes,
        "/api/v1/nodes/{node}": _get(f"{api}/nodes/{node}"),
        "/api/v1/robots": robots,
        "/api/v1/robots/{robot}": _get(f"{api}/robots/{robot}"),
        "/api/v1/robots/{robot}/poses": _get(f"{api}/robots/{robot}/poses?limit=5"),
        "/api/v1/cameras": _get(api + "/cameras"),
        "/api/v1/groups": _get(api + "/groups?limit=5"),
    }
    for path, answer in answers.items():
        matches_schema(answer, response_schema(spec, path), spec, path)
    health = answers["/api/v1/health"]
    assert health["fusion"]["poses"] >= 1 and health["method"] == "robust"
    assert len(answers["/api/v1/cameras"]["cameras"]) == 4


@pytest.mark.slow  # the emulator on a pty, its cameras calibrated
def test_reads_of_the_pipeline_state_run_on_the_services_loop(
    live: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """/nodes reads the registry and the clock models (which `clock_state` updates) on the
    loop that owns them, never on the HTTP worker thread."""
    service, base = live
    original = TimeSync.clock_state
    on_loop: list[bool] = []

    def recording(self: TimeSync, node_id: int, now_s: float) -> Any:
        try:
            on_loop.append(asyncio.get_running_loop() is service._loop)
        except RuntimeError:  # no loop in this thread: a worker thread
            on_loop.append(False)
        return original(self, node_id, now_s)

    monkeypatch.setattr(TimeSync, "clock_state", recording)
    nodes = _get(base + "/api/v1/nodes")
    assert nodes and len(on_loop) >= len(nodes)
    assert all(on_loop), on_loop


def test_a_node_status_is_declared_field_by_field(tmp_path: Path) -> None:
    """The service on a pty played by the test: a node that sent its NodeStatus."""
    from test_service_pty import NODES, start_service

    status = NodeStatus(1, 1, 0, 1, 4, 123_000, 812, L.PIXY_PIXY2, 0, 10, 2, 7, 5, 900)
    with start_service(tmp_path) as running:
        running.send(ReceivePacket(NODES[1], 0x1001, 0x01, encode(status)))
        end = time.monotonic() + WAIT_S
        while not (nodes := _get(running.base + "/api/v1/nodes")) and time.monotonic() < end:
            time.sleep(0.1)
        spec = _get(running.base + "/openapi.json")
    matches_schema(nodes, response_schema(spec, "/api/v1/nodes"), spec, "nodes")
    assert nodes[0]["status"] == {
        "firmware": "1.4",
        "uptime_ms": 123_000,
        "free_ram": 812,
        "pixy_type": L.PIXY_PIXY2,
        "tx_failures": 2,
        "pixy_errors": 5,
    }
