"""A real Mosquitto broker on 127.0.0.1 for the MQTT bridge tests, and a real subscriber.

(A module of its own, not conftest.py: every test folder has a conftest module of that name.)

The broker runs from a config file in tmp_path on a free port; `restart()` stops it and starts
it again on the same port, `pause()`/`resume()` freeze it with SIGSTOP/SIGCONT (a broker that
stops reading: the slow-broker case). CI installs Debian's `mosquitto`; a machine without the
binary skips these tests and says why.
"""

from __future__ import annotations

import contextlib
import os
import queue
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion

MOSQUITTO = shutil.which("mosquitto") or (
    "/usr/sbin/mosquitto" if os.path.exists("/usr/sbin/mosquitto") else None
)
WAIT_S = 10.0  # an upper bound for things that take milliseconds; never a timed assertion


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(cond: Callable[[], bool], what: str, timeout: float = WAIT_S) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.01)


@dataclass
class Broker:
    workdir: Path
    persistence: bool = False
    port: int = field(default_factory=free_port)
    users: dict[str, str] | None = None  # when set: no anonymous clients, these passwords
    proc: subprocess.Popen[bytes] | None = None
    host: str = "127.0.0.1"

    def start(self) -> None:
        conf = self.workdir / "mosquitto.conf"
        lines = [
            f"listener {self.port} 127.0.0.1",
            "user root",  # run as root stays root, so it can write its files in tmp_path
            f"log_dest file {self.workdir / 'mosquitto.log'}",
            "log_type all",
        ]
        if self.users is None:
            lines.append("allow_anonymous true")
        else:
            passwd = self.workdir / "passwd"
            passwd.write_text("")
            for user, password in self.users.items():
                subprocess.run(
                    ["mosquitto_passwd", "-b", str(passwd), user, password],
                    check=True,
                    capture_output=True,
                )
            lines += ["allow_anonymous false", f"password_file {passwd}"]
        if self.persistence:
            lines += ["persistence true", f"persistence_location {self.workdir}/"]
        else:
            lines.append("persistence false")
        conf.write_text("\n".join(lines) + "\n")
        assert MOSQUITTO is not None
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(conf)], stderr=subprocess.DEVNULL)
        wait_until(self._accepts, f"mosquitto on port {self.port}")

    def _accepts(self) -> bool:
        assert self.proc is not None
        if self.proc.poll() is not None:
            log = (self.workdir / "mosquitto.log").read_text(errors="replace")
            raise AssertionError(f"mosquitto exited with {self.proc.returncode}:\n{log[-2000:]}")
        try:
            socket.create_connection((self.host, self.port), timeout=0.5).close()
        except OSError:
            return False
        return True

    def stop(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.terminate()  # SIGTERM: mosquitto saves its persistence file and exits
            try:
                proc.wait(timeout=WAIT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def restart(self) -> None:
        self.stop()
        self.start()

    def pause(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGCONT)


class Subscriber:
    """A real paho-mqtt client that records every message it receives."""

    def __init__(self, broker: Broker, topic: str, client_id: str = "", clean: bool = True):
        self.messages: queue.Queue[mqtt.MQTTMessage] = queue.Queue()
        self.seen: list[mqtt.MQTTMessage] = []
        self._backlog: list[mqtt.MQTTMessage] = []
        self.subscribed = False
        self.client = mqtt.Client(
            CallbackAPIVersion.VERSION2, client_id=client_id, clean_session=clean
        )
        self.client.on_message = lambda c, u, msg: self.messages.put(msg)
        self.client.on_subscribe = self._on_subscribe
        self.client.on_connect = lambda c, u, f, rc, p=None: c.subscribe(topic, qos=1)
        self.client.reconnect_delay_set(1, 1)
        self.client.connect(broker.host, broker.port, keepalive=10)
        self.client.loop_start()
        wait_until(lambda: self.subscribed, f"the subscription to {topic}")

    def _on_subscribe(self, c: object, u: object, mid: int, rcs: object, p: object) -> None:
        self.subscribed = True

    def next(self, topic: str | None = None, timeout: float = WAIT_S) -> mqtt.MQTTMessage:
        """The next message not yet returned (on `topic`: messages on other topics stay
        for later calls), or fail after `timeout`."""
        for i, msg in enumerate(self._backlog):
            if topic is None or msg.topic == topic:
                return self._backlog.pop(i)
        end = time.monotonic() + timeout
        while True:
            try:
                msg = self.messages.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no message on {topic or 'any topic'}") from None
            self.seen.append(msg)
            if topic is None or msg.topic == topic:
                return msg
            self._backlog.append(msg)

    def received(self) -> list[mqtt.MQTTMessage]:
        """Every message received so far, returned by next() or not."""
        while True:
            try:
                msg = self.messages.get_nowait()
            except queue.Empty:
                return list(self.seen)
            self.seen.append(msg)
            self._backlog.append(msg)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.disconnect()
        self.client.loop_stop()


@contextlib.contextmanager
def running_broker(workdir: Path) -> Iterator[Broker]:
    """A started Broker in `workdir` (created), stopped at the end; skips without mosquitto."""
    if MOSQUITTO is None:
        import pytest

        pytest.skip("mosquitto is not installed (Debian package `mosquitto`)")
    b = Broker(workdir)
    b.workdir.mkdir()
    b.start()
    try:
        yield b
    finally:
        b.stop()
