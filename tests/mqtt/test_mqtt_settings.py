"""The [mqtt] settings: the example file, the environment, and clear errors for bad values."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from gateway.config import load_settings

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "wmsn-gateway.toml"


def test_the_example_config_gives_the_defaults_of_the_mqtt_section() -> None:
    s = load_settings(DEPLOY).mqtt
    assert (s.enabled, s.host, s.port, s.topic_prefix, s.qos, s.retain) == (
        False,
        "127.0.0.1",
        1883,
        "wmsn",
        1,
        True,
    )
    assert s == load_settings(None).mqtt


def test_credentials_come_from_the_environment_and_are_not_printed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("WMSN_MQTT__USERNAME", "gateway")
    monkeypatch.setenv("WMSN_MQTT__PASSWORD", "s3cret-pw")
    monkeypatch.setenv("WMSN_MQTT__PORT", "8883")
    s = load_settings(DEPLOY, **{"mqtt.topic_prefix": "site/room2"}).mqtt
    assert s.username == "gateway" and s.password is not None
    assert s.password.get_secret_value() == "s3cret-pw"
    assert (s.port, s.topic_prefix) == (8883, "site/room2")
    assert "s3cret-pw" not in repr(s) and "s3cret-pw" not in str(s.model_dump())


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("mqtt.topic_prefix", "wmsn/#", "must not contain '+', '#'"),
        ("mqtt.topic_prefix", "/wmsn", "must be non-empty levels"),
        ("mqtt.topic_prefix", "", "must be non-empty levels"),
        ("mqtt.port", 0, "greater than or equal to 1"),
        ("mqtt.qos", 3, "Input should be 0, 1 or 2"),
        ("mqtt.reconnect_max_s", 0.5, "reconnect_max_s (0.5) is below reconnect_min_s (1.0)"),
    ],
)
def test_bad_values_are_refused_with_the_field_named(key: str, value: object, message: str) -> None:
    with pytest.raises(ValidationError) as err:
        load_settings(None, **{key: value})
    assert message in str(err.value)
    assert "mqtt" in str(err.value)
