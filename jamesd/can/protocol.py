"""The boards' CAN protocol codec: frames <-> typed messages, per firmware generation.

Built from the protocol tables (:mod:`jamesd.can.tables`, ``firmware_proto/james_mc.toml``). One :class:`Codec`
per bus and generation (``g1`` = controller2Dc 2009, ``g2`` = MC4); the bootloader discovery reply is decoded for
every generation (``g0`` included) because it is how the generation is fingerprinted.

Decoding never raises: a frame that is not ours or not valid becomes a :class:`Rejected` with a :class:`Reject`
reason, counted per reason in :attr:`Codec.rejected`. Encoding the per-tick commands (:meth:`Codec.position_move`,
:meth:`Codec.velocity_move`) saturates to the wire ranges instead of raising; the generic :meth:`Codec.encode`
checks its arguments and raises :class:`ValueError` (it is used at bring-up, not in the loop).

Wire units (facts §5, the tables' ``[units]``); the codec's conversions take tick rates:

* POSITION_MOVE: position in encoder ticks (int32), speed in units of 10 ticks/s (int16, at least 1):
  :meth:`Codec.position_move_speed`;
* VELOCITY_MOVE: velocity = (ticks/s)/1000·2^shift, acceleration = (ticks/s²)/1e6·2^shift (int16, at least 1):
  :meth:`Codec.velocity_move_velocity`, :meth:`Codec.velocity_move_accel`;
* ticks of a joint: ``ticks = (board_deg + zero)·encoder`` (:class:`jamesd.config.JointConfig`).
"""

from __future__ import annotations

import enum
import functools
import operator
import struct
from collections.abc import Callable, Collection
from typing import Any, NamedTuple

import can

from jamesd.can.frame import Frame
from jamesd.can.tables import CommandSpec, GenerationTables, Layout, ProtocolTables, load_tables

__all__ = [
    "BootloaderReply",
    "BootloaderRequest",
    "Broadcast",
    "Codec",
    "Command",
    "CurrentBroadcast",
    "DiscoveryReply",
    "PidBroadcast",
    "PidErrorBroadcast",
    "PositionBroadcast",
    "RawBroadcast",
    "Reject",
    "Rejected",
    "Reply",
    "StatusBroadcast",
    "VelocityBroadcast",
    "saturate",
]

I16_MIN, I16_MAX = -0x8000, 0x7FFF
I32_MIN, I32_MAX = -0x8000_0000, 0x7FFF_FFFF


# --------------------------------------------------------------------------------------------------------------
# Rounding to the wire's integers

def _round(x: float) -> int:
    """Round half away from zero (the PC's S_16/S_32 casts)."""
    return int(x + 0.5) if x >= 0.0 else int(x - 0.5)


def saturate(x: float, lo: int, hi: int) -> int:
    """Round ``x`` and clamp it to [lo, hi]; NaN gives 0."""
    if x != x:  # NaN
        return 0
    if x >= hi:
        return hi
    if x <= lo:
        return lo
    return _round(x)


def _with_code_byte(request: Layout) -> struct.Struct:
    """A polling frame's whole data field as one struct: data[0] (one byte: the code and the axis bit), then the
    request payload's fields."""
    return struct.Struct("<B" + request.struct.format.lstrip("<"))


# --------------------------------------------------------------------------------------------------------------
# Typed messages (NamedTuples: immutable and cheap to build per frame)

class PositionBroadcast(NamedTuple):
    """POSITION broadcast: encoder ticks of both axes of ``board``."""

    board: int
    ticks0: int
    ticks1: int


class VelocityBroadcast(NamedTuple):
    """VELOCITY broadcast in wire units (G1-2Dc: ticks/ms and ticks/ms²; see GenerationTables factors)."""

    board: int
    speed0: int
    speed1: int
    accel0: int
    accel1: int


class StatusBroadcast(NamedTuple):
    """STATUS broadcast: fault bits per axis (``status_bits.axis``), CAN and board bytes; G2 also modes."""

    board: int
    fault0: int
    fault1: int
    can_status: int
    board_status: int
    mode0: int | None = None
    mode1: int | None = None
    can_tx_errors: int | None = None
    can_rx_errors: int | None = None


