"""The msgpack schemas of jamesd's Zenoh contract (docs/zenoh.md): target, state, command — one definition.

The daemon (through :mod:`jamesd.messages`, which re-exports these and adds its NumPy-aware state encoder),
:class:`jamesd_client.ArmClient`, ``jamesd-target``, ``jamesd-ctl`` and the analysis tools all encode and validate
with this module, so every side speaks the same schema. It needs only ``msgpack``.

* ``PREFIX/target``  — ``{"p": [x, y, z]}`` metres in the model's base frame, optional ``"stamp"`` (float s) and
  ``"seq"`` (int). Decoding is strict: anything else is a :class:`MessageError` with a short ``reason`` code
  that the daemon counts.
* ``PREFIX/state``   — one map per published tick, fields in :data:`STATE_FIELDS` (degrees at this edge).
* ``PREFIX/command`` — ``{"cmd": "hold" | "resume" | "stop"}``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import msgpack

MAX_TARGET_NORM_M = 5.0
"""Targets farther than this from the base origin (m) are rejected as nonsense."""

MAX_PAYLOAD_BYTES = 1024
"""Target/command payloads longer than this are rejected before unpacking."""

TARGET_KEYS = frozenset(("p", "stamp", "seq"))
COMMANDS: tuple[str, ...] = ("hold", "resume", "stop")

# Rejection reasons (counted per reason by the daemon).
R_TOO_LARGE = "too_large"
R_NOT_MSGPACK = "not_msgpack"
R_NOT_MAP = "not_map"
R_UNKNOWN_KEY = "unknown_key"
R_MISSING = "missing_key"
R_BAD_TYPE = "bad_type"
R_BAD_LENGTH = "bad_length"
R_NON_FINITE = "non_finite"
R_OUT_OF_RANGE = "out_of_range"
R_UNKNOWN_CMD = "unknown_command"
REASONS: tuple[str, ...] = (R_TOO_LARGE, R_NOT_MSGPACK, R_NOT_MAP, R_UNKNOWN_KEY, R_MISSING, R_BAD_TYPE,
                            R_BAD_LENGTH, R_NON_FINITE, R_OUT_OF_RANGE, R_UNKNOWN_CMD)


class MessageError(ValueError):
    """A payload does not match its schema; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class Target(NamedTuple):
    """A validated target: position ``p`` (m, base frame), optional ``stamp`` (s) and ``seq``."""

    p: tuple[float, float, float]
    stamp: float | None = None
    seq: int | None = None


