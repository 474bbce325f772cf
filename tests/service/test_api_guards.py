"""The allow-list of gateway/api/guards.py and the /metrics text of gateway/api/metrics.py, in
process (the checks against the real gateway are tests/faults/test_api_limits.py)."""

from __future__ import annotations

import socket
from pathlib import Path

from prometheus_client.parser import text_string_to_metric_families

from gateway.api.guards import allowed_host_names
from gateway.api.metrics import GAUGE_INTS, exposition
from gateway.config import load_settings
from gateway.service import GatewayService


def test_the_default_allow_list_names_this_machine_only_beyond_loopback() -> None:
    name = socket.gethostname().lower()
    local = allowed_host_names("127.0.0.1")
    assert local == ["127.0.0.1", "localhost", "::1"]
    wide = allowed_host_names("0.0.0.0")
    assert {"0.0.0.0", "localhost", "127.0.0.1", "::1", name, f"{name}.local"} == set(wide)
    assert allowed_host_names("0.0.0.0", ["Gateway.Example.", "*"]) == ["gateway.example", "*"]


def test_allowed_hosts_is_a_setting() -> None:
    s = load_settings(None, **{"http.allowed_hosts": ["a.example"]})
    assert s.http.allowed_hosts == ["a.example"] and s.http.max_body_bytes == 64 * 1024


def test_every_gauge_named_is_a_health_number_and_every_number_is_exported(
    tmp_path: Path,
) -> None:
    settings = load_settings(None, **{"database": tmp_path / "gw.sqlite3"})
    service = GatewayService(settings, port="loop://")
    try:
        text = exposition(service.health())
    finally:
        service.store.close()
    families = {f.name: f for f in text_string_to_metric_families(text)}
    gauges = {n for n, f in families.items() if f.type == "gauge"}
    optional = ("mqtt.", "coordinator.")  # null: the bridge is off, no coordinator answered
    for path in GAUGE_INTS:
        if not any(path.startswith(p) for p in optional):
            assert "wmsn_" + path.replace(".", "_") in gauges, path
    health = service.health().model_dump()
    assert families["wmsn_store_queue_max"].samples[0].value == health["store"]["queue_max"]
    assert families["wmsn_pipeline_reports"].type == "counter"
    assert families["wmsn_process_cpu_s"].type == "counter"
