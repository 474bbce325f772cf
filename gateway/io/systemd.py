"""systemd's notify protocol (sd_notify(3)) for a Type=notify service, without libsystemd.

`sd_notify("READY=1")` sends one datagram to the AF_UNIX socket named by $NOTIFY_SOCKET
(an abstract socket when the name starts with "@"). Outside systemd (no $NOTIFY_SOCKET) it
does nothing, and a socket that went away is ignored: notifying never fails the service.
"""

from __future__ import annotations

import contextlib
import os
import socket

__all__ = ["sd_notify"]


def sd_notify(message: str) -> None:
    """Send a systemd notification when running under Type=notify; no-op otherwise."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    with contextlib.suppress(OSError), socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.connect(addr)
        s.sendall(message.encode())
