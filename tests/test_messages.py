"""The msgpack schemas: strict target/command validation with reasons, state encode/decode."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jamesd import messages as m


def pk(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def test_target_roundtrip() -> None:
    data = m.encode_target((0.1, -0.2, 0.3), stamp=12.5, seq=7)
    t = m.decode_target(data)
    assert t == m.Target((0.1, -0.2, 0.3), 12.5, 7)
    assert m.decode_target(pk({"p": [1, 2, 3]})).p == (1.0, 2.0, 3.0)  # integers are numbers


@pytest.mark.parametrize(("payload", "reason"), [
    (b"\xc1", m.R_NOT_MSGPACK),
    (b"hello world", m.R_NOT_MSGPACK),
    (pk({"p": [0, 0, 0]}) + b"\x00", m.R_NOT_MSGPACK),
    (b"x" * 2000, m.R_TOO_LARGE),
    (pk([0.1, 0.2, 0.3]), m.R_NOT_MAP),
    (pk(3.0), m.R_NOT_MAP),
    (pk({}), m.R_MISSING),
    (pk({"q": [0, 0, 0]}), m.R_UNKNOWN_KEY),
    (pk({"p": [0, 0, 0], "frame": "cam"}), m.R_UNKNOWN_KEY),
    (pk({"p": "0,0,0"}), m.R_BAD_TYPE),
    (pk({"p": [0, 0]}), m.R_BAD_LENGTH),
    (pk({"p": [0, 0, 0, 0]}), m.R_BAD_LENGTH),
    (pk({"p": [0, "a", 0]}), m.R_BAD_TYPE),
    (pk({"p": [0, True, 0]}), m.R_BAD_TYPE),
    (pk({"p": [0, None, 0]}), m.R_BAD_TYPE),
    (pk({"p": [0, math.nan, 0]}), m.R_NON_FINITE),
    (pk({"p": [math.inf, 0, 0]}), m.R_NON_FINITE),
    (pk({"p": [0, 0, 5.01]}), m.R_OUT_OF_RANGE),
    (pk({"p": [0, 0, 0], "stamp": "now"}), m.R_BAD_TYPE),
    (pk({"p": [0, 0, 0], "stamp": math.nan}), m.R_NON_FINITE),
    (pk({"p": [0, 0, 0], "seq": 1.5}), m.R_BAD_TYPE),
    (pk({"p": [0, 0, 0], "seq": False}), m.R_BAD_TYPE),
    (pk({1: [0, 0, 0]}), m.R_NOT_MSGPACK),  # non-string map key
])
def test_target_rejections_have_reasons(payload: bytes, reason: str) -> None:
    with pytest.raises(m.MessageError) as ei:
        m.decode_target(payload)
    assert ei.value.reason == reason
    assert reason in m.REASONS


@settings(max_examples=1500, deadline=None)
@given(st.binary(max_size=200))
def test_target_decoder_never_raises_anything_else(data: bytes) -> None:
    try:
        t = m.decode_target(data)
    except m.MessageError as exc:
        assert exc.reason in m.REASONS
    else:
        assert all(math.isfinite(v) for v in t.p) and math.hypot(*t.p) <= m.MAX_TARGET_NORM_M


@settings(max_examples=500, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.floats() | st.integers(-(2**63), 2**64 - 1) | st.text(max_size=5),
                    lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=5), c, max_size=4),
                    max_leaves=12))
def test_target_decoder_on_structured_garbage(obj: object) -> None:
    try:
        m.decode_target(pk(obj))
    except m.MessageError as exc:
        assert exc.reason in m.REASONS


def test_encode_target_refuses_what_the_daemon_rejects() -> None:
    with pytest.raises(m.MessageError):
        m.encode_target((0.0, math.nan, 0.0))
    with pytest.raises(m.MessageError):
        m.encode_target((0.0, 0.0))
    with pytest.raises(m.MessageError):
        m.encode_target((10.0, 0.0, 0.0))


def test_commands() -> None:
    for c in m.COMMANDS:
        assert m.decode_command(m.encode_command(c)) == c
    for bad, reason in ((pk({"cmd": "dance"}), m.R_UNKNOWN_CMD), (pk({"cmd": 1}), m.R_BAD_TYPE),
                        (pk({}), m.R_MISSING), (pk({"cmd": "stop", "x": 1}), m.R_UNKNOWN_KEY),
                        (b"\xff\xff", m.R_NOT_MSGPACK)):
        with pytest.raises(m.MessageError) as ei:
            m.decode_command(bad)
        assert ei.value.reason == reason
    with pytest.raises(m.MessageError):
        m.encode_command("dance")


def test_state_encoder_roundtrip_has_every_field() -> None:
    enc = m.StateEncoder(4)
    enc.msg["q"][:] = [1.0, 2.0, 3.0, 4.0]
    enc.msg["target"] = [0.1, 0.2, 0.3]
    enc.msg["faults"] = ["board 11: feedback lost"]
    st_ = m.decode_state(enc.pack())
    assert set(m.STATE_FIELDS) <= set(st_)
    assert st_["q"] == [1.0, 2.0, 3.0, 4.0] and st_["target"] == [0.1, 0.2, 0.3]
    assert st_["faults"] == ["board 11: feedback lost"]
    # the packer is reused: a second pack reflects the in-place update
    enc.msg["q"][0] = 9.0
    assert m.decode_state(enc.pack())["q"][0] == 9.0


def test_state_encoder_packs_what_a_plain_packer_packs_and_more() -> None:
    """The exact-type packer falls back for subclasses and tuples: the same bytes as msgpack's plain packer, and
    numpy scalars/arrays (which that one refuses) as their plain values; other objects are a clear TypeError."""
    import enum

    import numpy as np

    class Mode(enum.StrEnum):
        ACTIVE = "active"

    enc = m.StateEncoder(4)
    enc.msg.update(mode=Mode.ACTIVE, t=np.float64(1.5), target=(0.1, 0.2, 0.3), x=(np.float64(0.1), 0.2, 0.3),
                   faults=[Mode.ACTIVE], err=np.float64(0.25))
    assert enc.pack() == msgpack.packb(enc.msg, use_bin_type=True)
    enc.msg.update(tick=np.int64(3), held=np.bool_(True), q=np.arange(4.0))
    st_ = m.decode_state(enc.pack())
    assert st_["tick"] == 3 and st_["held"] is True and st_["q"] == [0.0, 1.0, 2.0, 3.0] and st_["mode"] == "active"
    enc.msg["t"] = object()
    with pytest.raises(TypeError, match="cannot be packed"):
        enc.pack()


def test_decode_state_rejects_malformed() -> None:
    enc = m.StateEncoder(4)
    good = m.decode_state(enc.pack())
    for k, v in (("q", [0.0] * 3), ("tick", 1.5), ("faults", [1]), ("target", [0.0]), ("mode", 3)):
        bad = dict(good)
        bad[k] = v
        with pytest.raises(m.MessageError):
            m.decode_state(pk(bad))
    bad = dict(good)
    del bad["x"]
    with pytest.raises(m.MessageError):
        m.decode_state(pk(bad))
    older = {k: v for k, v in good.items() if k in m.STATE_REQUIRED}  # a daemon without the optional fields
    assert m.decode_state(pk(older))["q"] == good["q"]
    bad = dict(good)
    bad["phase_us"] = [1.0]
    with pytest.raises(m.MessageError):
        m.decode_state(pk(bad))
    with pytest.raises(m.MessageError):
        m.decode_state(b"\xc1")


def test_the_state_encoder_writes_every_field_of_the_schema_and_no_other() -> None:
    assert set(m.StateEncoder(4).msg) == set(m.STATE_FIELDS)


def test_docs_zenoh_md_names_and_types_every_state_field_as_the_schema_does() -> None:
    """docs/zenoh.md's state table and STATE_FIELDS: the same fields, the same types (one contract, written twice:
    the user's page and the schema module; this keeps them from drifting)."""
    import re
    from pathlib import Path

    section = (Path(__file__).parents[1] / "docs" / "zenoh.md").read_text(encoding="utf-8").split("## State", 1)[1]
    section = section.split("\n## ", 1)[0]
    documented: dict[str, str] = {}
    for line in section.splitlines():
        row = re.match(r"^\| (`[^|]+`) \| ([^|]+) \|", line)
        if row:
            for name in re.findall(r"`(\w+)`", row.group(1)):
                documented[name] = row.group(2).strip()
    assert set(documented) == set(m.STATE_FIELDS)
    for name, typ in documented.items():
        assert m.STATE_FIELDS[name].startswith(f"{typ}:"), (name, typ, m.STATE_FIELDS[name])