def _unpack_map(payload: bytes | bytearray | memoryview) -> dict[Any, Any]:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError(R_TOO_LARGE, f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        obj = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True, use_list=True,
                              max_str_len=256, max_bin_len=256, max_array_len=64, max_map_len=16, max_ext_len=0)
    except Exception as exc:  # msgpack raises many types (ExtraData, FormatError, ValueError, UnicodeDecodeError)
        raise MessageError(R_NOT_MSGPACK, f"{type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise MessageError(R_NOT_MAP, f"expected a map, got {type(obj).__name__}")
    return obj


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


_NUMBER_TYPES = (int, float)  # what msgpack decodes a number to (exactly: a bool is neither)


def decode_target(payload: bytes | bytearray | memoryview) -> Target:
    """Validate and decode a target payload; raise :class:`MessageError` (with a reason) on anything else.

    It runs on every payload as it arrives (the daemon's subscriber callback, up to 10 kHz of garbage): straight
    checks, no generators, ≈ a few µs.
    """
    obj = _unpack_map(payload)
    if not obj.keys() <= TARGET_KEYS:
        k = next(k for k in obj if k not in TARGET_KEYS)
        raise MessageError(R_UNKNOWN_KEY, f"unknown key {k!r} (allowed: p, stamp, seq)")
    if "p" not in obj:
        raise MessageError(R_MISSING, "missing 'p'")
    p = obj["p"]
    if type(p) is not list:
        raise MessageError(R_BAD_TYPE, f"'p' must be an array of 3 numbers, not {type(p).__name__}")
    if len(p) != 3:
        raise MessageError(R_BAD_LENGTH, f"'p' must have 3 elements, not {len(p)}")
    x, y, z = p
    if type(x) not in _NUMBER_TYPES or type(y) not in _NUMBER_TYPES or type(z) not in _NUMBER_TYPES:
        raise MessageError(R_BAD_TYPE, "'p' elements must be numbers")
    x, y, z = float(x), float(y), float(z)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise MessageError(R_NON_FINITE, "'p' has NaN or inf")
    if x * x + y * y + z * z > MAX_TARGET_NORM_M * MAX_TARGET_NORM_M:
        raise MessageError(R_OUT_OF_RANGE, f"|p| > {MAX_TARGET_NORM_M} m")
    stamp = obj.get("stamp")
    if stamp is not None:
        if type(stamp) not in _NUMBER_TYPES:
            raise MessageError(R_BAD_TYPE, "'stamp' must be a number (s)")
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise MessageError(R_NON_FINITE, "'stamp' is NaN or inf")
    seq = obj.get("seq")
    if seq is not None and type(seq) is not int:
        raise MessageError(R_BAD_TYPE, "'seq' must be an integer")
    return Target((x, y, z), stamp, seq)


def encode_target(p: Sequence[float], stamp: float | None = None, seq: int | None = None) -> bytes:
    """Encode a target (m); validates with the daemon's own rules so a client never sends what is rejected."""
    if len(p) != 3:
        raise MessageError(R_BAD_LENGTH, f"p must have 3 elements, not {len(p)}")
    msg: dict[str, Any] = {"p": [float(v) for v in p]}
    if stamp is not None:
        msg["stamp"] = float(stamp)
    if seq is not None:
        msg["seq"] = int(seq)
    data = msgpack.packb(msg, use_bin_type=True)
    decode_target(data)
    return data


def decode_command(payload: bytes | bytearray | memoryview) -> str:
    """Validate and decode an operator command; returns one of :data:`COMMANDS`."""
    obj = _unpack_map(payload)
    for k in obj:
        if k != "cmd":
            raise MessageError(R_UNKNOWN_KEY, f"unknown key {k!r} (allowed: cmd)")
    if "cmd" not in obj:
        raise MessageError(R_MISSING, "missing 'cmd'")
    cmd = obj["cmd"]
    if not isinstance(cmd, str):
        raise MessageError(R_BAD_TYPE, "'cmd' must be a string")
    if cmd not in COMMANDS:
        raise MessageError(R_UNKNOWN_CMD, f"unknown command {cmd!r} (known: {', '.join(COMMANDS)})")
    return cmd


def encode_command(cmd: str) -> bytes:
    """Encode an operator command (``hold``, ``resume`` or ``stop``)."""
    if cmd not in COMMANDS:
        raise MessageError(R_UNKNOWN_CMD, f"unknown command {cmd!r} (known: {', '.join(COMMANDS)})")
    return msgpack.packb({"cmd": cmd}, use_bin_type=True)


# --------------------------------------------------------------------------------------------------------------
# State

STATE_FIELDS: dict[str, str] = {
    "t": "float: seconds since the loop started",
    "tick": "int: loop tick index (deadline count, skipped periods included)",
    "mode": "str: lifecycle state (unconfigured, inactive, active, fault, finalized)",
    "held": "bool: an operator hold is in force (targets ignored until resume)",
    "result": "str: what the controller did this tick: ok, holding, limited, unreachable, fault",
    "q": "[n] float: measured joint angles, model convention, deg (n = the arm's joint count)",
    "qd": "[n] float: measured joint velocities, deg/s",
    "qd_cmd": "[n] float: commanded joint velocities after safety, deg/s (0 when holding or stopped)",
    "q_cmd": "[n] float or nil: joint reference sent to the boards, deg; nil when nothing was sent (fault)",
    "x": "[3] float or nil: hand position from the measured q, m (base frame); nil when it could not be computed",
    "x_ref": "[3] float or nil: reference position the command follows (planner x*, or the held hand), m; "
             "nil when nothing was planned (fault)",
    "xd_ref": "[3] float or nil: reference velocity x*dot, m/s (0 when holding); nil on a fault",
    "target": "[3] float or nil: newest accepted target, m",
    "err": "float or nil: |target - x| (m), nil without a target or hand",
    "reachable": "bool or nil: some posture inside the joint limits puts the hand within 2 mm of the target; "
                 "nil without a target",
    "late_us": "float: this tick's wake-up lateness, µs",
    "phase_us": "[4] float: the previous tick's loop phases read, control, write, publish, µs",
    "control_us": "[5] float: this tick's controller phases kinematics, plan, clik, safety, reach, µs",
    "overruns": "int: ticks that ran past their next deadline since start",
    "skipped": "int: periods skipped since start",
    "rejected": "int: target payloads rejected since start",
    "rejected_by": "{str: int}: the rejected target payloads per reason (the codes of REASONS: too_large, "
                   "not_msgpack, not_map, unknown_key, missing_key, bad_type, bad_length, non_finite, out_of_range); "
                   "{} when none",
    "targets": "int: valid target payloads received since start (the loop follows the newest of each tick)",
    "commands_rejected": "int: operator command payloads rejected since start (not a valid hold, resume or stop; "
                         "a put that Zenoh's access control denies never arrives and is not counted)",
    "target_seq": "int or nil: 'seq' of the newest accepted target",
    "saturated": "bool: the safety layer scaled or clamped the command this tick",
    "faults": "[str]: active faults (empty when healthy)",
    "beyond_rating": "bool: the configuration lets joints move faster than the arm's rating ([safety] "
                     "allow_beyond_rating = true with a speed above it; experiments only)",
    "recording": "bool or nil: the --record recording is being written; false once it stopped early (full disk, "
                 "removed drive: the arm is not affected); nil without --record",
    "recording_dropped": "int or nil: ticks and CAN frames not recorded since start (the disk too slow, or the "
                         "recording stopped); nil without --record",
}
"""Every field of a state message, with its type and unit."""

STATE_REQUIRED: tuple[str, ...] = ("t", "tick", "mode", "q", "qd", "qd_cmd", "x", "x_ref", "xd_ref", "target",
                                   "late_us", "overruns", "rejected", "faults")
"""The fields every state message has (the contract); the others of :data:`STATE_FIELDS` are checked when present,
so a client keeps working with a daemon that has more, or fewer, of the optional ones."""

_STATE_JOINT_LISTS = ("q", "qd", "qd_cmd", "q_cmd")  # length n = len(q)
_STATE_LISTS = {"x": 3, "x_ref": 3, "xd_ref": 3, "target": 3, "phase_us": 4, "control_us": 5}
_STATE_NULLABLE = frozenset(("x", "x_ref", "xd_ref", "target", "q_cmd", "err", "reachable", "target_seq"))
_STATE_INTS = ("tick", "overruns", "skipped", "rejected", "targets", "commands_rejected")
_STATE_BOOLS = ("held", "saturated", "beyond_rating")
_STATE_NULLABLE_INTS = ("target_seq", "recording_dropped")
_STATE_NULLABLE_BOOLS = ("reachable", "recording")


def decode_state(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Decode and validate a state message (for clients and tools); raise :class:`MessageError` if malformed."""
    try:
        obj = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:
        raise MessageError(R_NOT_MSGPACK, f"{type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise MessageError(R_NOT_MAP, "state must be a map")
    for k in STATE_REQUIRED:
        if k not in obj:
            raise MessageError(R_MISSING, f"state lacks {k!r}")
    q = obj["q"]
    if not isinstance(q, list) or not q or not all(_is_number(e) for e in q):
        raise MessageError(R_BAD_TYPE, "state 'q' must be a non-empty list of numbers")
    sizes = dict.fromkeys(_STATE_JOINT_LISTS, len(q)) | _STATE_LISTS
    for k, n in sizes.items():
        if k not in obj or (obj[k] is None and k in _STATE_NULLABLE):
            continue
        v = obj[k]
        if not isinstance(v, list) or len(v) != n or not all(_is_number(e) for e in v):
            raise MessageError(R_BAD_TYPE, f"state {k!r} must be {n} numbers" + (" or nil" if k in _STATE_NULLABLE
                                                                                 else ""))
    for k in _STATE_INTS:
        if k in obj and (not isinstance(obj[k], int) or isinstance(obj[k], bool)):
            raise MessageError(R_BAD_TYPE, f"state {k!r} must be an integer")
    if not isinstance(obj["mode"], str):
        raise MessageError(R_BAD_TYPE, "state 'mode' must be a string")
    for k in _STATE_NULLABLE_INTS:
        v = obj.get(k)
        if v is not None and (not isinstance(v, int) or isinstance(v, bool)):
            raise MessageError(R_BAD_TYPE, f"state {k!r} must be an integer or nil")
    for k in _STATE_BOOLS:
        if k in obj and not isinstance(obj[k], bool):
            raise MessageError(R_BAD_TYPE, f"state {k!r} must be true or false")
    for k in _STATE_NULLABLE_BOOLS:
        if obj.get(k) is not None and not isinstance(obj[k], bool):
            raise MessageError(R_BAD_TYPE, f"state {k!r} must be true, false or nil")
    by = obj.get("rejected_by")
    if by is not None and (not isinstance(by, dict) or not all(
            isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) for k, v in by.items())):
        raise MessageError(R_BAD_TYPE, "state 'rejected_by' must map reasons (strings) to counts (integers)")
    if not isinstance(obj["faults"], list) or not all(isinstance(f, str) for f in obj["faults"]):
        raise MessageError(R_BAD_TYPE, "state 'faults' must be a list of strings")
    return obj
