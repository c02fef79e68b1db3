"""The schemas without the robot stack: strict target/command decoding with reasons, state validation, no NumPy."""

from __future__ import annotations

import subprocess
import sys

import msgpack
import pytest

from jamesd_client.messages import (
    REASONS,
    STATE_FIELDS,
    STATE_REQUIRED,
    MessageError,
    decode_command,
    decode_state,
    decode_target,
    encode_command,
    encode_target,
)


def test_importing_the_client_loads_neither_numpy_nor_the_daemon() -> None:
    code = ("import sys, jamesd_client, jamesd_client.ctl, jamesd_client.target_cli; "
            "print(sorted(m for m in ('numpy', 'jamesd', 'can', 'pinocchio', 'mujoco') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_a_target_round_trips_and_garbage_has_a_reason() -> None:
    t = decode_target(encode_target((0.2, -0.2, -0.1), stamp=1.5, seq=7))
    assert t.p == (0.2, -0.2, -0.1) and t.stamp == 1.5 and t.seq == 7
    cases = {b"\xc1": "not_msgpack", msgpack.packb([1, 2]): "not_map", msgpack.packb({"q": 1}): "unknown_key",
             msgpack.packb({}): "missing_key", msgpack.packb({"p": "abc"}): "bad_type",
             msgpack.packb({"p": [0, 0]}): "bad_length", msgpack.packb({"p": [float("inf"), 0, 0]}): "non_finite",
             msgpack.packb({"p": [6.0, 0, 0]}): "out_of_range", b"\x80" * 2000: "too_large"}
    for payload, reason in cases.items():
        with pytest.raises(MessageError) as exc:
            decode_target(payload)
        assert exc.value.reason == reason and reason in REASONS


def test_commands() -> None:
    assert [decode_command(encode_command(c)) for c in ("hold", "resume", "stop")] == ["hold", "resume", "stop"]
    with pytest.raises(MessageError, match="unknown_command"):
        decode_command(msgpack.packb({"cmd": "dance"}))


def _state(**kw: object) -> bytes:
    st = {"t": 0.0, "tick": 0, "mode": "active", "q": [0.0] * 4, "qd": [0.0] * 4, "qd_cmd": [0.0] * 4, "x": None,
          "x_ref": None, "xd_ref": None, "target": None, "late_us": 0.0, "overruns": 0, "rejected": 0, "faults": []}
    return msgpack.packb({**st, **kw})


def test_state_fields_are_typed_once_and_checked() -> None:
    assert set(STATE_REQUIRED) <= set(STATE_FIELDS)
    for k in ("rejected_by", "recording", "recording_dropped"):
        assert k in STATE_FIELDS
    st = decode_state(_state(rejected_by={"not_msgpack": 3}, recording=True, recording_dropped=0))
    assert st["rejected_by"] == {"not_msgpack": 3}
    for bad in ({"rejected_by": {"x": "3"}}, {"rejected_by": [1]}, {"recording": 1}, {"recording_dropped": 1.5},
                {"q": []}, {"faults": [1]}):
        with pytest.raises(MessageError):
            decode_state(_state(**bad))
