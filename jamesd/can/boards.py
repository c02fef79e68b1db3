"""The board driver: bring-up, per-tick commands and feedback, stop — James's motor boards over CAN.

Lifecycle (each step blocking, with timeouts, a :class:`BoardError` naming the board when one does not answer)::

    driver = BoardDriver(bus, cfg.robot, cfg.can)
    driver.bring_up()                    # fingerprint -> configure -> enable (holding the current position)
    while running:                       # the daemon's fixed-rate loop
        fb = driver.poll(now)            # non-blocking drain: q (rad), qdot (rad/s), faults, ages
        driver.command(qdot, q, now)     # one frame per joint
    driver.close()                       # stop (zero velocity, idle, PWM off) + broadcast mask off

Bring-up, in this order (``docs/safety.md`` explains the choices):

1. **fingerprint** every board with bootloader discovery (class 7, 0xFF) before anything is enabled (G1/G2
   disable their PWM on it): 4-byte reply = G0 (refused), 5 bytes = G1 or G2; GET_FIRMWARE_VERSION (G2 only,
   which also acknowledges the CAN protocol version G2 needs before it enables) tells them apart.
2. **configure** each joint: MIN/MAX_POSITION = Table I mapped to board ticks (a second, firmware-side layer of
   limits), the PID (P, D, I, ILIM, OFFSET, SCALE, TLIM — TLIM last: the firmware default 0 gives no output),
   VEL_SHIFT with the generation's length, G2: SET_VEL_TIMEOUT; every value read back with its GET and
   GET_ERROR_STATUS checked; then the broadcast mask (POSITION, PID_VAL, STATUS, VELOCITY) and the first
   POSITION broadcast of every board awaited.
3. **enable**: G1 ENABLE_PWM_PAD then CONTROLLER_RUN; G2 SET_CONTROL_MODE; GET_CONTROL_MODE checked.

Per tick, position streaming sends POSITION_MOVE to ``q + qdot·T_look`` at the speed that keeps the boards'
re-planned minimum-jerk trajectory moving at ``qdot`` (:func:`replan_speed_factor`); velocity mode sends
VELOCITY_MOVE. The default (``command_mode = auto``) is position streaming on G1, which has no velocity watchdog,
and velocity on G2 (SET_VEL_TIMEOUT armed). The driver reads no clock in :meth:`poll` and
:meth:`command`: the caller passes ``now``, so feedback ages are deterministic in tests.

Every received frame goes through :meth:`Codec.decode` and every command through the codec's encoders and wire-unit
conversions (:meth:`Codec.position_move`, :meth:`Codec.position_move_speed`, ...): the protocol's numbers come from
the tables only. Any number of joints on any boards: ``robot.joints`` maps each joint to a (board, channel); a
board channel that carries no joint of ours is ignored.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import can
import numpy as np

from jamesd.can.bus import CanBus
from jamesd.can.protocol import (
    BootloaderRequest,
    Codec,
    Command,
    DiscoveryReply,
    PidBroadcast,
    PositionBroadcast,
    RawBroadcast,
    Rejected,
    Reply,
    StatusBroadcast,
    VelocityBroadcast,
)
from jamesd.can.tables import ProtocolTables, load_tables
from jamesd.config import CanConfig, LoopConfig, RobotConfig

__all__ = ["BoardDriver", "BoardError", "BoardInfo", "BoardState", "commands_sent", "replan_speed_factor"]

# (setter, getter, value) of one joint's configuration, in the order sent; TLIM last (it releases the output)
_CONFIG_STEPS: tuple[tuple[str, str, str], ...] = (
    ("SET_MIN_POSITION", "GET_MIN_POSITION", "min_ticks"),
    ("SET_MAX_POSITION", "GET_MAX_POSITION", "max_ticks"),
    ("SET_P_GAIN", "GET_P_GAIN", "kp"),
    ("SET_D_GAIN", "GET_D_GAIN", "kd"),
    ("SET_I_GAIN", "GET_I_GAIN", "ki"),
    ("SET_ILIM_GAIN", "GET_ILIM_GAIN", "ilim"),
    ("SET_OFFSET", "GET_OFFSET", "offset"),
    ("SET_SCALE", "GET_SCALE", "scale"),
    ("SET_TLIM", "GET_TLIM", "tlim"),
)
POSITION_JUMP_DEG = 2.0
"""A POSITION reading further than this (board deg) from the joint's previous accepted one is implausible and
rejected: consecutive broadcasts are 5 ms apart, and 2° in 5 ms is 400 °/s, far beyond the arm. A corrupted
payload byte above the lowest moves the reading by ≥ 19° (256 ticks × 1/encoder). A reading that stays
implausible leaves the board's position feedback stale, so the staleness watchdog stops the arm."""
CREEP_SPEED_DEG_S = 2.0
"""Below this commanded joint speed (deg/s) the POSITION_MOVE speed factor blends from r
(:func:`replan_speed_factor`) to 1 at rest: plans that end within a tick let the board's desired follow the
catch-up term at once while friction holds a creeping joint; with r there the PID integral wound up longer and
the stick-slip hunting at holds doubled (emulated arm, docs/operation.md). At these speeds the lead and ripple
that r removes are a few hundredths of a degree."""
STALL_PWM_FRACTION = 0.95
STALL_S = 0.15
STALL_DEG = 0.1
"""Stall watchdog: a joint whose PID output stays at or above ``STALL_PWM_FRACTION`` of its TLIM for ``STALL_S``
seconds while its reading moves less than ``STALL_DEG`` (board deg) is stalled — a stuck encoder (the board's PID
then drives the real joint at full PWM through its range: it never sees it arrive) or a blocked joint. Over
every scenario of tests/faults the longest healthy interval "saturated without moving 0.1°" was 39 ms."""
_FEEDBACK_BROADCASTS = ("POSITION", "PID_VAL", "STATUS", "VELOCITY")


