"""End-to-end checks shared by the simulated-time and the wall-clock tests — an independent CAN-log decoder, the
safety envelope, the fault matrix's moving target — and the wall-clock harness of the real CLI (`jamesd --virtual`
as a subprocess, a Zenoh client, a target streamer thread).

The CAN decoder reads the candump log with python-can's reader and decodes the frames from the protocol facts
(identifier = class<<8 | src<<4 | dst/type; data[0] = code | axis bit 7), not with jamesd's codec or driver.
"""

from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from jamesd.config import Config
from jamesd.control.kinematics import ArmKinematics
from jamesd_client import ArmClient
from tests.zenoh_helpers import endpoint, free_port

POSITION_MOVE = 27
VELOCITY_MOVE = 28
CONTROLLER_IDLE = 2
DISABLE_PWM_PAD = 6
ENABLE_PWM_PAD = 5
CONTROLLER_RUN = 1
SET_BCAST_POLICY = 73

CFG = Config()
JOINTS = CFG.robot.joints
QD_MAX = CFG.safety.qd_max_deg_s
LIMIT_TOL_DEG = 0.5
"""Measured joint angles may exceed Table I by this much (deg): the firmware clamps its desired position at the
limit, the PID's own overshoot is allowed."""
MEASURED_SPEED_FACTOR = 1.25
"""Measured joint speeds over 100 ms windows may exceed the saturation by the boards' PID tracking overshoot.
The commands never exceed it (checked exactly, state stream and wire). The joints' own motion overshoots it
≈5–12 % in tests/test_sim_session.py, and up to ≈23 % (q3: 29–31 °/s) when a far target makes the joint accelerate
from rest to the saturation: it lags its first POSITION_MOVE targets by ≈0.5° and the firmware's minimum-jerk
moves catch up faster than the speed field (docs/safety.md, fault matrix notes)."""

# --------------------------------------------------------------------------------------------------------------
# The fault matrix's moving target

_kin = ArmKinematics(CFG.robot)
CENTRE = np.array(_kin.fk(np.radians([45.0, -10.0, -20.0, 60.0])))
RADIUS_M = 0.04
OMEGA = 2 * math.pi * 0.25  # rad/s of the target on its circle


def moving_target(t: float) -> np.ndarray:
    """The target at ``t`` s after the start of motion: a 4 cm circle in the x-z plane, one turn per 4 s (m)."""
    return CENTRE + RADIUS_M * np.array([math.cos(OMEGA * t) - 1.0, 0.0, math.sin(OMEGA * t)])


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


def joint_track(frames: list[Frame], j: Any) -> tuple[np.ndarray, np.ndarray]:
    """(t [s], q [model deg]) of joint ``j`` from its board's POSITION broadcasts in the CAN log."""
    pos = position_broadcasts(frames, j.board)
    t = np.array([p[0] for p in pos])
    q = np.array([j.q_from_ticks(p[1 + j.channel]) for p in pos])
    return t, q


# --------------------------------------------------------------------------------------------------------------
# The safety envelope

def assert_commands_safe(states: list[dict[str, Any]]) -> None:
    """Every tick: commanded joint speed within the saturation, measured angle within the limits (state stream)."""
    assert states, "no state recorded"
    qd_cmd = np.array([st["qd_cmd"] for st in states])
    assert np.abs(qd_cmd).max() <= QD_MAX + 1e-9, f"commanded {np.abs(qd_cmd).max():.3f} deg/s"
    q = np.array([st["q"] for st in states])
    lo = np.array([j.q_min for j in JOINTS]) - LIMIT_TOL_DEG
    hi = np.array([j.q_max for j in JOINTS]) + LIMIT_TOL_DEG
    assert (q >= lo).all() and (q <= hi).all(), f"q range {q.min(axis=0)} .. {q.max(axis=0)}"


def assert_wire_safe(frames: list[Frame]) -> int:
    """Every POSITION_MOVE/VELOCITY_MOVE on the wire within the limits and the saturation; returns their count."""
    moves = 0
    for j in JOINTS:
        lo, hi = sorted((j.ticks(j.q_min), j.ticks(j.q_max)))
        for code, axis, data, _t in commands_to(frames, j.board):
            if axis != j.channel:
                continue
            if code == POSITION_MOVE:
                ticks, speed = position_move(data)
                assert lo - 1 <= ticks <= hi + 1, f"{j.name}: POSITION_MOVE to {ticks} outside [{lo}, {hi}]"
                deg_s = speed * 10.0 / j.encoder  # speed unit: 10 ticks/s
                assert deg_s <= QD_MAX + 10.0 / j.encoder + 1e-9, f"{j.name}: POSITION_MOVE at {deg_s:.2f} deg/s"
                moves += 1
            elif code == VELOCITY_MOVE:
                vel, _acc = velocity_move(data)
                deg_s = abs(vel) / (1 << CFG.robot.vel_shift) * 1000.0 / j.encoder
                assert deg_s <= QD_MAX + 1.0, f"{j.name}: VELOCITY_MOVE at {deg_s:.2f} deg/s"
                moves += 1
    return moves


