"""The plant seam: what the loop reads from and writes to the arm, and the CAN boards behind it.

The loop talks only to a :class:`Plant`::

    plant.configure()                 # bring-up without enabling: fingerprint, limits, PIDs, broadcasts
    fb = plant.enable(now)            # motors on, holding where they are; the first Feedback
    while running:
        fb = plant.read(now)          # joint angles and velocities, their age, a fault if a watchdog fired
        plant.write(JointCommand(qd, q), now)
    plant.stop()                      # after a fault: zero velocity, idle, PWM off
    plant.close()                     # the clean end: stop if enabled, broadcasts off, bus released

:class:`HardwarePlant` is James's motor boards on a CAN bus through :class:`jamesd.can.boards.BoardDriver`; it is
also what ``--virtual`` runs, with the emulated boards on the other end of a python-can virtual bus
(:class:`jamesd.emulator.plant.EmulatedPlant`), so the frames are always exercised. ``now`` is the caller's clock
(s); the plant reads no clock in ``read``/``write``, so a simulated clock gives deterministic runs.

The feedback watchdogs live here (they are about the boards, not the control law): no POSITION broadcast from a
board for ``safety.feedback_timeout_periods`` broadcast periods, an axis fault bit, a stalled joint (the driver's
stall watchdog), CAN bus-off or over-temperature in a board's STATUS. A non-finite value is the controller's to
find. Units: rad, rad/s, s.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from jamesd.can.boards import MIN_LOOKAHEAD_PERIODS, BoardDriver, BoardState
from jamesd.can.bus import CanBus
from jamesd.can.status import axis_fault_names, is_bus_off, is_over_temperature
from jamesd.config import Config

log = logging.getLogger("jamesd")


def command_hold_s(cfg: Config) -> float:
    """How long the boards may keep executing one command (s): the loop period, or the driver's position
    look-ahead if that is longer (``can.lookahead_s``, at least 1.5 periods: BoardDriver.set_command_period). The
    safety layer bounds every command over this horizon."""
    period_s = cfg.loop.period_ms * 1e-3
    return max(period_s, cfg.can.lookahead_s, MIN_LOOKAHEAD_PERIODS * period_s)


@dataclass
class Feedback:
    """The newest reading of the arm (the plant's buffers, rewritten by the next read).

    Attributes:
        q: joint angles [n] (rad, model convention).
        qd: joint velocities [n] (rad/s).
        age_s: age of the oldest board's newest position reading at ``now`` (s; inf before the first).
        fault: the first feedback watchdog that fired, as a message naming the board/joint; None when healthy.
    """

    q: np.ndarray
    qd: np.ndarray
    age_s: float = math.inf
    fault: str | None = None


@dataclass
class JointCommand:
    """One tick's command to the plant: joint velocities ``qd`` [n] (rad/s) and the joint reference ``q`` [n] (rad)
    they move from (position-streaming boards are sent ``q + qd·look-ahead``)."""

    qd: np.ndarray
    q: np.ndarray


class Plant(Protocol):
    """What the loop needs of the arm (see the module docstring)."""

    description: str
    hold_s: float  # how long the plant may keep executing one command (s): the safety layer's horizon

    def configure(self) -> None: ...
    def facts(self) -> dict[str, object]: ...
    def enable(self, now: float) -> Feedback: ...
    def read(self, now: float) -> Feedback: ...
    def write(self, cmd: JointCommand, now: float) -> None: ...
    def stop(self) -> None: ...
    def close(self) -> None: ...


class PlantError(RuntimeError):
    """The plant could not be brought up (a board silent, wrong firmware, a bus error); the message says which."""


def _status_event(byte0: int) -> str:
    """The words for a STATUS frame of a board whose STATUS is an event (G1): it only says that the board has
    something to report; its byte 0 is axis 0's fault register as an unmasked OR, where fault input k sets bits
    0..2k+1 (firmware_proto/README.md, G1 findings); the other bytes are not reliable and are not read."""
    if not byte0:
        return ("STATUS reports a fault that a G1 board does not describe reliably (not axis 0's: axis 1's, a CAN "
                "error or a main-loop overrun)")
    k = (byte0.bit_length() - 2) // 2
    return f"STATUS reports a fault: axis 0 fault register 0x{byte0:02X} (PWM fault input {k})"


class HardwarePlant:
    """James's motor boards on one CAN bus (any python-can interface, including ``virtual``).

    Args:
        bus: the open bus (:func:`jamesd.can.bus.open_bus`); closed by :meth:`close`.
        cfg: the configuration (robot, can, safety, loop).
        clock: monotonic clock (s) the driver's blocking bring-up and stop wait on.
    """

    def __init__(self, bus: CanBus, cfg: Config, clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.cfg = cfg
        self.driver = BoardDriver(bus, cfg.robot, cfg.can, clock=clock)
        period_s = cfg.loop.period_ms * 1e-3
        self.driver.set_speed_limit(math.radians(min(cfg.safety.qd_max_deg_s, cfg.safety.qd_limit_deg_s)))
        self.driver.set_command_period(period_s)  # POSITION_MOVE speeds that match the re-plan rate
        self.hold_s = command_hold_s(cfg)  # = max(period, the driver's effective look-ahead)
        self.description = f"CAN {cfg.can.interface}:{cfg.can.channel}"
        n = len(cfg.robot.joints)
        self._fb = Feedback(q=np.zeros(n), qd=np.zeros(n))
        self.feedback_timeout_s = math.inf  # set by configure, from the boards' broadcast period
        self._found: dict[str, object] = {}  # what the bring-up found (facts())

    def configure(self) -> None:
        """Fingerprint and configure every board without enabling a joint; PlantError naming what failed."""
        from jamesd.can.boards import BoardError

        try:
            self.driver.fingerprint()
            self.driver.configure()
        except BoardError as exc:
            raise PlantError(str(exc)) from None
        self.feedback_timeout_s = (self.cfg.safety.feedback_timeout_periods
                                   * self.driver.codec.gen.broadcast_period_ms * 1e-3)
        d = self.driver
        self._found = {"generation": d.generation, "command_mode": d.mode,
                       "boards": {str(b): {"board_type": i.board_type, "version": i.version, "build": i.build}
                                  for b, i in d.info.items()}}
        log.info("boards: %s", self.boards_summary)

    @property
    def boards_summary(self) -> str:
        """One line per board of what fingerprinting found, and the command mode."""
        info = ", ".join(f"{b}: {i.generation.upper()} type {i.board_type} v0x{i.version:04X} build {i.build}"
                         for b, i in self.driver.info.items())
        return f"{info}; command mode {self.driver.mode}"

    def facts(self) -> dict[str, object]:
        """What the bring-up found, for the recording: the firmware generation, the command mode and per board its
        type, version and build (only the description before :meth:`configure`)."""
        return {"description": self.description, **self._found}

    def enable(self, now: float) -> Feedback:
        """Enable every joint holding its position; returns the first reading. PlantError if refused."""
        from jamesd.can.boards import BoardError

        try:
            self.driver.enable()
        except BoardError as exc:
            raise PlantError(str(exc)) from None
        return self.read(now)

    def read(self, now: float) -> Feedback:
        """Drain the bus (non-blocking) and return the newest reading with its watchdog verdict at ``now`` (s)."""
        st = self.driver.poll(now)
        fb = self._fb
        fb.q[:] = st.q
        fb.qd[:] = st.qdot
        fb.age_s = max(st.position_age_s.tolist(), default=math.inf)
        fb.fault = self._watchdog(st)
        return fb

    def _watchdog(self, st: BoardState) -> str | None:
        """The first failing feedback watchdog, in priority order, as a message (None when healthy)."""
        robot = self.cfg.robot
        limit = self.feedback_timeout_s
        for b, age in zip(st.boards, st.position_age_s.tolist(), strict=True):
            if not age <= limit:  # NaN fails too
                return f"board {b}: no position feedback for {age * 1e3:.0f} ms (limit {limit * 1e3:.0f} ms)"
        tables = self.driver.tables
        for i, bits in enumerate(st.fault.tolist()):
            if bits:
                j = robot.joints[i]
                return f"board {j.board} axis {j.channel} ({j.name}): fault {axis_fault_names(bits, tables)}"
        for b, reports, byte0 in zip(st.boards, st.status_reports.tolist(), st.status_byte0.tolist(), strict=True):
            if reports:
                return f"board {b}: {_status_event(byte0)}"
        for i, stalled in enumerate(st.stalled.tolist()):
            if stalled:
                j = robot.joints[i]
                return (f"board {j.board} axis {j.channel} ({j.name}): stalled, PID output at full PWM without the "
                        "encoder moving (stuck encoder or blocked joint)")
        for b, can_status, board_status in zip(st.boards, st.can_status.tolist(), st.board_status.tolist(),
                                               strict=True):
            if can_status and is_bus_off(can_status, tables):
                return f"board {b}: CAN bus-off"
            if board_status and is_over_temperature(board_status, tables):
                return f"board {b}: over-temperature"
        return None

    def write(self, cmd: JointCommand, now: float) -> None:
        """Send one command frame per joint (a non-finite joint value holds that joint; counted by the driver)."""
        self.driver.command(cmd.qd, cmd.q, now)

    def stop(self) -> None:
        """Zero velocity, settle, idle and PWM off on every joint (blocking for ``can.stop_settle_s``)."""
        self.driver.stop()

    def close(self) -> None:
        """Stop if enabled, broadcasts off, then release the bus. Safe to call twice."""
        try:
            self.driver.close()
        finally:
            self.bus.close()