class _BoardSlot(NamedTuple):
    """One of our boards as the frame handling sees it: its index in ``boards`` and the joint on each channel."""

    index: int
    joint0: int | None  # the joint on channel 0 (None: the channel carries no joint of ours)
    joint1: int | None


def _replan_ratio(tau: float) -> float:
    """(distance to the target / duration) / initial velocity of a minimum-jerk re-plan that, started with velocity
    c and zero acceleration, still moves at c at the normalised time ``tau`` (= period / duration)."""
    return (18.0 - 32.0 * tau + 15.0 * tau * tau) / (30.0 * (1.0 - tau) ** 2)


_TAU_MIN_DISTANCE = 0.6  # tau at which look = ratio(tau)·duration is smallest (≈ 1.46 periods); smooth branch below


#: The shortest position-streaming look-ahead, in command periods, for which the boards' re-planned minimum-jerk
#: trajectories move steadily (replan_speed_factor has no steady solution below ≈ 1.46 periods).
MIN_LOOKAHEAD_PERIODS = 1.5


def replan_speed_factor(period_s: float, lookahead_s: float) -> float:
    """The POSITION_MOVE speed per commanded joint speed that makes streamed minimum-jerk re-plans move steadily.

    The firmware re-plans a minimum-jerk trajectory from its current desired position, with the current velocity
    carried over and zero acceleration, to the target, lasting ``|target − desired| / speed``, at every
    POSITION_MOVE (facts §4). Streamed every ``period_s`` to ``q + qdot·T_look``, it moves at ``qdot`` without
    ripple only if each plan still has velocity ``qdot`` when the next one starts. That holds when the plan
    lasts ``t_f`` with ``T_look = r(period/t_f)·t_f`` (the board's desired then coincides with ``q``) and the speed
    field is ``r·|qdot|``, where ``r(τ) = (18 − 32τ + 15τ²) / (30(1 − τ)²)`` (0.6 for plans much longer than a
    period). For 10 ms and T_look = 50 ms: r = 0.620, t_f = 81 ms.

    A speed of ``|qdot|`` instead (r = 1) lets the desired run ahead until each plan ends within its own period:
    the boards then stop and restart every tick (desired velocity 0 → 1.8·qdot → 0) and the target leads the
    reference by ≈ T_look − period, which amplifies velocity changes (×2.9 at 11 Hz) into the joints' servo
    resonance (docs/operation.md).

    Args:
        period_s: the interval between POSITION_MOVE commands (s), the daemon's loop period.
        lookahead_s: ``T_look`` (s).

    Returns:
        r, dimensionless; when ``lookahead_s`` is shorter than ≈ 1.46 periods (no steady solution), the value at
        the shortest steady plan.

    Raises:
        ValueError: a non-positive or non-finite period or look-ahead.
    """
    if not (math.isfinite(period_s) and period_s > 0 and math.isfinite(lookahead_s) and lookahead_s > 0):
        raise ValueError(f"period and look-ahead must be > 0 s, not {period_s} and {lookahead_s}")
    lo = period_s / _TAU_MIN_DISTANCE  # shortest steady plan; look(t_f) = r(period/t_f)·t_f grows from here
    if _replan_ratio(_TAU_MIN_DISTANCE) * lo >= lookahead_s:
        return _replan_ratio(_TAU_MIN_DISTANCE)
    hi = max(2.0 * lo, 2.0 * lookahead_s / 0.6)
    for _ in range(60):  # bisection on t_f (s): to well below a microsecond
        mid = 0.5 * (lo + hi)
        if _replan_ratio(period_s / mid) * mid > lookahead_s:
            hi = mid
        else:
            lo = mid
    return _replan_ratio(period_s / (0.5 * (lo + hi)))


def commands_sent(generation: str) -> frozenset[str]:
    """Names of every command the driver can send to a board of ``generation`` (for coverage checks)."""
    names = {s for s, _, _ in _CONFIG_STEPS} | {g for _, g, _ in _CONFIG_STEPS}
    names |= {"GET_ERROR_STATUS", "SET_VEL_SHIFT", "SET_BCAST_POLICY", "GET_CONTROL_MODE", "POSITION_MOVE",
              "VELOCITY_MOVE"}
    if generation == "g1":
        names |= {"ENABLE_PWM_PAD", "CONTROLLER_RUN", "CONTROLLER_IDLE", "DISABLE_PWM_PAD"}
    else:
        names |= {"GET_FIRMWARE_VERSION", "SET_VEL_TIMEOUT", "SET_CONTROL_MODE", "STOP_TRAJECTORY"}
    return frozenset(names)


class BoardError(RuntimeError):
    """A board did not answer, answered wrongly or runs an unsupported firmware; the message names it."""


@dataclass(frozen=True)
class BoardInfo:
    """What fingerprinting found out about one board.

    Attributes:
        board: CAN address.
        generation: ``g1`` or ``g2``.
        board_type: discovery board type (2 = 2DC, 3 = 4DC, 4 = BLL).
        version: firmware VERSION (e.g. 0x0112: decouples the first two shoulder joints).
        build: firmware build number.
    """

    board: int
    generation: str
    board_type: int
    version: int
    build: int


