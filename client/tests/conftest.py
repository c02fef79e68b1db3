"""The client's tests: a stand-in daemon on a free loopback port (no jamesd, no robot stack: only this distribution)."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import msgpack
import pytest
import zenoh

from jamesd_client import client_config
from jamesd_client.messages import MessageError, decode_command, decode_target


def free_endpoint() -> str:
    """A loopback Zenoh endpoint on a TCP port free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class FakeDaemon:
    """A stand-in for jamesd: validates targets with the schemas, publishes a state every ``period_s`` in which the
    hand moves toward the newest target at ``speed`` m/s. Knobs: ``held``, ``reachable``, ``mode``, ``faults``."""

    def __init__(self, endpoint: str, prefix: str = "james/arm", period_s: float = 0.01, speed: float = 0.5) -> None:
        self.endpoint = endpoint
        cfg = client_config(connect=(), listen=(endpoint,))
        self.session = zenoh.open(cfg)
        self.prefix = prefix
        self.period_s = period_s
        self.speed = speed
        self.held = False
        self.reachable: bool | None = True
        self.mode = "active"
        self.faults: list[str] = []
        self.x = [0.17, -0.18, -0.18]
        self.target: list[float] | None = None
        self.seq: int | None = None
        self.rejected_by: dict[str, int] = {}
        self.commands: list[str] = []
        self._pub = self.session.declare_publisher(f"{prefix}/state")
        self._subs = [self.session.declare_subscriber(f"{prefix}/target", self._on_target),
                      self.session.declare_subscriber(f"{prefix}/command", self._on_command)]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.tick = 0
        self._thread.start()

    def _on_target(self, sample: zenoh.Sample) -> None:
        try:
            t = decode_target(sample.payload.to_bytes())
        except MessageError as exc:
            self.rejected_by[exc.reason] = self.rejected_by.get(exc.reason, 0) + 1
            return
        self.target, self.seq = list(t.p), t.seq

    def _on_command(self, sample: zenoh.Sample) -> None:
        cmd = decode_command(sample.payload.to_bytes())
        self.commands.append(cmd)
        if cmd in ("hold", "resume"):
            self.held = cmd == "hold"

    def state(self) -> dict[str, Any]:
        target = None if self.target is None else list(self.target)
        err = None if target is None else math.dist(target, self.x)
        return {"t": self.tick * self.period_s, "tick": self.tick, "mode": self.mode, "held": self.held,
                "q": [0.0] * 4, "qd": [0.0] * 4, "qd_cmd": [0.0] * 4, "x": list(self.x), "x_ref": list(self.x),
                "xd_ref": [0.0] * 3, "target": target, "err": err, "target_seq": self.seq if target else None,
                "reachable": self.reachable if target else None, "late_us": 10.0, "overruns": 0,
                "rejected": sum(self.rejected_by.values()), "rejected_by": dict(self.rejected_by),
                "faults": list(self.faults)}

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.tick += 1
            if self.target is not None and not self.held and self.mode == "active" and self.reachable is not False:
                d = [a - b for a, b in zip(self.target, self.x, strict=True)]
                n = math.hypot(*d)
                step = min(n, self.speed * self.period_s)
                if n > 0:
                    self.x = [b + step * a / n for a, b in zip(d, self.x, strict=True)]
            self._pub.put(msgpack.packb(self.state(), use_bin_type=True))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for s in self._subs:
            s.undeclare()
        self._pub.undeclare()
        self.session.close()


@pytest.fixture
def daemon() -> Iterator[FakeDaemon]:
    d = FakeDaemon(free_endpoint())
    time.sleep(0.05)
    yield d
    d.close()