def measured_speeds(t: np.ndarray, q: np.ndarray, window_s: float = 0.1) -> np.ndarray:
    """|Δq|/Δt (deg/s) between samples at least ``window_s`` apart (by time: robust to lost or delayed frames)."""
    k = np.searchsorted(t, t + window_s)
    ok = k < len(t)
    if not ok.any():
        return np.zeros(0)
    return np.abs(q[k[ok]] - q[ok]) / (t[k[ok]] - t[ok])


def assert_motion_safe(frames: list[Frame], window_s: float = 0.1) -> None:
    """The joints' own motion, from the POSITION broadcasts: within the limits and, over ``window_s`` windows
    while under control (before CONTROLLER_IDLE), within the saturation plus the PID's tracking overshoot."""
    for j in JOINTS:
        t, q = joint_track(frames, j)
        assert len(t) > 10, f"{j.name}: no POSITION broadcasts in the CAN log"
        assert q.min() >= j.q_min - LIMIT_TOL_DEG and q.max() <= j.q_max + LIMIT_TOL_DEG, (j.name, q.min(), q.max())
        idles = [tt for code, _a, _d, tt in commands_to(frames, j.board) if code == CONTROLLER_IDLE]
        keep = t < (min(idles) if idles else math.inf)
        speed = measured_speeds(t[keep], q[keep], window_s)
        if speed.size:
            assert speed.max() <= MEASURED_SPEED_FACTOR * QD_MAX, f"{j.name}: {speed.max():.1f} deg/s"


def assert_stopped_in_order(frames: list[Frame], *, zero_velocity_first: bool = True) -> dict[str, float]:
    """The stop on every joint: after its last POSITION_MOVE, a zero VELOCITY_MOVE first (``zero_velocity_first``),
    CONTROLLER_IDLE before DISABLE_PWM_PAD, no POSITION_MOVE after. Returns each joint's last POSITION_MOVE time."""
    last = {}
    for j in JOINTS:
        cmds = [(code, data, t) for code, axis, data, t in commands_to(frames, j.board) if axis == j.channel]
        k = max(i for i, (c, _d, _t) in enumerate(cmds) if c == POSITION_MOVE)
        last[j.name] = cmds[k][2]
        after = cmds[k + 1:]
        codes = [c for c, _d, _t in after]
        if zero_velocity_first:
            assert codes[:1] == [VELOCITY_MOVE] and velocity_move(after[0][1])[0] == 0, (j.name, codes)
        assert CONTROLLER_IDLE in codes and DISABLE_PWM_PAD in codes, (j.name, codes)
        assert codes.index(CONTROLLER_IDLE) < codes.index(DISABLE_PWM_PAD), (j.name, codes)
    return last


# --------------------------------------------------------------------------------------------------------------
# Wall clock: the real CLI as a subprocess

@dataclass
class DaemonProc:
    """A running `jamesd --virtual` subprocess and a client connected to it."""

    proc: subprocess.Popen[str]
    client: ArmClient
    endpoint: str
    record: Path | None
    stdout: list[str] = field(default_factory=list)
    stderr: str = ""
    sigterm_wall: float = 0.0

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
        rc = self.wait_exit(30.0)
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


LOADED_HOST = ("--max-stall-periods", "1000")
"""The wall-clock daemons' options on this shared, loaded test machine, where they run without real-time scheduling
(--no-rt): stalls of tens of ms between two ticks are normal here, and the default bound (3 periods) would stop the
arm. The stall check itself is tested on simulated time (tests/test_loop_stall.py)."""


def start_daemon(*args: str, record: Path | None = None, env: dict[str, str] | None = None,
                 wait_active: float = 120.0) -> DaemonProc:
    """Start `jamesd --virtual --no-rt` on a free loopback port; returns once its state stream says active (a
    loaded host may take tens of seconds to import and bring up)."""
    ep = endpoint(free_port())
    cmd = [sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", *LOADED_HOST, "--zenoh-listen", ep,
           *weights_args(), *args]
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


class TargetStreamer(threading.Thread):
    """Publishes ``target_of(t)`` at ``rate_hz`` from a thread until stopped (the vision process's role)."""

    def __init__(self, client: Any, target_of: Callable[[float], np.ndarray], rate_hz: float = 50.0) -> None:
        super().__init__(daemon=True, name="target-streamer")
        self.client = client
        self.target_of = target_of
        self.period = 1.0 / rate_hz
        self.stop_ev = threading.Event()
        self.sent = 0

    def run(self) -> None:
        t0 = time.monotonic()
        nxt = t0
        while not self.stop_ev.is_set():
            self.sent += 1
            self.client.send_target(self.target_of(time.monotonic() - t0), seq=self.sent)
            nxt += self.period
            self.stop_ev.wait(max(0.0, nxt - time.monotonic()))

    def stop(self) -> None:
        self.stop_ev.set()
        self.join(2.0)


def stop_all(*procs: subprocess.Popen | None) -> None:
    """Terminate the processes still running (killed after 10 s), in order."""
    for proc in procs:
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
