"""jamesd.can.frame.Frame: python-can's Message, field for field, with a cheap constructor and deep copy."""

from __future__ import annotations

import copy

import can

from jamesd.can.frame import Frame
from jamesd.can.protocol import Codec

SLOTS = [name for name in can.Message.__slots__ if name != "__weakref__"]


def _fields(m: can.Message) -> dict[str, object]:
    return {n: getattr(m, n) for n in SLOTS}


def test_standard_frames_are_python_cans_messages() -> None:
    for data in (b"", b"\x05", bytes(range(8)), bytearray(b"\x01\x02")):
        made = Frame.standard(0x1B1, data)
        plain = can.Message(arbitration_id=0x1B1, data=data, is_extended_id=False)
        assert _fields(made) == _fields(plain)
        assert made.equals(plain) and type(made.data) is bytearray
        assert made.data is not data  # its own buffer


def test_deep_copy_is_python_cans_and_independent() -> None:
    for channel in (None, "james", ["a", "list"]):
        sent = Frame(arbitration_id=0x1B1, data=b"\x01\x02\x03", is_extended_id=False, channel=channel,
                     timestamp=12.5)
        ours, theirs = copy.deepcopy(sent), can.Message.__deepcopy__(sent, {})
        assert type(ours) is can.Message
        assert _fields(ours) == _fields(theirs)
        assert ours.data is not sent.data
        ours.data[0] = 9
        assert sent.data[0] == 1
        if isinstance(channel, list):
            assert ours.channel is not channel and ours.channel == channel


def test_the_codec_sends_frames_and_the_virtual_bus_delivers_plain_copies() -> None:
    codec = Codec(generation="g1")
    frames = [codec.position_move(1, 1, 1234.0, 50), codec.velocity_move(2, 0, -7, 3),
              codec.encode("CONTROLLER_RUN", 1, 0), codec.discovery(15)]
    a = can.Bus(interface="virtual", channel="frame-copy")
    b = can.Bus(interface="virtual", channel="frame-copy")
    try:
        for f in frames:
            assert type(f) is Frame
            a.send(f)
            got = b.recv(1.0)
            assert got is not None and type(got) is can.Message and got.is_rx
            assert got.arbitration_id == f.arbitration_id and got.data == f.data and got.data is not f.data
            f.data[0] ^= 0xFF  # rewriting the sent frame (the driver reuses its move frames) leaves the copy alone
            assert got.data != f.data
    finally:
        a.shutdown()
        b.shutdown()