class BoardState:
    """The newest state of the boards, preallocated and updated in place by :meth:`BoardDriver.poll`.

    Per joint (``robot.joints`` order): ``q`` (model angle, rad), ``qdot`` (rad/s, from VELOCITY broadcasts),
    ``ticks`` (raw encoder), ``pid`` (PID output, PWM counts, ±1333 = 100 %), ``fault`` (STATUS axis fault bits,
    facts §4; :func:`jamesd.can.status.axis_fault_names` names them), ``mode`` (G2 STATUS control mode, -1 when
    unknown).
    Per board (``boards`` order): ``last_rx`` / ``last_position`` (caller's clock at the newest frame / POSITION,
    -inf before the first), ``age_s`` / ``position_age_s`` (``now`` minus those, updated by poll),
    ``can_status`` and ``board_status`` (STATUS bytes; :func:`jamesd.can.status.is_bus_off`,
    :func:`jamesd.can.status.is_over_temperature`).
    ``frames`` / ``rejected`` count decoded and rejected frames; ``overflows`` the boards' OVERFLOW broadcasts;
    ``foreign_commands`` commands to the boards sent by another node (a second master on the bus);
    ``implausible`` POSITION readings rejected because they jumped more than :data:`POSITION_JUMP_DEG`;
    ``stalled`` per joint, latched: the stall watchdog fired (:data:`STALL_S`).
    On a generation whose STATUS is an event (``status_event_only``, G1: sent only when there is something to
    report, only byte 0 reliable) ``fault``, ``can_status`` and ``board_status`` stay 0; instead
    ``status_reports`` counts the board's STATUS frames and ``status_byte0`` keeps the newest one's byte 0 (axis 0's
    fault register as the firmware's unmasked OR).
    """

    def __init__(self, n_joints: int, boards: tuple[int, ...]) -> None:
        self.boards = boards
        self.q = np.zeros(n_joints)
        self.qdot = np.zeros(n_joints)
        self.ticks = np.zeros(n_joints, dtype=np.int64)
        self.pid = np.zeros(n_joints, dtype=np.int64)
        self.fault = np.zeros(n_joints, dtype=np.int64)
        self.mode = np.full(n_joints, -1, dtype=np.int64)
        nb = len(boards)
        self.last_rx = np.full(nb, -math.inf)
        self.last_position = np.full(nb, -math.inf)
        self.age_s = np.full(nb, math.inf)
        self.position_age_s = np.full(nb, math.inf)
        self.can_status = np.zeros(nb, dtype=np.int64)
        self.board_status = np.zeros(nb, dtype=np.int64)
        self.status_reports = np.zeros(nb, dtype=np.int64)
        self.status_byte0 = np.zeros(nb, dtype=np.int64)
        self.frames = 0
        self.rejected = 0
        self.overflows = 0
        self.foreign_commands = 0
        self.implausible = 0
        self.stalled = np.zeros(n_joints, dtype=bool)

    @property
    def any_fault(self) -> bool:
        """A board reports an axis fault, a CAN error (bus-off, overruns) or a main-loop overrun (on G1: any STATUS
        frame)."""
        return bool(self.fault.any() or self.can_status.any() or self.board_status.any()
                    or self.status_reports.any())

    @property
    def have_positions(self) -> bool:
        """Every board has sent at least one POSITION broadcast."""
        return bool(np.isfinite(self.last_position).all())


