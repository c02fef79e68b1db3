"""Shared helpers for the Zenoh / CLI / end-to-end tests: free loopback ports."""

from __future__ import annotations

import socket


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    """The loopback Zenoh endpoint for ``port``."""
    return f"tcp/127.0.0.1:{port}"
