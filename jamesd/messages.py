"""The Zenoh contract's schemas as the daemon uses them (docs/zenoh.md).

The schemas themselves — target, command, state: :data:`STATE_FIELDS`, :func:`decode_target`, ... — are defined
once, in :mod:`jamesd_client.messages` (the jamesd-client distribution, ``client/``, which a vision host installs
alone) and re-exported here; this module adds the daemon's per-tick :class:`StateEncoder`, which also packs NumPy
values.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

try:
    from jamesd_client.messages import (
        COMMANDS,
        MAX_PAYLOAD_BYTES,
        MAX_TARGET_NORM_M,
        R_BAD_LENGTH,
        R_BAD_TYPE,
        R_MISSING,
        R_NON_FINITE,
        R_NOT_MAP,
        R_NOT_MSGPACK,
        R_OUT_OF_RANGE,
        R_TOO_LARGE,
        R_UNKNOWN_CMD,
        R_UNKNOWN_KEY,
        REASONS,
        STATE_FIELDS,
        STATE_REQUIRED,
        TARGET_KEYS,
        MessageError,
        Target,
        decode_command,
        decode_state,
        decode_target,
        encode_command,
        encode_target,
    )
except ModuleNotFoundError as exc:  # the one install step a checkout needs besides jamesd itself
    if not (exc.name or "").startswith("jamesd_client"):
        raise
    raise ModuleNotFoundError("jamesd needs the jamesd-client distribution (the Zenoh contract's schemas, in the "
                              "checkout's client/ directory): pip install -e ./client -e .", name=exc.name) from None

__all__ = ["COMMANDS", "MAX_PAYLOAD_BYTES", "MAX_TARGET_NORM_M", "REASONS", "R_BAD_LENGTH", "R_BAD_TYPE",
           "R_MISSING", "R_NON_FINITE", "R_NOT_MAP", "R_NOT_MSGPACK", "R_OUT_OF_RANGE", "R_TOO_LARGE", "R_UNKNOWN_CMD",
           "R_UNKNOWN_KEY", "STATE_FIELDS", "STATE_REQUIRED", "TARGET_KEYS", "MessageError", "StateEncoder", "Target",
           "decode_command", "decode_state", "decode_target", "encode_command", "encode_target"]


def _plain(obj: Any) -> Any:
    """The state packer's fallback: values that are not exactly bool/int/float/str/list/dict/None (numpy scalars
    and arrays, tuples, str/int/float subclasses such as a StrEnum) as the plain value msgpack would have packed."""
    if isinstance(obj, tuple):
        return list(obj)
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return float(obj)
    if isinstance(obj, str):
        return str(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"state field value of type {type(obj).__name__} cannot be packed")


class StateEncoder:
    """Builds state messages with one reused dict and msgpack Packer (the daemon's per-tick publisher side).

    Assign the fields into ``msg`` (new lists each tick, or None where a field is nil), then :meth:`pack`. The
    packer checks exact types (``strict_types``) and hands anything else to :func:`_plain`, so the bytes are those
    of a plain packer either way.

    Args:
        n: the arm's joint count (the length of the joint lists).
    """

    def __init__(self, n: int) -> None:
        self.msg: dict[str, Any] = {
            "t": 0.0, "tick": 0, "mode": "unconfigured", "held": False, "result": "holding",
            "q": [0.0] * n, "qd": [0.0] * n, "qd_cmd": [0.0] * n, "q_cmd": None,
            "x": None, "x_ref": None, "xd_ref": None, "target": None, "err": None, "reachable": None,
            "late_us": 0.0, "phase_us": [0.0] * 4, "control_us": [0.0] * 5, "overruns": 0, "skipped": 0,
            "rejected": 0, "rejected_by": {}, "targets": 0, "commands_rejected": 0, "target_seq": None,
            "saturated": False, "faults": [],
            "recording": None, "recording_dropped": None, "beyond_rating": False,
        }
        self._packer = msgpack.Packer(use_bin_type=True, autoreset=True, strict_types=True, default=_plain)

    def pack(self) -> bytes:
        """The current message as msgpack bytes."""
        return self._packer.pack(self.msg)


