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
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can
import numpy as np

from jamesd.can.bus import CanBus
from jamesd.can.protocol import (
    I16_MAX,
    I16_MIN,
    I32_MAX,
    I32_MIN,
    BootloaderRequest,
    Codec,
    Command,
    DiscoveryReply,
    PidBroadcast,
    PositionBroadcast,
    Rejected,
    Reply,
    StatusBroadcast,
    VelocityBroadcast,
    velocity_move_accel,
)
from jamesd.can.tables import ProtocolTables, load_tables
from jamesd.config import CanConfig, LoopConfig, RobotConfig

__all__ = ["BoardDriver", "BoardError", "BoardInfo", "Feedback", "commands_sent", "replan_speed_factor"]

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
_INV_CREEP_RAD_S = 1.0 / math.radians(CREEP_SPEED_DEG_S)
STALL_PWM_FRACTION = 0.95
STALL_S = 0.15
STALL_DEG = 0.1
"""Stall watchdog: a joint whose PID output stays at or above ``STALL_PWM_FRACTION`` of its TLIM for ``STALL_S``
seconds while its reading moves less than ``STALL_DEG`` (board deg) is stalled — a stuck encoder (the board's PID
then drives the real joint at full PWM through its range: it never sees it arrive) or a blocked joint. Over
every scenario of tests/faults the longest healthy interval "saturated without moving 0.1°" was 39 ms."""
_FEEDBACK_BROADCASTS = ("POSITION", "PID_VAL", "STATUS", "VELOCITY")
_G1_BOARD_TYPE_2DC = 2
# kinds of the per-identifier fast path of BoardDriver.poll (one per feedback broadcast; STATUS with G2's modes)
_FAST_POSITION, _FAST_VELOCITY, _FAST_PID, _FAST_STATUS, _FAST_STATUS_MODES = range(5)
# the payload fields the fast path reads, by position (the codec's general decoder reads the same positions)
_FAST_FIELDS = {
    _FAST_POSITION: ("POSITION", ("position0", "position1")),
    _FAST_VELOCITY: ("VELOCITY", ("speed0", "speed1")),
    _FAST_PID: ("PID_VAL", ("pid0", "pid1")),
    _FAST_STATUS: ("STATUS", ("fault0", "reserved1", "fault1", "reserved3", "can_status", "board_status")),
    _FAST_STATUS_MODES: ("STATUS", ("fault0", "mode0", "fault1", "mode1", "can_status", "board_status")),
}


def _floats(x: np.ndarray | Sequence[float]) -> list[float]:
    """``x`` as a list of Python numbers: one ``tolist`` call, then scalar math on 4 joints beats numpy calls."""
    return x.tolist() if type(x) is np.ndarray else [float(v) for v in x]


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


