"""The HTTP edge against the real gateway process (gateway/api/guards.py, gateway/api/metrics.py).

Bodies are sent over a raw socket from a generator, so the test sees how much the server
took before it answered: a 1 GB upload without the token is answered 401, and one over
http.max_body_bytes 413, after a few MB at most (what the kernel's socket buffers hold),
never read. A Host naming another host is a 400, a WebSocket from a foreign Origin is refused
before it is accepted, error answers are the models the OpenAPI schema declares, /metrics is
Prometheus text (parsed by prometheus_client, the format's reference implementation).

The last test is the API load of "16 large pages and a 1 GB POST": RSS growth of the gateway
process (its /proc/PID/status) and the gaps between its systemd WATCHDOG=1 pings (a notify
socket the test plays systemd on) while it serves them.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import select
import signal
import socket
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets.sync.client
from gateway_process import Coordinator, Gateway
from live_gateway import WAIT_S, wait_for
from websockets.exceptions import InvalidStatus
from websockets.typing import Origin

from gateway.api.models import Pose

TOKEN = "s3cret-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GIGABYTE = 2**30
CHUNK = 64 * 1024
# More than a refused request may have been sent before the answer: the kernel's socket
# buffers on loopback hold a few MB; a server that reads the body takes all of it.
UNREAD_BOUND = 64 * 2**20


class TokenGateway(Gateway):
    """The gateway with http.token set; `get` sends it."""

    def __init__(self, coordinator: Coordinator, tmp_path: Path, **env: str) -> None:
        super().__init__(coordinator, tmp_path, WMSN_HTTP__TOKEN=TOKEN, **env)

    def get(self, path: str, timeout: float = 5.0) -> Any:
        try:
            r = httpx.get(self.base + path, timeout=timeout, headers=AUTH)
        except httpx.TransportError:
            return None
        return r.json() if r.status_code == 200 else None


@pytest.fixture(scope="module")
def gateway(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Gateway]:
    coordinator = Coordinator()
    gw = TokenGateway(coordinator, tmp_path_factory.mktemp("api_limits")).start()
    yield gw
    gw.stop()
    coordinator.close()


def gigabyte() -> Iterator[bytes]:
    """1 GB of body, 64 KiB at a time, never held at once."""
    block = b"7" * CHUNK
    for _ in range(GIGABYTE // CHUNK):
        yield block


class Answer:
    def __init__(self, status: int | None, headers: dict[str, str], body: bytes, sent: int):
        self.status, self.headers, self.body, self.sent = status, headers, body, sent

    def json(self) -> Any:
        return json.loads(self.body)


def stream_post(
    port: int, path: str, headers: dict[str, str], chunks: Iterator[bytes], *, chunked: bool
) -> Answer:
    """POST `chunks` until the server answers (or closes); stops sending once more than
    UNREAD_BOUND went out with no answer. `sent`: body bytes the socket accepted."""
    head = [f"POST {path} HTTP/1.1", f"Host: 127.0.0.1:{port}", "Content-Type: application/json"]
    head += [f"{k}: {v}" for k, v in headers.items()]
    if chunked:
        head.append("Transfer-Encoding: chunked")
    else:
        head.append(f"Content-Length: {GIGABYTE}")
    sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
    sent = 0
    try:
        sock.sendall(("\r\n".join(head) + "\r\n\r\n").encode())
        sock.setblocking(False)
        pending, ended = b"", False
        while sent <= UNREAD_BOUND:
            readable, writable, _ = select.select([sock], [sock], [], WAIT_S)
            if readable or not writable:
                break
            if not pending:
                block = next(chunks, None)
                if block is None and (ended or not chunked):
                    break
                if block is None:
                    pending, ended = b"0\r\n\r\n", True  # the last chunk
                elif chunked:
                    pending = f"{len(block):x}\r\n".encode() + block + b"\r\n"
                else:
                    pending = block
            try:
                n = sock.send(pending)
            except (BrokenPipeError, ConnectionResetError):
                break  # closed by the server: its answer is read below
            sent += n
            pending = pending[n:]
        sock.setblocking(True)
        sock.settimeout(WAIT_S)
        raw = b""
        with contextlib.suppress(ConnectionResetError, TimeoutError):
            while b"\r\n\r\n" not in raw or len(raw) < _expected_length(raw):
                data = sock.recv(65536)
                if not data:
                    break
                raw += data
    finally:
        sock.close()
    if not raw:
        return Answer(None, {}, b"", sent)
    head_text, _, body = raw.partition(b"\r\n\r\n")
    status_line, *header_lines = head_text.decode().split("\r\n")
    got = {k.strip().lower(): v.strip() for k, _, v in (h.partition(":") for h in header_lines)}
    return Answer(int(status_line.split()[1]), got, body, sent)


def _expected_length(raw: bytes) -> int:
    head, sep, _ = raw.partition(b"\r\n\r\n")
    if not sep:
        return len(raw) + 1
    for line in head.split(b"\r\n"):
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return len(head) + 4 + int(value)
    return len(raw)


# --- body size and the token before the body ----------------------------------------------
@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_an_unauthenticated_gigabyte_post_is_401_before_it_is_read(
    gateway: Gateway, chunked: bool
) -> None:
    answer = stream_post(gateway.port, "/api/v1/nodemap", {}, gigabyte(), chunked=chunked)
    assert answer.status == 401, f"no 401 after {answer.sent / 2**20:.0f} MB of the body"
    assert answer.sent < UNREAD_BOUND
    assert answer.json() == {"detail": "missing or wrong bearer token"}
    assert answer.headers["www-authenticate"] == "Bearer"


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_a_body_over_the_limit_is_413_before_it_is_read(gateway: Gateway, chunked: bool) -> None:
    answer = stream_post(gateway.port, "/api/v1/nodemap", AUTH, gigabyte(), chunked=chunked)
    assert answer.status == 413, f"no 413 after {answer.sent / 2**20:.0f} MB of the body"
    assert answer.sent < UNREAD_BOUND
    detail = answer.json()["detail"]
    assert isinstance(detail, str) and "65536 bytes" in detail and "http.max_body_bytes" in detail
    # the server is not harmed: the next request is answered
    assert gateway.get("/health") is not None


def test_a_body_within_the_limit_still_reaches_the_route(gateway: Gateway) -> None:
    # chunked and small: read, handed to the route, which answers (409: no measurements yet)
    body = iter([b'{"method": ', b'"thesis"}'])
    answer = stream_post(gateway.port, "/api/v1/nodemap", AUTH, body, chunked=True)
    assert answer.status == 409, answer.body


# --- Host and Origin ------------------------------------------------------------------------
def test_a_foreign_host_is_400_and_the_allowed_ones_answer(gateway: Gateway) -> None:
    url = gateway.base + "/health"
    r = httpx.get(url, headers={**AUTH, "Host": "evil.example"}, timeout=5)
    assert r.status_code == 400
    assert r.json() == {
        "detail": "the Host header 'evil.example' names a host not in http.allowed_hosts"
    }
    for host in ("localhost", f"localhost:{gateway.port}", "127.0.0.1", "[::1]:80", "10.1.2.3"):
        assert httpx.get(url, headers={**AUTH, "Host": host}, timeout=5).status_code == 200, host
    # the dashboard and the docs are checked too
    assert httpx.get(gateway.base[: -len("/api/v1")] + "/", headers={"Host": "evil.example"},
                     timeout=5).status_code == 400  # fmt: skip


def test_a_websocket_from_a_foreign_origin_is_refused_before_accept(gateway: Gateway) -> None:
    uri = f"ws://127.0.0.1:{gateway.port}/api/v1/ws?token={TOKEN}"
    for foreign in ("http://evil.example", f"http://evil.example:{gateway.port}", "null"):
        with pytest.raises(InvalidStatus) as refused:
            websockets.sync.client.connect(uri, origin=Origin(foreign), open_timeout=10)
        assert refused.value.response.status_code == 403, foreign
    # this gateway's own pages, and clients that send no Origin, are let in
    allowed = (f"http://127.0.0.1:{gateway.port}", "http://localhost:3000", None)
    for origin in allowed:
        with websockets.sync.client.connect(
            uri, origin=Origin(origin) if origin else None, open_timeout=10
        ) as ws:
            ws.ping().wait(10)


def test_a_foreign_origin_on_http_is_403(gateway: Gateway) -> None:
    r = httpx.get(
        gateway.base + "/health", headers={**AUTH, "Origin": "http://evil.example"}, timeout=5
    )
    assert r.status_code == 403 and "http://evil.example" in r.json()["detail"]


# --- error answers in the schema ------------------------------------------------------------
def _resolve(schema: dict[str, Any], root: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        schema = root["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]
    return schema


def _check(value: Any, schema: dict[str, Any], root: dict[str, Any], where: str) -> None:
    """`value` is what `schema` declares: an object with exactly its keys, typed."""
    schema = _resolve(schema, root)
    if "anyOf" in schema:
        errors = []
        for branch in schema["anyOf"]:
            try:
                return _check(value, branch, root, where)
            except AssertionError as exc:
                errors.append(str(exc))
        raise AssertionError(f"{where}: no branch matches: {errors}")
    kind = schema.get("type")
    if kind == "object":
        assert isinstance(value, dict) and set(value) == set(schema["properties"]), (where, value)
        for key, item in value.items():
            _check(item, schema["properties"][key], root, f"{where}.{key}")
    elif kind == "array":
        assert isinstance(value, list), (where, value)
        for i, item in enumerate(value):
            _check(item, schema["items"], root, f"{where}[{i}]")
    else:
        types: dict[str, type | tuple[type, ...]] = {
            "string": str,
            "integer": int,
            "number": (int, float),
            "boolean": bool,
        }
        assert kind in types and isinstance(value, types[kind]), (where, kind, value)


@pytest.mark.parametrize(
    ("method", "path", "template", "status", "headers"),
    [
        ("get", "/robots/5", "/api/v1/robots/{robot}", 404, AUTH),
        ("get", "/nodes/9", "/api/v1/nodes/{node}", 404, AUTH),
        ("get", "/nodemap", "/api/v1/nodemap", 404, AUTH),
        ("post", "/nodemap", "/api/v1/nodemap", 409, AUTH),
        ("get", "/robots/0", "/api/v1/robots/{robot}", 422, AUTH),
        ("get", "/robots/1/poses?since=nan", "/api/v1/robots/{robot}/poses", 422, AUTH),
        ("get", "/robots/1/poses?since=2&until=1", "/api/v1/robots/{robot}/poses", 422, AUTH),
        ("get", "/groups?limit=0", "/api/v1/groups", 422, AUTH),
        ("post", "/nodemap", "/api/v1/nodemap", 413, AUTH),
        ("get", "/health", "/api/v1/health", 401, {}),
        ("get", "/robots", "/api/v1/robots", 400, {**AUTH, "Host": "evil.example"}),
    ],
)
def test_every_error_answer_is_declared_in_the_schema(
    gateway: Gateway,
    method: str,
    path: str,
    template: str,
    status: int,
    headers: dict[str, str],
) -> None:
    spec = httpx.get(gateway.base[: -len("/api/v1")] + "/openapi.json", timeout=5).json()
    body = b"{" + b" " * 70_000 + b"}" if status == 413 else b"{}" if method == "post" else None
    if body is not None:
        headers = {**headers, "Content-Type": "application/json"}
    r = httpx.request(method, gateway.base + path, headers=headers, content=body, timeout=5)
    assert r.status_code == status, r.text
    declared = spec["paths"][template][method]["responses"]
    assert str(status) in declared, f"{method} {template}: {status} not declared"
    schema = declared[str(status)]["content"]["application/json"]["schema"]
    _check(r.json(), schema, spec, f"{status} {method} {path}")


def test_the_schema_declares_the_bearer_scheme(gateway: Gateway) -> None:
    spec = httpx.get(gateway.base[: -len("/api/v1")] + "/openapi.json", timeout=5).json()
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    for path, operations in spec["paths"].items():
        for method, op in operations.items():
            assert op.get("security") == [{"HTTPBearer": []}], f"{method} {path}"


# --- /metrics -------------------------------------------------------------------------------
def test_metrics_are_prometheus_text_behind_the_token(gateway: Gateway) -> None:
    from prometheus_client.parser import text_string_to_metric_families

    url = gateway.base[: -len("/api/v1")] + "/metrics"
    assert httpx.get(url, timeout=5).status_code == 401
    before = gateway.get("/health")
    r = httpx.get(url, headers=AUTH, timeout=5)
    health = gateway.get("/health")
    assert r.status_code == 200 and before is not None and health is not None
    assert r.headers["content-type"] == "text/plain; version=0.0.4; charset=utf-8"
    families = {f.name: f for f in text_string_to_metric_families(r.text)}

    def sample(name: str) -> float:
        (s,) = families[name].samples
        return float(s.value)

    kinds = {
        "wmsn_decoder_frames": "counter",
        "wmsn_pipeline_reports": "counter",
        "wmsn_pipeline_payload_errors": "counter",
        "wmsn_service_events_dropped_slow_clients": "counter",
        "wmsn_store_write_failures": "counter",
        "wmsn_store_queued": "gauge",
        "wmsn_service_websocket_clients": "gauge",
        "wmsn_process_rss_mb": "gauge",
        "wmsn_uptime_s": "gauge",
        "wmsn_serial_connected": "gauge",
        "wmsn_degraded": "gauge",
    }
    for name, kind in kinds.items():
        assert families[name].type == kind, name
    assert sample("wmsn_serial_connected") == 1.0
    if before["status"] == health["status"]:  # not changing while scraped
        assert sample("wmsn_degraded") == float(health["status"] == "degraded")
    assert before["decoder"]["frames"] <= sample("wmsn_decoder_frames")
    assert sample("wmsn_decoder_frames") <= health["decoder"]["frames"]
    assert before["uptime_s"] <= sample("wmsn_uptime_s")
    assert sample("wmsn_uptime_s") <= health["uptime_s"]
    assert sample("wmsn_store_queue_max") == health["store"]["queue_max"]
    (info,) = families["wmsn_info"].samples
    assert info.labels == {"version": health["version"]}


# --- Must hold: 16 large pages and a 1 GB POST, memory and the watchdog -----------------------
RSS_GROWTH_MAX_MB = 200.0
WATCHDOG_GAP_MAX_S = 5.0
ROBOT = 7  # the history's robot (the coordinator's live one is 1)


def _rss_mb(pid: int, field: str = "VmRSS") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024  # kB
    raise AssertionError(f"no {field} in /proc/{pid}/status")


def _largest_page() -> int:
    """The `limit` maximum the poses route declares (the app's own OpenAPI schema)."""
    import tempfile

    from gateway.api.app import create_app
    from gateway.config import load_settings
    from gateway.service import GatewayService

    with tempfile.TemporaryDirectory() as tmp:
        settings = load_settings(None, **{"database": Path(tmp) / "gw.sqlite3"})
        service = GatewayService(settings, port="loop://")
        spec = create_app(service).openapi()
        service.store.close()
    params = spec["paths"]["/api/v1/robots/{robot}/poses"]["get"]["parameters"]
    (limit,) = [p for p in params if p["name"] == "limit"]
    return int(limit["schema"]["maximum"])


def _write_history(db: Path, run: int, count: int) -> None:
    """`count` poses of ROBOT in `run` of the store, written by this process (as a second
    process writing the file would): 2 per second of gateway time, each a valid Pose."""
    rows = []
    for i in range(count):
        t = i * 0.5
        pose = Pose(robot=ROBOT, t=t, index=i, position=[1.0 + i % 7 * 0.1, 2.0, 0.3],
                    views=[1, 2, 3], method="robust", reproj_rms_px=0.8,
                    tracked=[1.0, 2.0, 0.3], velocity=[0.1, 0.0, 0.0], accepted=True,
                    latency_s=2.3, revision=0,
                    covariance=[[4e-6, 1e-7, 0.0], [1e-7, 5e-6, 2e-7], [0.0, 2e-7, 9e-6]],
                    run=run, t_wall=1.7e9 + t).model_dump(mode="json")  # fmt: skip
        rows.append((run, ROBOT, t, pose["t_wall"], json.dumps(pose, sort_keys=True)))
    with contextlib.closing(sqlite3.connect(db, timeout=30)) as conn:
        conn.executemany(
            "INSERT INTO poses (run, robot, t, t_wall, body) VALUES (?, ?, ?, ?, ?)", rows
        )
        conn.commit()


@pytest.mark.slow  # the real gateway serving 16 of the largest pages and a 1 GB upload
def test_sixteen_largest_pages_and_a_gigabyte_post_keep_memory_and_the_watchdog(
    tmp_path: Path, coordinator: Coordinator
) -> None:
    largest = _largest_page()
    notify = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(notify))
    sock.settimeout(0.2)
    pings: list[float] = []
    done = threading.Event()

    def listen() -> None:  # plays systemd: the time of every WATCHDOG=1
        while not done.is_set():
            with contextlib.suppress(TimeoutError):
                if sock.recv(256) == b"WATCHDOG=1":
                    pings.append(time.monotonic())

    fed: list[int] = []

    def feed() -> None:  # the network keeps reporting, so the pipeline has work throughout
        with contextlib.suppress(OSError, AssertionError):  # the gateway was stopped
            coordinator.send_reports(0)  # makes the nodes known: the gateway beacons them
            t_ms = coordinator.gateway_ms()
            while not done.wait(0.5):
                coordinator.send_reports(t_ms)
                fed.append(t_ms)
                t_ms += 500

    gw = TokenGateway(coordinator, tmp_path, NOTIFY_SOCKET=str(notify)).start()
    threads = [threading.Thread(target=listen), threading.Thread(target=feed)]
    for th in threads:
        th.start()
    assert gw.proc is not None
    pid = gw.proc.pid
    try:
        health = gw.get("/health")
        assert health is not None
        _write_history(gw.db, health["store"]["run"], largest)
        page = f"{gw.base}/robots/{ROBOT}/poses?limit={largest}"
        first = httpx.get(f"{gw.base}/robots/{ROBOT}/poses?limit=10", headers=AUTH, timeout=120)
        assert first.status_code == 200 and len(first.json()) == 10  # the history is served
        wait_for(lambda: len(pings) >= 3 and fed, "reports fed and three watchdog pings")

        baseline = _rss_mb(pid)
        peak = [baseline]
        sampling = threading.Event()

        def sample() -> None:  # and the safety valve: the process could take the machine's RAM
            while not sampling.wait(0.05):
                with contextlib.suppress(OSError, AssertionError):
                    peak[0] = max(peak[0], _rss_mb(pid))
                if peak[0] - baseline > RSS_GROWTH_MAX_MB * 2:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
                    return

        pages: list[int | str] = []

        def get_page() -> None:
            try:
                r = httpx.get(page, headers=AUTH, timeout=300)
                pages.append(len(r.json()) if r.status_code == 200 else f"{r.status_code}")
            except httpx.HTTPError as exc:
                pages.append(repr(exc))

        posts: list[Answer] = []

        def post() -> None:
            try:
                posts.append(stream_post(gw.port, "/api/v1/nodemap", {}, gigabyte(), chunked=True))
            except OSError as exc:
                posts.append(Answer(None, {"error": repr(exc)}, b"", -1))

        sampler = threading.Thread(target=sample)
        sampler.start()
        load_start = time.monotonic()
        load = [threading.Thread(target=get_page) for _ in range(16)]
        load.append(threading.Thread(target=post))
        for th in load:
            th.start()
        for th in load:
            th.join(timeout=600)
        load_end = time.monotonic()
        sampling.set()
        sampler.join()
        if gw.proc.poll() is None:
            peak[0] = max(peak[0], _rss_mb(pid, "VmHWM"))  # the kernel's own peak
            wait_for(lambda: pings and pings[-1] > load_end, "a watchdog ping after the load")
        growth = peak[0] - baseline
        window = [load_start] + [p for p in pings if load_start < p] + [load_end]
        gaps = [b - a for a, b in itertools.pairwise(window)]
        print(f"largest page {largest}; RSS {baseline:.0f} MB + {growth:.0f} MB; "
              f"watchdog longest gap {max(gaps):.2f} s; POST sent "
              f"{posts[0].sent / 2**20:.1f} MB before {posts[0].status}")  # fmt: skip
        assert gw.proc.poll() is None, f"the gateway grew past {growth:.0f} MB and was killed"
        assert growth < RSS_GROWTH_MAX_MB, f"RSS grew {growth:.0f} MB"
        assert max(gaps) < WATCHDOG_GAP_MAX_S, f"the watchdog starved for {max(gaps):.1f} s"
        assert pages == [largest] * 16, pages
        assert fed[-1] > fed[0], "the reports stopped during the load"
        (answer,) = posts
        assert answer.status == 401 and answer.sent < UNREAD_BOUND, (answer.status, answer.sent)
    finally:
        done.set()
        for th in threads:
            th.join(timeout=10)
        sock.close()
        gw.stop()
