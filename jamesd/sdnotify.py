"""The systemd notify protocol (sd_notify(3)) over ``$NOTIFY_SOCKET``: READY=1, WATCHDOG=1, STATUS=, STOPPING=1.

Without ``$NOTIFY_SOCKET`` (not started by systemd with Type=notify) every call is a cheap no-op. The socket is a
Unix datagram socket, a filesystem path or an abstract name (leading ``@``). Send errors are swallowed and
counted: the daemon must never fail because its supervisor went away.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


class Notifier:
    """Sends sd_notify messages; ``enabled`` is False when there is no notify socket."""

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "")
        self.errors = 0
        self.sent = 0
        self._sock: socket.socket | None = None
        self._addr: str | bytes = ""
        if addr and addr[0] in ("/", "@"):
            self._addr = ("\0" + addr[1:]).encode() if addr[0] == "@" else addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self.watchdog_usec = 0
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if usec.isdigit() and (not pid or (pid.isdigit() and int(pid) == os.getpid())):
            self.watchdog_usec = int(usec)

    @property
    def enabled(self) -> bool:
        """True when a notify socket is configured."""
        return self._sock is not None

    @property
    def watchdog_interval_s(self) -> float:
        """How often to send WATCHDOG=1 (half of WatchdogSec, as sd_watchdog_enabled(3) advises); 0 = never."""
        return self.watchdog_usec * 0.5e-6

    def notify(self, message: str) -> bool:
        """Send one raw message (``KEY=VALUE`` lines); True when it was sent."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto(message.encode("utf-8", "replace"), self._addr)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1 (plus an optional STATUS line): the service is up (jamesd: active, loop running)."""
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        """WATCHDOG=1: the loop is healthy (send only while it is)."""
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """STATUS=text: a one-line human-readable status shown by ``systemctl status``."""
        return self.notify("STATUS=" + text.replace("\n", " "))

    def stopping(self) -> bool:
        """STOPPING=1: shutdown has begun."""
        return self.notify("STOPPING=1")

    def close(self) -> None:
        """Close the socket (further calls are no-ops)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