class BoardDriver:
    """James's boards on one CAN bus: bring-up, per-tick commands, feedback, stop.

    Args:
        bus: the open bus (:func:`jamesd.can.bus.open_bus`).
        robot: the robot configuration (board map, encoders, zeros, sign/offset, limits, PIDs, firmware).
        can_cfg: command mode, look-ahead, timeouts, G2 velocity watchdog.
        tables: protocol tables (default: the packaged james_mc.toml).
        clock: monotonic clock (s) for the blocking bring-up and stop only; poll/command take ``now``.

    Attributes:
        feedback: the :class:`BoardState` that :meth:`poll` updates.
        info: per-board :class:`BoardInfo` after fingerprinting.
        generation: ``g1``/``g2`` after fingerprinting.
        codec: the :class:`Codec` of the boards' generation (before fingerprinting: a G2 codec for the probe).
        mode: ``position`` or ``velocity`` after fingerprinting.
        enabled: the boards are enabled (between :meth:`enable` and :meth:`stop`).
        bad_commands: joints commanded with a non-finite value (held instead).
        lookahead_s: the effective position-streaming look-ahead T_look (s), see :meth:`set_command_period`.
    """

    def __init__(self, bus: CanBus, robot: RobotConfig, can_cfg: CanConfig, tables: ProtocolTables | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.robot = robot
        self.cfg = can_cfg
        self.tables = tables or load_tables()
        self.clock = clock
        self.boards: tuple[int, ...] = robot.boards
        joints = robot.joints
        n = len(joints)
        # per joint (lists in robot.joints order): ticks = ticks_per_rad·q + ticks_at_zero, i.e.
        # ticks = (sign·q_deg + offset + zero)·encoder
        self._ticks_per_rad = [j.sign * j.encoder * 180.0 / math.pi for j in joints]
        self._ticks_at_zero = [(j.offset + j.zero) * j.encoder for j in joints]
        self._targets = [(j.board, j.channel) for j in joints]
        # board address -> (its index in ``boards``, its joint on channel 0, on channel 1); None where the channel
        # carries no joint of ours
        joints_of: dict[int, list[int | None]] = {b: [None, None] for b in self.boards}
        for i, (board, ch) in enumerate(self._targets):
            joints_of[board][ch] = i
        self._slots = {b: _BoardSlot(k, *joints_of[b]) for k, b in enumerate(self.boards)}
        self._seen = [False] * n  # a POSITION reading was accepted for the joint
        self._jump_ticks = [POSITION_JUMP_DEG * j.encoder for j in joints]
        self._stall_pwm = [STALL_PWM_FRACTION * j.pid.tlim for j in joints]
        self._stall_ticks = [STALL_DEG * j.encoder for j in joints]
        self._sat_since: list[float | None] = [None] * n  # when the joint's PID output saturated (caller's clock)
        self._sat_ticks = [0] * n  # its reading then
        lim = [sorted((j.ticks(j.q_min), j.ticks(j.q_max))) for j in joints]
        self._min_ticks = [math.ceil(lo) for lo, _ in lim]    # rounded inward: never wider than Table I
        self._max_ticks = [math.floor(hi) for _, hi in lim]
        self.feedback = BoardState(n, self.boards)
        self.info: dict[int, BoardInfo] = {}
        self.generation = ""
        self.mode = ""
        self.enabled = False
        self.bad_commands = 0
        self.last_command_time = -math.inf
        self._speed_cap = [math.inf] * n  # POSITION_MOVE speed ceiling per joint (ticks/s), set_speed_limit()
        self.lookahead_s = can_cfg.lookahead_s  # effective T_look (s); see set_command_period
        # POSITION_MOVE speed per joint speed for the loop period (set_command_period)
        self._replan_gain = replan_speed_factor(LoopConfig().period_ms * 1e-3, can_cfg.lookahead_s)
        self._replies: dict[tuple[int, int], Reply] = {}
        self._probe = Codec("g2", robot.pc_address, boards=self.boards, tables=self.tables)
        self.codec = self._probe
        self._vel_per_s = self.codec.gen.velocity_broadcast_per_s  # VELOCITY broadcast unit -> ticks/s
        # VELOCITY_MOVE acceleration per joint (wire units; the same units in every generation)
        self._acc_wire = [self.codec.velocity_move_accel(j.encoder * can_cfg.accel_deg_s2, robot.vel_shift)
                          for j in joints]
        # what _handle does with each decoded type (after counting it and the board's last_rx)
        self._takes: dict[type, Callable[[Any, _BoardSlot, float], None]] = {
            PositionBroadcast: self._take_positions, VelocityBroadcast: self._take_velocities,
            StatusBroadcast: self._take_status, PidBroadcast: self._take_pid, Reply: self._take_reply,
            RawBroadcast: self._take_raw}

    # ---------------------------------------------------------------------------------------------------------
    # bring-up

    def bring_up(self) -> dict[int, BoardInfo]:
        """Fingerprint, configure and enable every board (blocking).

        Raises:
            BoardError: a step failed; joints already enabled have been stopped again (idle, PWM off).
        """
        try:
            info = self.fingerprint()
            self.configure()
            self.enable()
        except BoardError:
            with contextlib.suppress(BoardError):  # the original error says more than a failed stop
                self.stop()
            raise
        return info

    def fingerprint(self) -> dict[int, BoardInfo]:
        """Identify each board's firmware generation with bootloader discovery, before anything is enabled.

        Raises:
            BoardError: a board is silent, runs G0 or an unknown firmware, is not what ``robot.firmware`` says,
                or the boards disagree.
        """
        for b in self.boards:
            reply = self._discover(b)
            if reply.is_g0:
                raise BoardError(f"board {b} runs G0 firmware (controllerRm1, VERSION 0x{reply.version:04X}, "
                                 "4-byte discovery reply): jamesd drives only G1 (controller2Dc) and G2 (MC4)")
            gen = self._probe_generation(b)
            if gen == "g1" and self.tables.board_types.get(reply.board_type) != "2DC":
                raise BoardError(f"board {b} is a G1 board of type {reply.board_type} "
                                 f"({self.tables.board_types.get(reply.board_type, 'unknown')}), not 2DC: jamesd's "
                                 "G1 tables are controller2Dc's (e.g. SET_VEL_SHIFT length 2)")
            if self.robot.firmware != "auto" and gen != self.robot.firmware:
                raise BoardError(f"board {b} runs {gen} firmware but robot.firmware = {self.robot.firmware!r}")
            self.info[b] = BoardInfo(b, gen, reply.board_type, reply.version, reply.build)
        gens = {i.generation for i in self.info.values()}
        if len(gens) != 1:
            raise BoardError("the boards run different firmware generations: "
                             + ", ".join(f"board {i.board} {i.generation}" for i in self.info.values()))
        self._set_generation(gens.pop())
        return dict(self.info)

    def _discover(self, board: int) -> DiscoveryReply:
        for _ in range(self.cfg.bringup_retries):
            self._send(self._probe.discovery(board))
            got = self._wait(lambda m: isinstance(m, DiscoveryReply) and m.board == board, self.cfg.reply_timeout_s)
            if got is not None:
                assert isinstance(got, DiscoveryReply)
                return got
        raise BoardError(f"board {board} did not answer bootloader discovery (class 7, 0xFF) in "
                         f"{self.cfg.bringup_retries} x {self.cfg.reply_timeout_s * 1e3:.0f} ms: is it powered, on "
                         f"this bus ({self.bus.channel_name}) and at address {board}?")

    def _probe_generation(self, board: int) -> str:
        """G2 answers GET_FIRMWARE_VERSION (and records the protocol acknowledgement it needs); G1 ignores it."""
        g2 = self.tables.generation("g2")
        assert g2.can_protocol is not None
        major, minor = g2.can_protocol
        self._send(self._probe.encode("GET_FIRMWARE_VERSION", board, 0, major, minor))
        spec = g2.command("GET_FIRMWARE_VERSION")
        got = self._wait_reply(board, spec.code, self.cfg.reply_timeout_s)
        if got is None:
            return "g1"
        if not got.value("ack"):
            raise BoardError(f"board {board} (G2) speaks CAN protocol {got.value('protocol_major')}."
                             f"{got.value('protocol_minor')} and does not acknowledge jamesd's {major}.{minor}")
        return "g2"

    def _set_generation(self, gen: str) -> None:
        self.generation = gen
        self.codec = Codec(gen, self.robot.pc_address, boards=self.boards, tables=self.tables)
        g = self.codec.gen
        mode = self.cfg.command_mode
        if mode == "auto":
            mode = "velocity" if g.velocity_watchdog else "position"
        if mode == "velocity" and not g.velocity_watchdog:
            raise BoardError(f"can.command_mode = velocity refused: {gen} firmware ({g.firmware}) has no velocity "
                             "watchdog, a dead daemon would leave the arm moving (docs/safety.md); use position")
        if gen == "g2" and not 1 <= self.cfg.vel_timeout_ms <= 255:
            raise BoardError(f"can.vel_timeout_ms = {self.cfg.vel_timeout_ms}: G2 stores SET_VEL_TIMEOUT in a byte, "
                             "use 1..255 ms")
        self.mode = mode
        self._vel_per_s = g.velocity_broadcast_per_s

    def configure(self) -> None:
        """Limits, PID, velocity shift (and G2 watchdog) per joint, each read back; then the broadcast mask."""
        self._need_generation()
        before = {i: self._get(i, "GET_ERROR_STATUS").value("error") for i in range(len(self._targets))}
        for i, j in enumerate(self.robot.joints):
            board, ch = self._targets[i]
            values = {"min_ticks": self._min_ticks[i], "max_ticks": self._max_ticks[i], "kp": j.pid.kp,
                      "kd": j.pid.kd, "ki": j.pid.ki, "ilim": j.pid.ilim, "offset": j.pid.offset,
                      "scale": j.pid.scale, "tlim": j.pid.tlim}
            for setter, _, key in _CONFIG_STEPS:
                self._send(self.codec.encode(setter, board, ch, values[key]))
            self._send(self.codec.encode("SET_VEL_SHIFT", board, ch, self.robot.vel_shift))
            if self.generation == "g2":
                self._send(self.codec.encode("SET_VEL_TIMEOUT", board, ch, self.cfg.vel_timeout_ms))
            for _, getter, key in _CONFIG_STEPS:
                got = self._get(i, getter).values[0]
                if got != values[key]:
                    raise BoardError(f"board {board} channel {ch} ({j.name}): {getter} reads {got}, "
                                     f"{values[key]} was sent")
            err = self._get(i, "GET_ERROR_STATUS").value("error")
            if err and err != before[i]:
                name = next((k for k, v in self.tables.error_codes.items() if v == err), str(err))
                raise BoardError(f"board {board} channel {ch} ({j.name}) reports error {name} after "
                                 "configuration (FORMAT = a frame length it does not accept: firmware mismatch?)")
        mask = self.codec.gen.mask(*_FEEDBACK_BROADCASTS)
        for b in self.boards:
            self._send(self.codec.encode("SET_BCAST_POLICY", b, 0, mask))
        self._await_positions()

    def _await_positions(self) -> None:
        fb = self.feedback
        fb.last_position[:] = -math.inf
        timeout = max(self.cfg.reply_timeout_s, 20 * self.codec.gen.broadcast_period_ms * 1e-3)
        self._wait(lambda m: fb.have_positions, timeout)
        silent = [b for b, t in zip(self.boards, fb.last_position, strict=True) if not math.isfinite(t)]
        if silent:
            raise BoardError(f"board(s) {', '.join(map(str, silent))} send no POSITION broadcast within "
                             f"{timeout * 1e3:.0f} ms of SET_BCAST_POLICY")

    def enable(self) -> None:
        """Enable every joint holding its current position; GET_CONTROL_MODE checks it."""
        self._need_generation()
        modes = self.codec.gen.control_modes
        want = modes["POSITION"] if self.generation == "g1" or self.mode == "position" else modes["VELOCITY"]
        for i, (board, ch) in enumerate(self._targets):
            if self.generation == "g1":
                self._send(self.codec.encode("ENABLE_PWM_PAD", board, ch))
                self._send(self.codec.encode("CONTROLLER_RUN", board, ch))
            else:
                self._send(self.codec.encode("SET_CONTROL_MODE", board, ch, want))
            self.enabled = True  # from the first frame on: stop() must undo a partial enable
            got = self._get(i, "GET_CONTROL_MODE").value("mode")
            if got != want:
                hint = (" (G2 hwFault: PIDs not all set, joint not calibrated or protocol not acknowledged)"
                        if self.generation == "g2" and got == modes.get("HW_FAULT") else "")
                raise BoardError(f"board {board} channel {ch} ({self.robot.joints[i].name}): control mode "
                                 f"{self.codec.gen.mode_name(got)} after enabling, expected "
                                 f"{self.codec.gen.mode_name(want)}{hint}")

    # ---------------------------------------------------------------------------------------------------------
    # per tick

    def poll(self, now: float) -> BoardState:
        """Drain every received frame (non-blocking) into :attr:`feedback`; ages are relative to ``now`` (s).

        Each frame is decoded by :meth:`Codec.decode` and taken in by :meth:`_handle` (feedback broadcasts,
        replies, OVERFLOW; rejected and foreign frames counted). Then the ages and the stall watchdog.
        """
        recv = self.bus.recv
        while (msg := recv(0.0)) is not None:
            self._handle(msg, now)
        fb = self.feedback
        np.subtract(now, fb.last_rx, out=fb.age_s)
        np.subtract(now, fb.last_position, out=fb.position_age_s)
        if self.enabled:
            self._watch_stall(now)
        return fb

    def _watch_stall(self, now: float) -> None:
        """The stall watchdog (:data:`STALL_S`); sets ``feedback.stalled`` (latched)."""
        fb = self.feedback
        since = self._sat_since
        for i, (pid, ticks) in enumerate(zip(fb.pid.tolist(), fb.ticks.tolist(), strict=True)):
            if abs(pid) < self._stall_pwm[i]:  # not saturated
                since[i] = None
            elif since[i] is None or abs(ticks - self._sat_ticks[i]) > self._stall_ticks[i]:  # (re)starts here
                since[i] = now
                self._sat_ticks[i] = ticks
            elif now - since[i] >= STALL_S:  # saturated that long without moving
                fb.stalled[i] = True

    def command(self, qdot: np.ndarray, q: np.ndarray, now: float) -> int:
        """Send each joint's command: ``q`` (model rad) and ``qdot`` (rad/s), already limited by the safety layer.

        Position streaming: POSITION_MOVE to ``q + qdot·T_look`` (clamped to Table I) at
        ``r·max(|qdot|, |target − measured|/T_look)`` (capped by :meth:`set_speed_limit`; ``r`` from
        :func:`replan_speed_factor` for the period of :meth:`set_command_period`, blended to 1 below
        :data:`CREEP_SPEED_DEG_S`); velocity mode: VELOCITY_MOVE ``qdot``. A non-finite joint value holds that joint
        at its measured position (counted in :attr:`bad_commands`). Returns the number of frames the bus accepted.
        """
        if not self.enabled:
            return 0
        q_rad = np.asarray(q, dtype=float).tolist()
        qdot_rad_s = np.asarray(qdot, dtype=float).tolist()
        for i in range(len(q_rad)):
            if not (math.isfinite(q_rad[i]) and math.isfinite(qdot_rad_s[i])):
                self.bad_commands += 1
                q_rad[i] = (int(self.feedback.ticks[i]) - self._ticks_at_zero[i]) / self._ticks_per_rad[i]
                qdot_rad_s[i] = 0.0
        if self.mode == "position":
            frames = self._position_moves(q_rad, qdot_rad_s)
        else:
            frames = self._velocity_moves(qdot_rad_s)
        sent = 0
        for msg in frames:
            sent += self.bus.send(msg)
        self.last_command_time = now
        return sent

    def _position_moves(self, q: list[float], qdot: list[float]) -> list[can.Message]:
        """POSITION_MOVE per joint for finite ``q`` (rad) and ``qdot`` (rad/s)."""
        look = self.lookahead_s
        ticks = self.feedback.ticks.tolist()
        targets, speeds = [], []
        for i in range(len(q)):
            a = self._ticks_per_rad[i]
            target = a * (q[i] + qdot[i] * look) + self._ticks_at_zero[i]
            # clamped to Table I; a NaN (impossible for finite q and qdot) fails the comparison and takes the minimum
            target = min(target, self._max_ticks[i]) if target >= self._min_ticks[i] else self._min_ticks[i]
            targets.append(target)
            speeds.append(max(abs(qdot[i] * a), abs(target - ticks[i]) / look))  # ticks/s
        speeds = self._cap_speeds(speeds)
        codec = self.codec
        return [codec.position_move(board, ch, target, codec.position_move_speed(speed * self._replan_factor(v)))
                for (board, ch), target, speed, v in zip(self._targets, targets, speeds, qdot, strict=True)]

    def _cap_speeds(self, speeds: list[float]) -> list[float]:
        """The POSITION_MOVE speeds (ticks/s, per joint) within :meth:`set_speed_limit`, scaled together: when one
        joint's speed is above its cap, every joint's is multiplied by the same factor (the smallest cap/speed), so
        that the joints keep moving in proportion and the hand stays on the planned path (issue 14); capping each
        joint on its own would slow only that one and bend the path."""
        scale = 1.0
        for speed, cap in zip(speeds, self._speed_cap, strict=True):
            if speed > cap:
                scale = min(scale, cap / speed)
        return speeds if scale == 1.0 else [speed * scale for speed in speeds]

    def _replan_factor(self, qdot: float) -> float:
        """POSITION_MOVE speed per joint speed: ``r`` (:func:`replan_speed_factor`) from :data:`CREEP_SPEED_DEG_S`
        on, blended linearly to 1 at rest (``qdot`` in rad/s)."""
        creep = abs(qdot) / math.radians(CREEP_SPEED_DEG_S)
        gain = self._replan_gain
        return gain if creep >= 1.0 else gain + (1.0 - gain) * (1.0 - creep)

    def _velocity_moves(self, qdot: list[float]) -> list[can.Message]:
        """VELOCITY_MOVE per joint for finite ``qdot`` (rad/s)."""
        codec, shift = self.codec, self.robot.vel_shift
        return [codec.velocity_move(board, ch, codec.velocity_move_velocity(v * a, shift), acc)
                for (board, ch), v, a, acc in zip(self._targets, qdot, self._ticks_per_rad, self._acc_wire,
                                                   strict=True)]

    def set_speed_limit(self, qd_max_rad_s: float) -> None:
        """Never send a POSITION_MOVE speed above ``qd_max_rad_s`` (rad/s, e.g. the safety saturation) on any joint.

        Without it the catch-up term ``|target − measured|/T_look`` can exceed the saturation when the arm lags.
        The limit is on the joint speed the streamed trajectories move at (the field is ``r`` times it).
        """
        self._speed_cap = [abs(qd_max_rad_s * a) for a in self._ticks_per_rad]

    def set_command_period(self, period_s: float) -> None:
        """The interval between :meth:`command` calls (s, the loop period; default ``LoopConfig.period_ms``).

        Sets the POSITION_MOVE speed factor ``r`` (:func:`replan_speed_factor`) and the effective look-ahead
        :attr:`lookahead_s` = max(``can.lookahead_s``, :data:`MIN_LOOKAHEAD_PERIODS` periods): below ≈ 1.46 periods
        the boards' re-planned minimum-jerk moves have no steady solution (stop-and-go), so a short configured
        look-ahead (the 20 ms default, chosen for the SIGKILL travel at 10 ms) is lengthened at long periods.
        Raises ValueError if not > 0.
        """
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"the command period must be > 0 s, not {period_s}")
        self.lookahead_s = max(self.cfg.lookahead_s, MIN_LOOKAHEAD_PERIODS * period_s)
        self._replan_gain = replan_speed_factor(period_s, self.lookahead_s)

    def halt(self) -> None:
        """Zero velocity on every joint, staying enabled (G1 VELOCITY_MOVE 0, G2 STOP_TRAJECTORY)."""
        if not self.enabled:
            return
        for i, (board, ch) in enumerate(self._targets):
            if self.generation == "g1":
                self._send(self.codec.velocity_move(board, ch, 0, self._acc_wire[i]))
            else:
                self._send(self.codec.encode("STOP_TRAJECTORY", board, ch))

    def stop(self) -> None:
        """Zero velocity, let it settle (``can.stop_settle_s``), then idle and PWM off on every joint (a stalled
        joint first, before the zero-velocity command)."""
        if not self.enabled:
            return
        for i in np.flatnonzero(self.feedback.stalled):  # a stalled joint's PID would keep pushing: PWM off now
            self._idle(*self._targets[i])
        self.halt()
        self._wait(lambda m: False, self.cfg.stop_settle_s)
        for board, ch in self._targets:
            self._idle(board, ch)
        self.enabled = False

    def _idle(self, board: int, ch: int) -> None:
        """Idle one joint with its PWM off (G1 CONTROLLER_IDLE + DISABLE_PWM_PAD, G2 SET_CONTROL_MODE idle)."""
        if self.generation == "g1":
            self._send(self.codec.encode("CONTROLLER_IDLE", board, ch))
            self._send(self.codec.encode("DISABLE_PWM_PAD", board, ch))
        else:  # G2: DISABLE_PWM_PAD is obsolete; SET_CONTROL_MODE idle turns the PWM off
            self._send(self.codec.encode("SET_CONTROL_MODE", board, ch, self.codec.gen.control_modes["IDLE"]))

    def close(self) -> None:
        """Stop if enabled, then broadcast mask 0 (``robot.position_source_boards`` keep POSITION). Idempotent."""
        self.stop()
        if not self.generation:
            return
        for b in self.boards:
            keep = self.codec.gen.mask("POSITION") if b in self.robot.position_source_boards else 0
            self._send(self.codec.encode("SET_BCAST_POLICY", b, 0, keep))
        self.generation = ""

    # ---------------------------------------------------------------------------------------------------------
    # requests

    def request(self, name: str, joint: int, *values: int, timeout: float | None = None) -> Reply:
        """Send GET-type command ``name`` to joint ``joint``'s board channel and wait for its reply (blocking).

        Raises:
            BoardError: no reply within ``timeout`` (default ``can.reply_timeout_s``) x ``can.bringup_retries``.
        """
        self._need_generation()
        return self._get(joint, name, *values, timeout=timeout)

    def _get(self, joint: int, name: str, *values: int, timeout: float | None = None) -> Reply:
        board, ch = self._targets[joint]
        spec = self.codec.gen.command(name)
        data0 = spec.code | (self.tables.axis_bit if ch else 0)
        t = self.cfg.reply_timeout_s if timeout is None else timeout
        for _ in range(self.cfg.bringup_retries):
            self._replies.pop((board, data0), None)
            self._send(self.codec.encode(name, board, ch, *values))
            got = self._wait_reply(board, data0, t)
            if got is not None:
                return got
        raise BoardError(f"board {board} channel {ch} ({self.robot.joints[joint].name}) did not answer {name} in "
                         f"{self.cfg.bringup_retries} x {t * 1e3:.0f} ms")

    def _wait_reply(self, board: int, data0: int, timeout: float) -> Reply | None:
        key = (board, data0)
        self._wait(lambda m: key in self._replies, timeout)
        return self._replies.pop(key, None)

    def _wait(self, done: Callable[[object], bool], timeout: float) -> object | None:
        """Receive and handle frames until ``done(decoded)`` or ``timeout`` s; returns the frame that did it."""
        deadline = self.clock() + timeout
        while True:
            remaining = deadline - self.clock()
            if remaining <= 0:
                return None
            msg = self.bus.recv(remaining)
            if msg is None:
                continue
            decoded = self._handle(msg, self.clock())
            if done(decoded):
                return decoded

    def _send(self, msg: can.Message) -> None:
        if not self.bus.send(msg, timeout=self.cfg.reply_timeout_s):
            raise BoardError(f"the CAN interface refused a frame ({self.bus.last_error}): bus-off or disconnected?")

    def _need_generation(self) -> None:
        if not self.generation:
            raise BoardError("fingerprint() must run first: the boards' firmware generation is unknown")

    # ---------------------------------------------------------------------------------------------------------
    # frame handling

    def _handle(self, msg: can.Message, now: float) -> object:
        """Decode ``msg`` with the codec and take it into :attr:`feedback` (or keep a reply); returns the decoded."""
        m = self.codec.decode(msg)
        fb = self.feedback
        tm = type(m)
        if tm is Rejected:
            fb.rejected += 1
            return m
        fb.frames += 1
        if tm is Command or tm is BootloaderRequest:  # a frame *to* a board: another master on the bus
            fb.foreign_commands += 1
            return m
        slot = self._slots.get(m[0])  # every other decoded type starts with the sending board
        if slot is None:  # (the codec decodes only our boards' frames)
            return m
        fb.last_rx[slot.index] = now
        take = self._takes.get(tm)
        if take is not None:
            take(m, slot, now)
        return m

    def _take_positions(self, m: PositionBroadcast, slot: _BoardSlot, now: float) -> None:
        """POSITION: both channels' readings; fresh position feedback only if no reading of ours is implausible."""
        ok0 = slot.joint0 is None or self._take_position(slot.joint0, m.ticks0)
        ok1 = slot.joint1 is None or self._take_position(slot.joint1, m.ticks1)
        if ok0 and ok1:
            self.feedback.last_position[slot.index] = now

    def _take_position(self, i: int, ticks: int) -> bool:
        """Take joint ``i``'s POSITION reading ``ticks``; False (counted in ``implausible``) when it jumps more than
        :data:`POSITION_JUMP_DEG` from the joint's previous accepted reading."""
        fb = self.feedback
        if self._seen[i] and abs(ticks - int(fb.ticks[i])) > self._jump_ticks[i]:
            fb.implausible += 1
            return False
        self._seen[i] = True
        fb.ticks[i] = ticks
        fb.q[i] = (ticks - self._ticks_at_zero[i]) / self._ticks_per_rad[i]
        return True

    def _take_velocities(self, m: VelocityBroadcast, slot: _BoardSlot, now: float) -> None:
        """VELOCITY: joint velocities (rad/s) from the speeds (wire units, ``velocity_broadcast_per_s`` ticks/s)."""
        qdot = self.feedback.qdot
        if (j := slot.joint0) is not None:
            qdot[j] = m.speed0 * self._vel_per_s / self._ticks_per_rad[j]
        if (j := slot.joint1) is not None:
            qdot[j] = m.speed1 * self._vel_per_s / self._ticks_per_rad[j]

    def _take_status(self, m: StatusBroadcast, slot: _BoardSlot, now: float) -> None:
        """STATUS: the axes' fault bits (and G2 modes) of our joints, the board's CAN and board bytes; on a
        generation whose STATUS is an event, only that it came and its byte 0 (the other bytes may be stale)."""
        fb = self.feedback
        bi = slot.index
        if self.codec.gen.status_event_only:
            fb.status_reports[bi] += 1
            fb.status_byte0[bi] = m.fault0
            return
        fb.can_status[bi] = m.can_status
        fb.board_status[bi] = m.board_status
        if (j := slot.joint0) is not None:
            fb.fault[j] = m.fault0
            fb.mode[j] = -1 if m.mode0 is None else m.mode0
        if (j := slot.joint1) is not None:
            fb.fault[j] = m.fault1
            fb.mode[j] = -1 if m.mode1 is None else m.mode1

    def _take_pid(self, m: PidBroadcast, slot: _BoardSlot, now: float) -> None:
        """PID_VAL: the PID outputs (PWM counts) of our joints."""
        pid = self.feedback.pid
        if (j := slot.joint0) is not None:
            pid[j] = m.pid0
        if (j := slot.joint1) is not None:
            pid[j] = m.pid1

    def _take_reply(self, m: Reply, slot: _BoardSlot, now: float) -> None:
        """A reply, kept for the request that waits for it (matched by board and data[0])."""
        self._replies[(m.board, m.data0)] = m

    def _take_raw(self, m: RawBroadcast, slot: _BoardSlot, now: float) -> None:
        """OVERFLOW is counted (the board lost CAN frames); PRINT text is not used."""
        if m.name == "OVERFLOW":
            self.feedback.overflows += 1