class Feedback:
    """The newest state of the boards, preallocated and updated in place by :meth:`BoardDriver.poll`.

    Per joint (daemon order q0..q3): ``q`` (model angle, rad), ``qdot`` (rad/s, from VELOCITY broadcasts),
    ``ticks`` (raw encoder), ``pid`` (PID output, PWM counts, ±1333 = 100 %), ``fault`` (STATUS axis fault bits,
    facts §4), ``mode`` (G2 STATUS control mode, -1 when unknown).
    Per board (``boards`` order): ``last_rx`` / ``last_position`` (caller's clock at the newest frame / POSITION,
    -inf before the first), ``age_s`` / ``position_age_s`` (``now`` minus those, updated by poll),
    ``can_status`` and ``board_status`` (STATUS bytes).
    ``frames`` / ``rejected`` count decoded and rejected frames; ``overflows`` the boards' OVERFLOW broadcasts;
    ``foreign_commands`` commands to the boards sent by another node (a second master on the bus);
    ``implausible`` POSITION readings rejected because they jumped more than :data:`POSITION_JUMP_DEG`;
    ``stalled`` per joint, latched: the stall watchdog fired (:data:`STALL_S`).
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
        self.frames = 0
        self.rejected = 0
        self.overflows = 0
        self.foreign_commands = 0
        self.implausible = 0
        self.stalled = np.zeros(n_joints, dtype=bool)

    @property
    def any_fault(self) -> bool:
        """A board reports an axis fault, a CAN error (bus-off, overruns) or a main-loop overrun."""
        return bool(self.fault.any() or self.can_status.any() or self.board_status.any())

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
        feedback: the :class:`Feedback` that :meth:`poll` updates.
        info: per-board :class:`BoardInfo` after fingerprinting.
        generation: ``g1``/``g2`` after fingerprinting.
        mode: ``position`` or ``velocity`` after fingerprinting.
        enabled: the boards are enabled (between :meth:`enable` and :meth:`stop`).
        bad_commands: joints commanded with a non-finite value (held instead).
    """

    def __init__(self, bus: CanBus, robot: RobotConfig, can_cfg: CanConfig, tables: ProtocolTables | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.robot = robot
        self.cfg = can_cfg
        self.tables = tables or load_tables()
        self.clock = clock
        self.boards: tuple[int, ...] = robot.boards
        self._board_index = {b: i for i, b in enumerate(self.boards)}
        n = len(robot.joints)
        # per joint: ticks = a * q_rad + b  (ticks = (sign*q_deg + offset + zero) * encoder)
        self._a = [j.sign * j.encoder * 180.0 / math.pi for j in robot.joints]   # Python floats: hot path
        self._b = [(j.offset + j.zero) * j.encoder for j in robot.joints]
        self._measured = [0] * n   # newest POSITION ticks per joint (mirror of feedback.ticks)
        self._seen = [False] * n   # a POSITION reading was accepted for the joint
        self._jump_ticks = [POSITION_JUMP_DEG * j.encoder for j in robot.joints]
        self._stall_pwm = [STALL_PWM_FRACTION * j.pid.tlim for j in robot.joints]
        self._stall_ticks = [STALL_DEG * j.encoder for j in robot.joints]
        self._sat_since: list[float | None] = [None] * n  # when the joint's PID output saturated (caller's clock)
        self._sat_ticks = [0] * n  # its reading then
        self._enc = np.array([j.encoder for j in robot.joints])
        self._joint_at: dict[tuple[int, int], int] = {(j.board, j.channel): i for i, j in enumerate(robot.joints)}
        lim = [sorted((j.ticks(j.q_min), j.ticks(j.q_max))) for j in robot.joints]
        self._min_ticks = [math.ceil(lo) for lo, _ in lim]    # rounded inward: never wider than Table I
        self._max_ticks = [math.floor(hi) for _, hi in lim]
        self._targets = [(j.board, j.channel) for j in robot.joints]
        self.feedback = Feedback(n, self.boards)
        fb = self.feedback
        # element stores through a memoryview cost half a numpy __setitem__ and write the same memory (hot path)
        self._q_mv, self._qdot_mv, self._ticks_mv = memoryview(fb.q), memoryview(fb.qdot), memoryview(fb.ticks)
        self._pid_mv, self._fault_mv, self._mode_mv = memoryview(fb.pid), memoryview(fb.fault), memoryview(fb.mode)
        self._rx_mv, self._position_mv = memoryview(fb.last_rx), memoryview(fb.last_position)
        self._age_mv, self._position_age_mv = memoryview(fb.age_s), memoryview(fb.position_age_s)
        self._can_status_mv, self._board_status_mv = memoryview(fb.can_status), memoryview(fb.board_status)
        # POSITION_MOVE targets are clamped to these (Table I, inside int32: the boards' position field); floats:
        # a float compares with a float twice as fast as with an int, and integral floats round to the same ticks
        self._cmd_lo = [float(min(max(x, I32_MIN), I32_MAX)) for x in self._min_ticks]
        self._cmd_hi = [float(min(max(x, I32_MIN), I32_MAX)) for x in self._max_ticks]
        self.info: dict[int, BoardInfo] = {}
        self.generation = ""
        self.mode = ""
        self.enabled = False
        self.bad_commands = 0
        self.last_command_time = -math.inf
        self._speed_cap = [math.inf] * n  # POSITION_MOVE speed ceiling per joint (ticks/s), set_speed_limit()
        # POSITION_MOVE speed per joint speed for the loop period (set_command_period)
        self.lookahead_s = can_cfg.lookahead_s  # effective T_look (s); see set_command_period
        self._replan_gain = replan_speed_factor(LoopConfig().period_ms * 1e-3, can_cfg.lookahead_s)
        self._replies: dict[tuple[int, int], Reply] = {}
        self._vel_per_s = 1000.0
        self._acc_ticks = self._enc * can_cfg.accel_deg_s2
        self._acc_wire = [velocity_move_accel(float(x), robot.vel_shift) for x in self._acc_ticks]
        self._vel_wire_per_tick_s = (1 << robot.vel_shift) / 1000.0  # VELOCITY_MOVE units per tick/s
        self._probe = Codec("g2", robot.pc_address, boards=self.boards, tables=self.tables)
        self.codec = self._probe

    @property
    def codec(self) -> Codec:
        """The codec of the boards' generation (before fingerprinting: the G2 probe codec)."""
        return self._codec

    @codec.setter
    def codec(self, codec: Codec) -> None:
        self._codec = codec
        self._build_fast_paths(codec)

    def _build_fast_paths(self, codec: Codec) -> None:
        """The per-tick tables of ``codec``: feedback handlers by identifier and preallocated command frames.

        ``_fast`` maps the identifier of each feedback broadcast of a board whose two channels are joints to
        (kind, payload length, unpack, board index, joint of channel 0, joint of channel 1). ``_pos_frames`` /
        ``_vel_frames`` hold one POSITION_MOVE / VELOCITY_MOVE frame per joint whose payload :meth:`command`
        rewrites in place: python-can's interfaces copy or serialise a frame inside ``send`` (virtual deep-copies
        it, SocketCAN and udp_multicast pack it into bytes) and the recording writes it before ``send`` returns.
        """
        gen = codec.gen
        fast: dict[int, tuple[int, int, Callable[[bytes | bytearray], tuple[int, ...]], int, int, int]] = {}
        for bi, board in enumerate(self.boards):
            i0, i1 = self._joint_at.get((board, 0)), self._joint_at.get((board, 1))
            if i0 is None or i1 is None:
                continue  # a board with one joint: its frames take the general path
            for kind, (name, fields) in _FAST_FIELDS.items():
                spec = gen.broadcasts.get(name)
                if spec is None or spec.variable_length or spec.payload.fields[:len(fields)] != fields:
                    continue
                if name == "STATUS" and (len(spec.payload.fields) == 8) != (kind == _FAST_STATUS_MODES):
                    continue  # the general decoder tells G2's STATUS (with modes) by its 8 fields
                fast[codec.broadcast_id(board, name)] = (kind, spec.length, spec.payload.struct.unpack, bi, i0, i1)
        self._fast = fast
        self._pos_frames = [codec.position_move(board, ch, 0.0, 1) for board, ch in self._targets]
        self._vel_frames = [codec.velocity_move(board, ch, 0, 1) for board, ch in self._targets]
        self._pack_position_move = codec.position_move_payload.pack_into
        self._pack_velocity_move = codec.velocity_move_payload.pack_into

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
            if gen == "g1" and reply.board_type != _G1_BOARD_TYPE_2DC:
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

    def poll(self, now: float) -> Feedback:
        """Drain every received frame (non-blocking) into :attr:`feedback`; ages are relative to ``now`` (s).

        The feedback broadcasts of our boards (the ~12 frames of a tick) take a fast path: one dict lookup by
        identifier, the codec's checks (data frame, standard identifier, exact length), one unpack, and the same
        updates and counters as :meth:`_handle`. Every other frame (replies, bootloader, OVERFLOW, foreign or
        malformed frames) goes through the codec's general decoder and :meth:`_handle`.
        """
        recv = self.bus.recv
        fast = self._fast
        take = self._take_position
        rx = self._rx_mv
        n = 0  # frames decoded by the fast path (counted once, below)
        while (msg := recv(0.0)) is not None:
            entry = fast.get(msg.arbitration_id)
            data = msg.data
            if (entry is None or len(data) != entry[1] or msg.is_extended_id or msg.is_remote_frame
                    or msg.is_error_frame):
                self._handle(msg, now)
                continue
            kind, _, unpack, bi, i0, i1 = entry
            v = unpack(data)
            n += 1
            rx[bi] = now
            if kind == _FAST_POSITION:
                ok0 = take(i0, v[0])
                if take(i1, v[1]) and ok0:  # an implausible reading does not count as fresh feedback
                    self._position_mv[bi] = now
            elif kind == _FAST_VELOCITY:
                qdot, vel, a = self._qdot_mv, self._vel_per_s, self._a
                qdot[i0] = v[0] * vel / a[i0]
                qdot[i1] = v[1] * vel / a[i1]
            elif kind == _FAST_PID:
                pid = self._pid_mv
                pid[i0] = v[0]
                pid[i1] = v[1]
            else:  # STATUS: fault0 (mode0) fault1 (mode1) can board
                fault, mode = self._fault_mv, self._mode_mv
                fault[i0] = v[0]
                fault[i1] = v[2]
                mode[i0] = v[1] if kind == _FAST_STATUS_MODES else -1
                mode[i1] = v[3] if kind == _FAST_STATUS_MODES else -1
                self._can_status_mv[bi] = v[4]
                self._board_status_mv[bi] = v[5]
        fb = self.feedback
        if n:
            fb.frames += n
            self._codec.decoded += n
        age, position_age, last_position = self._age_mv, self._position_age_mv, self._position_mv
        for k in range(len(age)):  # two boards: scalar stores beat two numpy calls
            age[k] = now - rx[k]
            position_age[k] = now - last_position[k]
        if self.enabled:
            self._watch_stall(now)
        return fb

    def _watch_stall(self, now: float) -> None:
        """The stall watchdog (:data:`STALL_S`); sets ``feedback.stalled`` (latched)."""
        pid = self._pid_mv
        measured, since = self._measured, self._sat_since
        for i in range(len(pid)):
            if abs(pid[i]) < self._stall_pwm[i]:
                since[i] = None
            elif since[i] is None or abs(measured[i] - self._sat_ticks[i]) > self._stall_ticks[i]:
                since[i] = now
                self._sat_ticks[i] = measured[i]
            elif now - since[i] >= STALL_S:
                self.feedback.stalled[i] = True

    def command(self, qdot: np.ndarray, q: np.ndarray, now: float) -> int:
        """Send each joint's command: ``q`` (model rad) and ``qdot`` (rad/s), already limited by the safety layer.

        Position streaming: POSITION_MOVE to ``q + qdot·T_look`` at ``r·max(|qdot|, |target − measured|/T_look)``
        (the joint speed capped by :meth:`set_speed_limit`; ``r`` from :func:`replan_speed_factor` for the period of
        :meth:`set_command_period`, blended to 1 below :data:`CREEP_SPEED_DEG_S`);
        velocity mode: VELOCITY_MOVE ``qdot``. A non-finite joint value holds that joint (counted in
        :attr:`bad_commands`). Returns the number of frames the bus accepted.

        The frames are preallocated per joint and rewritten in place (see :meth:`_build_fast_paths`); the wire
        values are those of :meth:`Codec.position_move` / :meth:`Codec.velocity_move` with
        :func:`position_move_speed` / :func:`velocity_move_velocity`, with the rounding inlined (scalar math).
        """
        if not self.enabled:
            return 0
        qs, vs = _floats(q), _floats(qdot)
        a, b, measured = self._a, self._b, self._measured
        isfinite = math.isfinite
        for i in range(len(self._targets)):
            if not (isfinite(qs[i]) and isfinite(vs[i])):
                self.bad_commands += 1
                qs[i], vs[i] = (measured[i] - b[i]) / a[i], 0.0
        sent = self._position_moves(qs, vs) if self.mode == "position" else self._velocity_moves(vs)
        self.last_command_time = now
        return sent

    def _position_moves(self, qs: list[float], vs: list[float]) -> int:
        """Send POSITION_MOVE per joint for finite ``qs`` (rad) and ``vs`` (rad/s); frames the bus accepted."""
        sent = 0
        look = self.lookahead_s
        a, b, measured = self._a, self._b, self._measured
        lo, hi = self._cmd_lo, self._cmd_hi
        cap = self._speed_cap
        gain = self._replan_gain
        inv_creep = _INV_CREEP_RAD_S
        frames, pack, send = self._pos_frames, self._pack_position_move, self.bus.send
        for i in range(len(frames)):
            ai, vi = a[i], vs[i]
            target = ai * (qs[i] + vi * look) + b[i]
            # clamped to the limits (inside int32); a NaN, impossible for finite inputs and a != 0, would give lo
            target = hi[i] if target > hi[i] else (target if target >= lo[i] else lo[i])
            # speed = min(max(|vi·ai|, |target − measured|/look), cap), as comparisons: min/max calls cost 4x more
            speed = abs(vi * ai)
            catch_up = abs(target - measured[i]) / look
            if catch_up > speed:
                speed = catch_up
            if cap[i] < speed:
                speed = cap[i]
            creep = abs(vi) * inv_creep  # r from CREEP_SPEED_DEG_S on, 1 at rest
            speed *= gain if creep >= 1.0 else gain + (1.0 - gain) * (1.0 - creep)
            field = speed / 10.0  # >= 0: wire units of 10 ticks/s, rounded half up, 1..I16_MAX (NaN: 1)
            field = (int(field + 0.5) or 1) if field < I16_MAX else (I16_MAX if field >= I16_MAX else 1)
            msg = frames[i]
            pack(msg.data, 1, int(target + 0.5) if target >= 0.0 else int(target - 0.5), field)
            sent += send(msg)
        return sent

    def _velocity_moves(self, vs: list[float]) -> int:
        """Send VELOCITY_MOVE per joint for finite ``vs`` (rad/s); frames the bus accepted."""
        sent = 0
        a, acc, per_tick_s = self._a, self._acc_wire, self._vel_wire_per_tick_s
        frames, pack, send = self._vel_frames, self._pack_velocity_move, self.bus.send
        for i in range(len(frames)):
            x = vs[i] * a[i] * per_tick_s  # wire units, rounded half away from zero, int16-saturated (NaN: 0)
            if x >= I16_MAX:
                v = I16_MAX
            elif x <= I16_MIN:
                v = I16_MIN
            else:
                v = (int(x + 0.5) if x >= 0.0 else int(x - 0.5)) if x == x else 0
            msg = frames[i]
            pack(msg.data, 1, v, acc[i])
            sent += send(msg)
        return sent

    def set_speed_limit(self, qd_max_rad_s: float) -> None:
        """Never send a POSITION_MOVE speed above ``qd_max_rad_s`` (rad/s, e.g. the safety saturation) on any joint.

        Without it the catch-up term ``|target − measured|/T_look`` can exceed the saturation when the arm lags.
        The limit is on the joint speed the streamed trajectories move at (the field is ``r`` times it).
        """
        self._speed_cap = [abs(qd_max_rad_s * ai) for ai in self._a]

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
    # frame handling (hot path)

    def _handle(self, msg: can.Message, now: float) -> object:
        """Decode ``msg`` with the codec's general decoder and take it into :attr:`feedback` (or a reply)."""
        m = self._codec.decode(msg)
        fb = self.feedback
        if type(m) is Rejected:
            fb.rejected += 1
            return m
        fb.frames += 1
        tm = type(m)
        if tm is Command or tm is BootloaderRequest:  # a frame *to* a board: another master on the bus
            fb.foreign_commands += 1
            return m
        board = m[0]  # every other decoded type starts with the sending board
        bi = self._board_index.get(board)
        if bi is not None:
            fb.last_rx[bi] = now
        if tm is PositionBroadcast:
            ok0 = self._axis(board, 0, m.ticks0)
            ok1 = self._axis(board, 1, m.ticks1)
            if bi is not None and ok0 and ok1:  # an implausible reading does not count as fresh feedback
                fb.last_position[bi] = now
        elif tm is VelocityBroadcast:
            for ch, v in ((0, m.speed0), (1, m.speed1)):
                i = self._joint_at.get((board, ch))
                if i is not None:
                    fb.qdot[i] = v * self._vel_per_s / self._a[i]
        elif tm is StatusBroadcast:
            if bi is not None:
                fb.can_status[bi] = m.can_status
                fb.board_status[bi] = m.board_status
            for ch, f, mode in ((0, m.fault0, m.mode0), (1, m.fault1, m.mode1)):
                i = self._joint_at.get((board, ch))
                if i is not None:
                    fb.fault[i] = f
                    fb.mode[i] = -1 if mode is None else mode
        elif tm is PidBroadcast:
            for ch, p in ((0, m.pid0), (1, m.pid1)):
                i = self._joint_at.get((board, ch))
                if i is not None:
                    fb.pid[i] = p
        elif tm is Reply:
            self._replies[(m.board, m.data0)] = m
        elif getattr(m, "name", None) == "OVERFLOW":
            fb.overflows += 1
        return m

    def _axis(self, board: int, ch: int, ticks: int) -> bool:
        """Take one POSITION reading; False (counted in ``implausible``) when it jumps more than
        :data:`POSITION_JUMP_DEG` from the joint's previous accepted reading."""
        i = self._joint_at.get((board, ch))
        return True if i is None else self._take_position(i, ticks)

    def _take_position(self, i: int, ticks: int) -> bool:
        """Take joint ``i``'s POSITION reading ``ticks``; False (counted) when implausible (see :meth:`_axis`)."""
        if self._seen[i] and abs(ticks - self._measured[i]) > self._jump_ticks[i]:
            self.feedback.implausible += 1
            return False
        self._seen[i] = True
        self._measured[i] = ticks
        self._ticks_mv[i] = ticks
        self._q_mv[i] = (ticks - self._b[i]) / self._a[i]
        return True
