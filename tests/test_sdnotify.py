"""The systemd notify protocol against a datagram socket the test opens (path and abstract names)."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from jamesd.sdnotify import Notifier


def _recv_all(sock: socket.socket) -> list[str]:
    out = []
    sock.setblocking(False)
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


def test_notify_over_path_socket(tmp_path: Path) -> None:
    path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.enabled and n.watchdog_interval_s == pytest.approx(1.0)
    assert n.ready("active, 10 ms")
    assert n.watchdog()
    assert n.status("active\ntarget none")
    assert n.stopping()
    msgs = _recv_all(srv)
    assert msgs == ["READY=1\nSTATUS=active, 10 ms", "WATCHDOG=1", "STATUS=active target none", "STOPPING=1"]
    assert n.sent == 4 and n.errors == 0
    n.close()
    srv.close()


def test_notify_over_abstract_socket() -> None:
    name = f"jamesd-test-{os.getpid()}"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind("\0" + name)
    n = Notifier({"NOTIFY_SOCKET": "@" + name})
    assert n.ready()
    assert _recv_all(srv) == ["READY=1"]
    assert n.watchdog_interval_s == 0.0  # no WATCHDOG_USEC: no watchdog
    srv.close()


def test_without_socket_everything_is_a_noop() -> None:
    n = Notifier({})
    assert not n.enabled
    assert not n.ready() and not n.watchdog() and n.sent == 0


def test_watchdog_for_another_pid_is_ignored(tmp_path: Path) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "x"), "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"})
    assert n.watchdog_interval_s == 0.0


def test_vanished_supervisor_is_counted_not_raised(tmp_path: Path) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert not n.ready()
    assert n.errors == 1
