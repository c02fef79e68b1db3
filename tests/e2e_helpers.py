"""End-to-end harness: `jamesd --virtual` as a subprocess, a Zenoh client, and an independent CAN-log decoder.

The CAN decoder reads the candump log with python-can's reader and decodes the frames from the protocol facts
(identifier = class<<8 | src<<4 | dst/type; data[0] = code | axis bit 7), not with jamesd's codec or driver.
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from jamesd.client import ArmClient
from tests.zenoh_helpers import endpoint, free_port

POSITION_MOVE = 27
VELOCITY_MOVE = 28
CONTROLLER_IDLE = 2
DISABLE_PWM_PAD = 6
ENABLE_PWM_PAD = 5
CONTROLLER_RUN = 1
SET_BCAST_POLICY = 73


@dataclass
class DaemonProc:
    """A running `jamesd --virtual` subprocess and a client connected to it."""

    proc: subprocess.Popen[str]
    client: ArmClient
    endpoint: str
    record: Path | None
    stdout: list[str] = field(default_factory=list)

    def wait_exit(self, timeout: float) -> int:
        """Wait for the process to exit; returns its status (raises TimeoutExpired)."""
        rc = self.proc.wait(timeout)
        out, err = self.proc.communicate()
        self.stdout.append(out)
        self.stderr = err
        return rc

    def terminate(self) -> tuple[int, float]:
        """SIGTERM; returns (exit status, seconds until exit)."""
        t = time.monotonic()
        self.sigterm_wall = time.time()  # the CAN log stamps sent frames with the wall clock
        self.proc.send_signal(signal.SIGTERM)
        rc = self.wait_exit(10.0)
        return rc, time.monotonic() - t

    def close(self) -> None:
        """Kill the daemon if still running and close the client."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.client.close()


def weights_args() -> list[str]:
    """``--weights FILE`` when $JAMESD_E2E_WEIGHTS names another weights file to test with (default: packaged)."""
    w = os.environ.get("JAMESD_E2E_WEIGHTS")
    return ["--weights", w] if w else []


def start_daemon(*args: str, record: Path | None = None, env: dict[str, str] | None = None,
                 wait_active: float = 60.0) -> DaemonProc:
    """Start `jamesd --virtual --no-rt` on a free loopback port; returns once its state stream says active."""
    ep = endpoint(free_port())
    cmd = [sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", "--zenoh-listen", ep, *weights_args(), *args]
    if record is not None:
        cmd += ["--record", str(record)]
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=full_env)
    client = ArmClient((ep,))
    d = DaemonProc(proc, client, ep, record)
    end = time.monotonic() + wait_active
    while time.monotonic() < end:
        if proc.poll() is not None:
            out, err = proc.communicate()
            client.close()
            raise RuntimeError(f"jamesd exited with {proc.returncode} before becoming active:\n{err}\n{out}")
        st = client.latest_state(0.1)
        if st is not None and st["mode"] == "active":
            return d
    d.close()
    raise RuntimeError("jamesd did not become active in time")


# --------------------------------------------------------------------------------------------------------------
# Independent CAN-log decoding

@dataclass(frozen=True)
class Frame:
    t: float
    rx: bool  # received by the daemon (sent by a board)
    ident: int
    data: bytes


def read_can_log(path: Path) -> list[Frame]:
    """Every frame of a candump log (python-can's reader), in order."""
    out = []
    for msg in can.CanutilsLogReader(str(path)):
        out.append(Frame(msg.timestamp, bool(msg.is_rx), msg.arbitration_id, bytes(msg.data)))
    return out


def commands_to(frames: list[Frame], board: int) -> list[tuple[int, int, bytes, float]]:
    """(code, axis, data, t) of every polling command the PC sent to ``board``, in order."""
    out = []
    for f in frames:
        cls, src, dst = f.ident >> 8, (f.ident >> 4) & 0xF, f.ident & 0xF
        if cls == 0 and src == 0 and dst == board and not f.rx and f.data:
            out.append((f.data[0] & 0x7F, f.data[0] >> 7, f.data, f.t))
    return out


def position_move(data: bytes) -> tuple[int, int]:
    """(target ticks, speed in 10 ticks/s) of a POSITION_MOVE frame (facts §2.1: i32 @1, i16 @5)."""
    assert len(data) == 7, f"POSITION_MOVE must be 7 bytes, not {len(data)}"
    return struct.unpack_from("<ih", data, 1)


def velocity_move(data: bytes) -> tuple[int, int]:
    """(velocity, acceleration) fields of a VELOCITY_MOVE frame (facts §2.1: i16 @1, i16 @3)."""
    assert len(data) == 5, f"VELOCITY_MOVE must be 5 bytes, not {len(data)}"
    return struct.unpack_from("<hh", data, 1)


def position_broadcasts(frames: list[Frame], board: int) -> list[tuple[float, int, int]]:
    """(t, ticks axis 0, ticks axis 1) of the POSITION broadcasts of ``board`` (ID 0x100|board<<4|1)."""
    ident = 0x100 | (board << 4) | 1
    return [(f.t, *struct.unpack("<ii", f.data)) for f in frames if f.ident == ident and len(f.data) == 8]