class PidBroadcast(NamedTuple):
    """PID_VAL broadcast: PID output of both axes in PWM counts (±1333 = 100 % duty); G2 adds duty cycles."""

    board: int
    pid0: int
    pid1: int
    duty0: int | None = None
    duty1: int | None = None


class CurrentBroadcast(NamedTuple):
    """CURRENT broadcast: currents (board units) and, on G1, the position errors (ticks)."""

    board: int
    current0: int
    current1: int
    pos_error0: int
    pos_error1: int


class PidErrorBroadcast(NamedTuple):
    """PID_ERROR broadcast (G2): position and torque errors of both axes."""

    board: int
    pos_error0: int
    pos_error1: int
    torque_error0: int
    torque_error1: int


class RawBroadcast(NamedTuple):
    """A broadcast without a fixed layout (OVERFLOW, PRINT): its raw bytes."""

    board: int
    name: str
    data: bytes


Broadcast = (PositionBroadcast | VelocityBroadcast | StatusBroadcast | PidBroadcast | CurrentBroadcast
             | PidErrorBroadcast | RawBroadcast)


class Command(NamedTuple):
    """A polling command from the PC to ``board`` (decoded from the wire, e.g. from a recording)."""

    board: int
    channel: int
    name: str
    values: tuple[int, ...]
    fields: tuple[str, ...]


class Reply(NamedTuple):
    """A board's reply to a GET-type command: matched by (``board``, ``data0``) to its request."""

    board: int
    channel: int
    name: str
    data0: int
    values: tuple[int, ...]
    fields: tuple[str, ...]

    def value(self, field: str) -> int:
        """The value of ``field``."""
        return self.values[self.fields.index(field)]


class BootloaderRequest(NamedTuple):
    """A class-7 request from ``source`` to ``destination`` (15 = all boards); ``code`` = data[0]."""

    source: int
    destination: int
    code: int
    data: bytes


class DiscoveryReply(NamedTuple):
    """The reply to bootloader discovery (0xFF): fingerprints the firmware generation.

    ``length`` is 4 for G0 (controllerRm1; ``board_type`` and ``build`` then read 0) and 5 for G1 and G2 (same
    layout: GET_FIRMWARE_VERSION, G2 only, tells them apart); ``version`` = hi << 8 | lo (e.g. 0x0112).
    """

    board: int
    length: int
    board_type: int
    version: int
    build: int

    @property
    def is_g0(self) -> bool:
        """True for the 4-byte reply of the G0 firmware (which jamesd refuses)."""
        return self.length == _g0_discovery_length()


@functools.cache
def _g0_discovery_length() -> int:
    return load_tables().generation("g0").discovery_reply_length


class BootloaderReply(NamedTuple):
    """Any other class-7 frame a board sends to the PC (e.g. the ping reply [4, 1])."""

    board: int
    code: int
    data: bytes


class Reject(enum.IntEnum):
    """Why a frame was not decoded."""

    EXTENDED_ID = 0       #: 29-bit identifier: the boards speak CAN 2.0A only
    NOT_DATA = 1          #: remote or error frame
    FOREIGN_CLASS = 2     #: a message class this codec does not handle (analog sensors, skin, ...)
    NOT_ADDRESSED = 3     #: class 0/7 frame between other nodes (or from the PC address to a board not ours)
    FOREIGN_SOURCE = 4    #: from a board that is not ours
    UNKNOWN_CODE = 5      #: command code unknown in this generation
    UNKNOWN_TYPE = 6      #: broadcast type unknown in this generation
    WRONG_LENGTH = 7      #: length does not match the table
    UNEXPECTED_REPLY = 8  #: a board "replied" with a code that has no reply
    EMPTY = 9             #: class 0/7 frame without data[0]


class Rejected(NamedTuple):
    """A frame that was not decoded, with the reason."""

    reason: Reject
    arbitration_id: int
    data: bytes


Decoded = (Broadcast | Command | Reply | BootloaderRequest | DiscoveryReply | BootloaderReply | Rejected)


# --------------------------------------------------------------------------------------------------------------
# The codec

# typed broadcasts by table name: their fields after ``board`` are the payload's, in the payload's order (a shorter
# payload leaves the rest None), except STATUS, whose fields are taken by name (G1 has reserved bytes where G2 has
# the modes)
_TYPED: dict[str, type] = {"POSITION": PositionBroadcast, "VELOCITY": VelocityBroadcast, "PID_VAL": PidBroadcast,
                           "STATUS": StatusBroadcast, "CURRENT": CurrentBroadcast, "PID_ERROR": PidErrorBroadcast}
