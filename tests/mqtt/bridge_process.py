"""A bridge in a process of its own, for the last-will test: `bridge_process.py PORT PREFIX`.

It connects to the broker on 127.0.0.1:PORT and runs until killed.
"""

from __future__ import annotations

import asyncio
import sys

from bridge_runtime import RecordRuntime

from gateway.config import MqttSettings
from gateway.mqtt import MqttBridge


async def main(port: int, prefix: str) -> None:
    settings = MqttSettings(enabled=True, port=port, topic_prefix=prefix, keepalive_s=10)
    await MqttBridge(settings).run(RecordRuntime(), asyncio.Event())


if __name__ == "__main__":
    asyncio.run(main(int(sys.argv[1]), sys.argv[2]))