_BY_NAME = frozenset({"STATUS"})


class Codec:
    """Encode and decode the frames of one firmware generation.

    Args:
        generation: ``g1`` or ``g2`` (``g0`` is refused: jamesd does not drive it).
        pc_address: the PC's CAN address (RobotConfig.pc_address).
        boards: the boards this codec accepts frames from; ``None`` accepts any source.
        tables: the protocol tables (default: the packaged james_mc.toml).

    Attributes:
        gen: the generation's tables.
        rejected: count of rejected frames per :class:`Reject` reason (index by the enum).
        decoded: count of frames decoded.
    """

    def __init__(self, generation: str = "g1", pc_address: int = 0, boards: Collection[int] | None = None,
                 tables: ProtocolTables | None = None) -> None:
        self.tables = t = tables or load_tables()
        self.gen: GenerationTables = t.generation(generation)
        if not self.gen.supported:
            raise ValueError(f"firmware generation {generation} ({self.gen.firmware}) is not supported")
        if not 0 <= pc_address <= t.source_mask:
            raise ValueError(f"pc_address must be 0..{t.source_mask}, not {pc_address}")
        self.generation = generation
        self.pc_address = pc_address
        self._boards: frozenset[int] | None = None if boards is None else frozenset(boards)
        self.rejected: list[int] = [0] * len(Reject)
        self.decoded = 0
        self._class_shift, self._class_mask = t.class_shift, t.class_mask
        self._source_shift, self._source_mask = t.source_shift, t.source_mask
        self._low_mask = t.destination_mask
        self._axis_bit = t.axis_bit
        self._code_mask = t.code_mask
        self._class_poll = t.classes["POLLING_MOTORCONTROL"]
        self._class_periodic = t.classes["PERIODIC_MOTORCONTROL"]
        self._class_boot = t.classes["BOOTLOADER"]
        self._discovery_code = t.bootloader["discovery"]
        # identifiers of the PC's polling commands by destination board (the identifier's low field)
        self._command_ids = tuple(t.identifier(self._class_poll, pc_address, board)
                                  for board in range(self._low_mask + 1))
        self._pos_move = self.gen.command("POSITION_MOVE")
        self._vel_move = self.gen.command("VELOCITY_MOVE")
        # the per-tick frames packed in one go: data[0] (the code byte, with the axis bit) then the request payload
        self._pos_move_frame = _with_code_byte(self._pos_move.request)
        self._vel_move_frame = _with_code_byte(self._vel_move.request)
        # the per-tick encoders saturate each field to its wire range (the layouts' integer bounds)
        (self._pos_lo, self._pos_hi), (self._speed_lo, self._speed_hi) = self._pos_move.request.bounds
        (self._vel_lo, self._vel_hi), (self._acc_lo, self._acc_hi) = self._vel_move.request.bounds
        u = t.units
        self._speed_unit = float(u["position_move_speed_ticks_per_s"])    # ticks/s per POSITION_MOVE speed unit
        self._min_speed = int(u["position_move_min_speed"])
        self._vel_unit = float(u["velocity_move_ticks_per_s"])            # ticks/s per VELOCITY_MOVE unit / 2^shift
        self._acc_unit = float(u["velocity_move_accel_ticks_per_s2"])     # ticks/s² per acceleration unit / 2^shift
        self._min_accel = int(u["velocity_move_min_accel"])
        # requests/replies by code: list of 128 for O(1) lookup without hashing
        self._by_code: list[CommandSpec | None] = [None] * (self._code_mask + 1)
        for spec in self.gen.commands.values():
            self._by_code[spec.code] = spec
        # broadcast decoders by type: (length or -1 for variable, unpack, name, typed constructor, value picker)
        self._bcast: list[tuple[int, Callable[..., tuple[int, ...]], str, type | None,
                                Callable[[tuple[Any, ...]], tuple[Any, ...]] | None] | None] = (
            [None] * (self._low_mask + 1))
        for b in self.gen.broadcasts.values():
            if b.variable_length:
                self._bcast[b.type] = (-1, b.payload.struct.unpack, b.name, None, None)
                continue
            typed = _TYPED[b.name]
            fields = b.payload.fields
            wanted = typed._fields[1:]  # type: ignore[attr-defined]
            if b.name in _BY_NAME:
                index = [fields.index(f) if f in fields else len(fields) for f in wanted]
            else:
                index = [k if k < len(fields) else len(fields) for k in range(len(wanted))]
            # the payload's values as the typed fields (index len(fields): a None appended), or None when the
            # payload's values are the typed fields' first ones, in order, and the others have defaults (None)
            n = len(fields)
            direct = index[:n] == list(range(n)) and set(wanted[n:]) <= set(typed._field_defaults)  # type: ignore[attr-defined]
            pick = None if direct else operator.itemgetter(*index)
            self._bcast[b.type] = (b.length, b.payload.struct.unpack, b.name, typed, pick)
        self._discovery = {t.generation(g).discovery_reply_length: (g, t.generation(g).discovery_reply)
                           for g in ("g0", "g1")}

    # ---------------------------------------------------------------------------------------------------------
    # counters

    def rejections(self) -> dict[str, int]:
        """Non-zero rejection counts by reason name."""
        return {r.name: self.rejected[r] for r in Reject if self.rejected[r]}

    def _reject(self, reason: Reject, msg: can.Message) -> Rejected:
        self.rejected[reason] += 1
        return Rejected(reason, msg.arbitration_id, bytes(msg.data))

    # ---------------------------------------------------------------------------------------------------------
    # wire units

    def position_move_speed(self, ticks_per_s: float) -> int:
        """POSITION_MOVE speed field for a speed magnitude in ticks/s: units of 10 ticks/s, int16, at least 1."""
        return max(self._min_speed, saturate(abs(ticks_per_s) / self._speed_unit, self._speed_lo, self._speed_hi))

    def velocity_move_velocity(self, ticks_per_s: float, shift: int) -> int:
        """VELOCITY_MOVE velocity field for ``ticks_per_s``: (ticks/s)/1000·2^shift, int16 saturating (NaN: 0)."""
        return saturate(ticks_per_s * ((1 << shift) / self._vel_unit), self._vel_lo, self._vel_hi)

    def velocity_move_accel(self, ticks_per_s2: float, shift: int) -> int:
        """VELOCITY_MOVE acceleration field for ``|ticks_per_s2|``: (ticks/s²)/1e6·2^shift, int16, at least 1."""
        return max(self._min_accel, saturate(abs(ticks_per_s2) * ((1 << shift) / self._acc_unit), self._acc_lo,
                                             self._acc_hi))

    # ---------------------------------------------------------------------------------------------------------
    # encoding

    def command_id(self, board: int) -> int:
        """Identifier of a polling command to ``board``: class 0, source = PC, destination = board."""
        return self._command_ids[board & self._low_mask]

    def broadcast_id(self, board: int, name: str) -> int:
        """Identifier of ``board``'s periodic broadcast ``name``: class 1, source = board, low nibble = type.

        Raises:
            KeyError: this generation has no broadcast ``name``.
        """
        return self.tables.identifier(self._class_periodic, board, self.gen.broadcast(name).type)

    def encode(self, name: str, board: int, channel: int = 0, *values: int) -> can.Message:
        """A polling command frame; checks the board, channel and every value against the tables.

        Raises:
            KeyError: this generation has no command ``name``.
            ValueError: a wrong board, channel, number of values or a value out of its wire range.
        """
        spec = self.gen.command(name)
        self._check_target(board, channel)
        return self._message(self.command_id(board), bytes([self._data0(spec, channel)])
                             + self._pack(spec.request, name, values))

    def position_move(self, board: int, channel: int, ticks: float, speed: int) -> can.Message:
        """POSITION_MOVE to ``ticks`` (rounded, int32-saturated) at ``speed`` (wire units, int16-saturated, >= 1)."""
        speed = max(self._min_speed, min(self._speed_hi, speed))
        data = self._pos_move_frame.pack(self._data0(self._pos_move, channel),
                                         saturate(ticks, self._pos_lo, self._pos_hi), speed)
        return Frame.standard(self.command_id(board), data)

    def velocity_move(self, board: int, channel: int, velocity: int, accel: int) -> can.Message:
        """VELOCITY_MOVE with ``velocity`` and ``accel`` in wire units (int16-saturated; accel at least 1)."""
        data = self._vel_move_frame.pack(self._data0(self._vel_move, channel),
                                         max(self._vel_lo, min(self._vel_hi, velocity)),
                                         max(self._min_accel, min(self._acc_hi, accel)))
        return Frame.standard(self.command_id(board), data)

    def discovery(self, board: int) -> can.Message:
        """Bootloader discovery (class 7, data [0xFF]) to ``board`` (15 = every board on the bus).

        On G1 and G2 it disables the board's PWM (and on G2 its broadcasts): send it only before enabling.
        """
        if not 1 <= board <= self.tables.broadcast_address:
            raise ValueError(f"board must be 1..{self.tables.broadcast_address}, not {board}")
        aid = self.tables.identifier(self._class_boot, self.pc_address, board)
        return self._message(aid, bytes([self._discovery_code]))

    def encode_discovery_reply(self, board: int, board_type: int, version: int, build: int,
                               length: int = 5) -> can.Message:
        """A board's discovery reply (for emulators and tests): 5 bytes (G1/G2) or 4 (G0, no type or build)."""
        if length not in self._discovery:
            raise ValueError(f"a discovery reply has {' or '.join(map(str, sorted(self._discovery)))} bytes, "
                             f"not {length}")
        layout = self._discovery[length][1]
        hi, lo = divmod(version, 256)  # VERSION, e.g. 0x0112: hi byte, lo byte
        values = {"reserved": 0, "board_type": board_type, "version_hi": hi, "version_lo": lo, "build": build}
        aid = self.tables.identifier(self._class_boot, board, self.pc_address)
        return self._message(aid, bytes([self._discovery_code])
                             + self._pack(layout, "discovery reply", tuple(values[f] for f in layout.fields)))

    def encode_reply(self, name: str, board: int, channel: int = 0, *values: int) -> can.Message:
        """A board's reply to ``name`` (for emulators and tests): id = board -> PC, data[0] echoed."""
        spec = self.gen.command(name)
        if spec.reply is None:
            raise ValueError(f"{name} has no reply")
        self._check_target(board, channel)
        aid = self.tables.identifier(self._class_poll, board, self.pc_address)
        return self._message(aid, bytes([self._data0(spec, channel)]) + self._pack(spec.reply, name, values))

    def encode_broadcast(self, name: str, board: int, *values: int) -> can.Message:
        """A periodic broadcast of ``board`` (for emulators and tests); variable types take one ``bytes``."""
        b = self.gen.broadcast(name)
        self._check_target(board, 0)
        aid = self.broadcast_id(board, name)
        if b.variable_length:
            if len(values) != 1 or not isinstance(values[0], bytes | bytearray) or len(values[0]) > 8:
                raise ValueError(f"{name}: expects one bytes value of at most 8 bytes")
            return self._message(aid, bytes(values[0]))
        return self._message(aid, self._pack(b.payload, name, values))

    def _data0(self, spec: CommandSpec, channel: int) -> int:
        """data[0] of a polling frame: the command code, with the axis bit for channel 1."""
        return spec.code | (self._axis_bit if channel else 0)

    def _check_target(self, board: int, channel: int) -> None:
        if not 1 <= board <= self.gen.max_board_address or board == self.pc_address:
            raise ValueError(f"board must be 1..{self.gen.max_board_address} and not the PC address, not {board}")
        if channel not in (0, 1):
            raise ValueError(f"channel must be 0 or 1, not {channel}")

    @staticmethod
    def _pack(layout: Layout, name: str, values: tuple[int, ...]) -> bytes:
        if len(values) != len(layout.fields):
            raise ValueError(f"{name}: expects {len(layout.fields)} values {layout.fields}, got {len(values)}")
        for f, v, (lo, hi) in zip(layout.fields, values, layout.bounds, strict=True):
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"{name}.{f}: {v!r} is not an integer in [{lo}, {hi}]")
        return layout.pack(*values)

    @staticmethod
    def _message(aid: int, data: bytes) -> can.Message:
        return Frame.standard(aid, data)  # a can.Message that python-can's virtual bus copies cheaply

    # ---------------------------------------------------------------------------------------------------------
    # decoding

    def decode(self, msg: can.Message) -> Decoded:
        """Decode one frame; never raises (invalid or foreign frames give a counted :class:`Rejected`)."""
        if msg.is_remote_frame or msg.is_error_frame:
            return self._reject(Reject.NOT_DATA, msg)
        if msg.is_extended_id:
            return self._reject(Reject.EXTENDED_ID, msg)
        aid = msg.arbitration_id
        cls = (aid >> self._class_shift) & self._class_mask
        src = (aid >> self._source_shift) & self._source_mask
        low = aid & self._low_mask
        data = msg.data
        if cls == self._class_periodic:
            return self._decode_broadcast(msg, src, low, data)
        if cls == self._class_poll:
            return self._decode_polling(msg, src, low, data)
        if cls == self._class_boot:
            return self._decode_bootloader(msg, src, low, data)
        return self._reject(Reject.FOREIGN_CLASS, msg)

    def _decode_broadcast(self, msg: can.Message, board: int, btype: int,
                          data: bytearray) -> Broadcast | Rejected:
        if self._boards is not None and board not in self._boards:
            return self._reject(Reject.FOREIGN_SOURCE, msg)
        entry = self._bcast[btype]
        if entry is None:
            return self._reject(Reject.UNKNOWN_TYPE, msg)
        length, unpack, name, typed, pick = entry
        n = len(data)
        if typed is None:  # variable length: the raw bytes
            if n > 8:
                return self._reject(Reject.WRONG_LENGTH, msg)
            self.decoded += 1
            return RawBroadcast(board, name, bytes(data))
        if n != length:
            return self._reject(Reject.WRONG_LENGTH, msg)
        self.decoded += 1
        if pick is None:
            return typed(board, *unpack(data))  # type: ignore[no-any-return]
        return typed(board, *pick((*unpack(data), None)))  # type: ignore[no-any-return]

    def _decode_polling(self, msg: can.Message, src: int, dst: int, data: bytearray) -> Command | Reply | Rejected:
        if not data:
            return self._reject(Reject.EMPTY, msg)
        d0 = data[0]
        spec = self._by_code[d0 & self._code_mask]
        if spec is None:
            return self._reject(Reject.UNKNOWN_CODE, msg)
        channel = 1 if d0 & self._axis_bit else 0
        if dst == self.pc_address and src != self.pc_address:
            if self._boards is not None and src not in self._boards:
                return self._reject(Reject.FOREIGN_SOURCE, msg)
            layout = spec.reply
            if layout is None:
                return self._reject(Reject.UNEXPECTED_REPLY, msg)
            if len(data) != 1 + layout.size:
                return self._reject(Reject.WRONG_LENGTH, msg)
            self.decoded += 1
            return Reply(src, channel, spec.name, d0, layout.unpack(data, 1), layout.fields)
        if src == self.pc_address and dst != self.pc_address:
            if self._boards is not None and dst not in self._boards:
                return self._reject(Reject.NOT_ADDRESSED, msg)
            layout = spec.request
            if len(data) != 1 + layout.size:
                return self._reject(Reject.WRONG_LENGTH, msg)
            self.decoded += 1
            return Command(dst, channel, spec.name, layout.unpack(data, 1), layout.fields)
        return self._reject(Reject.NOT_ADDRESSED, msg)

    def _decode_bootloader(self, msg: can.Message, src: int, dst: int,
                           data: bytearray) -> DiscoveryReply | BootloaderReply | BootloaderRequest | Rejected:
        if not data:
            return self._reject(Reject.EMPTY, msg)
        if src == self.pc_address and dst != self.pc_address:
            if self._boards is not None and dst not in self._boards and dst != self.tables.broadcast_address:
                return self._reject(Reject.NOT_ADDRESSED, msg)
            self.decoded += 1
            return BootloaderRequest(src, dst, data[0], bytes(data))
        if dst != self.pc_address:
            return self._reject(Reject.NOT_ADDRESSED, msg)
        if self._boards is not None and src not in self._boards:
            return self._reject(Reject.FOREIGN_SOURCE, msg)
        if data[0] == self._discovery_code:
            entry = self._discovery.get(len(data))
            if entry is None:
                return self._reject(Reject.WRONG_LENGTH, msg)
            f = dict(zip(entry[1].fields, entry[1].unpack(data, 1), strict=True))
            self.decoded += 1
            return DiscoveryReply(src, len(data), f.get("board_type", 0), f["version_hi"] * 256 + f["version_lo"],
                                  f.get("build", 0))
        self.decoded += 1
        return BootloaderReply(src, data[0], bytes(data))
